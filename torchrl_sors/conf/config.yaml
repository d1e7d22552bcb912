# torchrl_sors trainer. Choose an env with +env=NAME (hopper, walker2d, halfcheetah, swimmer, ant,
# humanoid). Every field is typed and validated by torchrl_sors/config.py (TrainConfig); the
# defaults are the paper's schedule with the authors' released code where the two differ.
defaults:
  - train_schema
  - reward: null  # reward=sors|rrd|ircr|delayed|dense (conf/reward/); null: from algo
  - agent: null  # agent=sac|td3 (conf/agent/); null: from algo
  - override hydra/launcher: sors_joblib  # conf/hydra/launcher/sors_joblib.yaml: joblib, n_jobs=2
  - _self_

hydra:
  run:  # resume=RUN_DIR: the run's own directory, and its .hydra/ record kept as written at its start
    dir: ${sors_run_dir:outputs/${sors_run_name:/}_${now:%Y-%m-%d_%H-%M-%S}}
  output_subdir: ${sors_output_subdir:.hydra}
  sweep:
    dir: multirun/${now:%Y-%m-%d_%H-%M-%S}
    subdir: ${hydra.job.num}_${sors_run_name:_}  # the job number: sweeps over other keys never share a dir
  job:
    chdir: false
  # Hydra's default job logging opens RUN_DIR/train.log at start-up; nothing here logs through
  # Python's root logger, so it stayed empty in every run. Opened on the first record instead.
  job_logging:
    handlers:
      file:
        delay: true
