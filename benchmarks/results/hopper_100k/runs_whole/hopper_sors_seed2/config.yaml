env:
  name: hopper
  id: Hopper-v5
  delay: 20
  max_episode_steps: 1000
  num_envs: 1
algo: sors
preset: released
seed: 2
total_steps: 100000
warmup_steps: 2000
warmup_policy: policy
buffer_size: 100000
eval_interval: 10000
eval_episodes: 5
checkpoint_interval: 10000
device: cpu
num_threads: 1
collection: auto
resume: null
agent:
  name: sac
  batch_size: 100
  update_every: 50
  updates_per_round: 50
  gamma: 0.99
  polyak: 0.995
sac:
  hidden_sizes:
  - 256
  - 256
  actor_lr: 0.0003
  qvalue_lr: 0.001
  alpha_lr: 0.0003
  alpha_init: 0.2
  impl: compiled
reward:
  source: sors
  arch: released
  num_members: 4
  update_every: 1000
  steps_per_update: 100
  num_pairs: 10
  group_size: 2
  per_member_pairs: true
  lr: 0.001
  weight_decay: 1.0e-05
  discount: 1.0
  kendall_episodes: 50
  precision: fp32
  kernel: autograd
  steps_per_episode: null
  subset_draw: stratified
  common_offsets: false
  concurrent: false
  rrd_episodes: 4
  rrd_subset_size: 64
  rrd_hidden_sizes:
  - 256
  - 256
  rrd_lr: 0.0003
td3:
  hidden_sizes:
  - 256
  - 256
  actor_lr: 0.001
  qvalue_lr: 0.001
  exploration_noise: 0.1
  policy_noise: 0.2
  noise_clip: 0.5
  policy_delay: 2
  impl: compiled
logger:
  backends:
  - csv
  - wandb
  wandb: disabled
  project: torchrl_sors
  log_interval: 1000
  progress: false
