name: attention-dagger-6
seed: 4
curriculum: swarm_sizes
mixed: true
areas: 3
total_steps: 200000
max_wall_s: 3300
normalize_reward: true
eval:
  every_steps: 1500000
  episodes: 8
checkpoint_every_steps: 1500000
ppo:
  n_steps: 256
  batch_size: 4096
  n_epochs: 4
  learning_rate: 3.0e-05
  linear_lr: true
  gamma: 0.99
  gae_lambda: 0.9
  ent_coef: 0.0
  clip_range: 0.1
policy:
  encoder: attention
  net_arch:
  - 128
  - 128
pretrain:
  teacher: chain
  rounds: 6
  steps_per_round: 60000
  epochs: 4
  final_epochs: 12
  log_std: -1.4
  critic_warmup_steps: 200000
  teacher_weight: 0.5
  teacher_decay_steps: 12000000
