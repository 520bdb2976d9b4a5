name: dagger-ppo-mixed
seed: 1
curriculum: default
mixed: true
areas: 4
total_steps: 30000000
max_wall_s: 3000
normalize_reward: true
eval:
  every_steps: 1500000
  episodes: 8
checkpoint_every_steps: 1500000
ppo:
  n_steps: 256
  batch_size: 4096
  n_epochs: 5
  learning_rate: 0.0001
  linear_lr: true
  gamma: 0.99
  gae_lambda: 0.9
  ent_coef: 0.0
  clip_range: 0.15
policy:
  encoder: deepset
  net_arch:
  - 128
  - 128
pretrain:
  teacher: baseline
  rounds: 3
  steps_per_round: 40000
  epochs: 8
  critic_warmup_steps: 500000
