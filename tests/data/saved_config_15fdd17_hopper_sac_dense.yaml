# From commit 15fdd1716812f73f07e0603f4b3783a3279fcdb9, benchmarks/results/hopper_100k/runs/hopper_sac_dense_seed0/config.yaml; copied unchanged below this line.
env:
  name: hopper
  id: Hopper-v5
  delay: 20
  max_episode_steps: 1000
  num_envs: 1
algo: sac_dense
preset: released
seed: 0
total_steps: 100000
warmup_steps: 2000
warmup_policy: policy
buffer_size: 100000
eval_interval: 10000
eval_episodes: 5
checkpoint_interval: 50000
device: cpu
num_threads: 1
resume: null
sac:
  hidden_sizes:
  - 256
  - 256
  batch_size: 100
  update_every: 50
  updates_per_round: 50
  actor_lr: 0.0003
  qvalue_lr: 0.001
  alpha_lr: 0.0003
  gamma: 0.99
  polyak: 0.995
  alpha_init: 0.2
  impl: fused
reward:
  arch: released
  num_members: 4
  update_every: 1000
  steps_per_update: 100
  num_pairs: 10
  per_member_pairs: true
  lr: 0.001
  weight_decay: 1.0e-05
  discount: 1.0
  kendall_episodes: 50
  precision: fp32
logger:
  wandb: disabled
  project: torchrl_sors
  log_interval: 1000
  progress: false
