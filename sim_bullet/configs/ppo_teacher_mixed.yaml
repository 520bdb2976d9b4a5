# The swarm-ppo-v2 training run (docs/history/swarm-ppo-v2/): DAgger from the chain teacher on every scenario
# and swarm size at once, a critic-only warm-up, then PPO with the teacher's pull decaying over the first 8M
# steps. PPO stops at total_steps or max_wall_s, whichever comes first; the run's wall times are in its card.
name: teacher-ppo-mixed
seed: 2
curriculum: swarm_sizes
mixed: true
areas: 3
total_steps: 14000000
max_wall_s: 2880
normalize_reward: true
eval:
  every_steps: 1500000
  episodes: 8
checkpoint_every_steps: 1500000
ppo:
  n_steps: 256
  batch_size: 4096
  n_epochs: 4
  learning_rate: 0.00005
  linear_lr: true
  gamma: 0.99
  gae_lambda: 0.9
  ent_coef: 0.0
  clip_range: 0.1
policy:
  encoder: deepset
  net_arch: [128, 128]
pretrain:
  teacher: chain
  rounds: 4
  steps_per_round: 40000
  epochs: 6
  log_std: -1.4
  critic_warmup_steps: 1000000
  teacher_weight: 0.5
  teacher_decay_steps: 8000000
