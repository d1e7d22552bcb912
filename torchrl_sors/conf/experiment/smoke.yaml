# @package _global_
# A tiny budget for tests: a few reward updates and SAC rounds in well under a minute.
total_steps: 1500
warmup_steps: 500
eval_interval: 500
eval_episodes: 1
checkpoint_interval: 500
reward:
  update_every: 500
  steps_per_update: 5
  num_pairs: 4
agent:
  updates_per_round: 5
env:
  max_episode_steps: 200
logger:
  wandb: offline
  progress: false
  log_interval: 250
