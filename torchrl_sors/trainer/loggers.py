"""The run's loggers: TorchRL's, chosen by ``logger.backends`` (CSV always), appending on resume."""

from __future__ import annotations

from pathlib import Path

from omegaconf import OmegaConf
from torchrl.record.loggers import MLFlowLogger, TensorboardLogger, WandbLogger, get_logger

from torchrl_sors.trainer.checkpoint import truncate_logs

__all__ = ["close_loggers", "make_loggers"]


def make_loggers(cfg, run_dir: Path, *, env_steps: int, wandb_id: str, resumed: bool) -> list:
    """TorchRL's loggers named by ``logger.backends`` (csv always), all appending to this run's
    directory; a resumed run drops (CSV) or hides (TensorBoard) what was logged after its checkpoint,
    and a fresh run drops every CSV row of an attempt killed before its first checkpoint."""
    truncate_logs(Path(run_dir) / "logs" / "scalars", env_steps if resumed else -1)
    run_cfg, cfg, run_dir = cfg, cfg.logger, Path(run_dir)
    loggers = []
    for backend in cfg.active_backends:
        if backend == "csv":  # RUN_DIR/logs/scalars/<group>/<name>.csv, appended to on resume
            loggers.append(get_logger("csv", str(run_dir), "logs"))
        elif backend == "wandb":  # resumes its run by id (kept in the checkpoint)
            wandb_kwargs = {
                "offline": cfg.wandb == "offline",
                "id": wandb_id,
                "project": cfg.project,
                "log_env_packages": False,
                "config": OmegaConf.to_container(OmegaConf.structured(run_cfg), resolve=True),
            }
            if cfg.wandb == "offline":  # no console output (~30 lines); close_loggers prints where it is
                import wandb

                wandb_kwargs["settings"] = wandb.Settings(silent=True)
            loggers.append(get_logger("wandb", str(run_dir), run_dir.name, wandb_kwargs=wandb_kwargs))
        elif backend == "tensorboard":  # RUN_DIR/tensorboard/: one event file per session
            logger = get_logger("tensorboard", str(run_dir), "tensorboard")
            # What SummaryWriter(purge_step=...) writes, which TorchRL's logger does not pass: a
            # session start after the checkpoint step (at 0 for a fresh run), from which
            # TensorBoard's readers drop the events of earlier sessions.
            from tensorboard.compat.proto.event_pb2 import Event, SessionLog

            start = SessionLog(status=SessionLog.START)
            purge_step = env_steps + 1 if resumed else 0
            logger.experiment.file_writer.add_event(Event(step=purge_step, session_log=start))
            loggers.append(logger)
        elif backend == "mlflow":
            # Built directly, not through get_logger: get_logger points MLflow at a file store,
            # which MLflow >= 3.10 no longer supports (TorchRL's MLFlowLogger docs); a SQLite
            # store in the run directory works offline. A resumed run starts a new MLflow run
            # in the same experiment.
            db = run_dir.resolve() / "mlflow.db"
            artifacts = (run_dir.resolve() / "mlflow_artifacts").as_uri()
            loggers.append(MLFlowLogger(cfg.project, f"sqlite:///{db}", artifact_location=artifacts))
    return loggers


def close_loggers(loggers: list) -> None:
    """Closes each logger; an offline wandb run prints one line: where it is and how to upload it."""
    for logger in loggers:
        if isinstance(logger, WandbLogger):
            settings = logger.experiment.settings
            logger.experiment.finish()
            if logger.offline:
                run = settings.sync_dir
                print(f"wandb: offline run written to {run}; upload it with: wandb sync {run}", flush=True)
        elif isinstance(logger, TensorboardLogger):
            logger.experiment.close()  # flushes the event file
        elif isinstance(logger, MLFlowLogger):
            import mlflow

            mlflow.end_run()
