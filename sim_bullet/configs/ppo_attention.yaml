# The swarm-v3 training run (policies/swarm-v3/), third version: the attention neighbour encoder (slots read
# with the drone's own context, softmax heads, inverse distances), DAgger from the chain teacher on every
# scenario and swarm size at once with a final cosine-decayed fit, a critic-only warm-up, then PPO with the
# teacher's pull. PPO stops at total_steps or max_wall_s, whichever comes first; the run's wall times are in
# its model card.
name: attention-teacher-mixed
seed: 3
curriculum: swarm_sizes
mixed: true
areas: 3
total_steps: 14000000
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
  learning_rate: 0.00003
  linear_lr: true
  gamma: 0.99
  gae_lambda: 0.9
  ent_coef: 0.0
  clip_range: 0.1
policy:
  encoder: attention
  net_arch: [128, 128]
pretrain:
  teacher: chain
  rounds: 4
  steps_per_round: 60000
  epochs: 4
  final_epochs: 10
  log_std: -1.4
  critic_warmup_steps: 1000000
  teacher_weight: 0.5
  teacher_decay_steps: 12000000
