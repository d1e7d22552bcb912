# The default multirun launcher: Hydra's joblib launcher with two jobs at a time (one per core of
# this machine; raise hydra.launcher.n_jobs on a bigger one). Kept in its own launcher config, not
# in config.yaml, so that another launcher (hydra/launcher=submitit_local, submitit_slurm) replaces
# it whole: its schema has no n_jobs.
defaults:
  - joblib

n_jobs: 2
