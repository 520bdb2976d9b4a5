name: swarm-ppo
seed: 1
curriculum: default
areas: 8
total_steps: 14000000
max_wall_s: 1500
normalize_reward: true
eval:
  every_steps: 500000
  episodes: 16
checkpoint_every_steps: 1000000
ppo:
  n_steps: 256
  batch_size: 4096
  n_epochs: 5
  learning_rate: 0.00015
  linear_lr: true
  gamma: 0.99
  gae_lambda: 0.9
  ent_coef: 0.002
  clip_range: 0.15
policy:
  encoder: mlp
  net_arch:
  - 128
  - 128
