"""Command line: ``python -m torchrl_sors.train +env=hopper [algo=A | reward=R agent=A] [key=value ...]``.

``reward=sors|rrd|ircr|delayed|dense`` (conf/reward/) picks what the agent learns from and
``agent=sac|td3`` the learner; ``algo`` is the paper's shorthand for three of the pairs.

Examples::

    python -m torchrl_sors.train +env=walker2d                      # the paper's SORS run, 1M steps
    python -m torchrl_sors.train +env=hopper +experiment=quick       # about ten minutes
    python -m torchrl_sors.train +env=hopper env.delay=null          # episodic reward
    python -m torchrl_sors.train resume=outputs/hopper/sors/seed0_...  # continue a run
    python -m torchrl_sors.train -m seed=0,1,2 algo=sors,sac +env=hopper   # joblib sweep
    python -m torchrl_sors.train +env=hopper reward=rrd agent=sac   # RRD's reward, SAC
"""

from __future__ import annotations

import signal
import sys
from pathlib import Path

import hydra
from hydra.core.hydra_config import HydraConfig
from hydra.types import RunMode
from omegaconf import DictConfig, OmegaConf

from torchrl_sors.checkpoint import CheckpointError
from torchrl_sors.config import TrainConfig, apply_preset, available_cores, default_threads, register_configs, run_label

CONF_DIR = str(Path(__file__).resolve().parents[1] / "conf")
ENV_CHOICES = sorted(p.stem for p in (Path(CONF_DIR) / "env").glob("*.yaml"))

register_configs()


def _env_missing(cfg: DictConfig) -> bool:
    """No env chosen: the env node is missing, or only some of its keys were set (``+experiment=smoke``
    sets ``env.max_episode_steps``) and its name or gymnasium id is still missing."""
    return OmegaConf.is_missing(cfg, "env") or any(OmegaConf.is_missing(cfg.env, key) for key in ("name", "id"))


def _run_name(sep: str, *, _root_) -> str:
    """``hopper{sep}sors{sep}seed0``, for Hydra's run and sweep directories. Hydra resolves it before
    ``main`` runs, so it must not fail where no env was chosen: a resume has none, and a call without
    ``+env=`` must reach ``resolve_config`` to be told so."""
    if not _env_missing(_root_):
        env = _root_.env.name
    elif _root_.resume:
        env = "resumed"
    else:
        env = "noenv"  # resolve_config stops this run
    return sep.join([env, run_label(_root_), f"seed{_root_.seed}"])


OmegaConf.register_new_resolver("sors_run_name", _run_name)


def _fail(message: str, code: int = 2) -> None:
    print(f"torchrl_sors.train: error: {message}", file=sys.stderr)
    sys.exit(code)


def resolve_config(cfg: DictConfig) -> tuple[TrainConfig, Path]:
    """The validated config and the run directory (a resumed run keeps its own of both)."""
    if cfg.resume:
        run_dir = Path(cfg.resume)
        saved = run_dir / "config.yaml"
        if not saved.is_file():
            _fail(f"resume={cfg.resume!r}: no config.yaml there; expected a run directory of this trainer.")
        cfg = OmegaConf.merge(OmegaConf.structured(TrainConfig), OmegaConf.load(saved))
        cfg.resume = str(run_dir)
    else:
        if _env_missing(cfg):
            _fail(f"choose an env with +env=NAME; choices: {', '.join(ENV_CHOICES)}.")
        run_dir = Path(HydraConfig.get().runtime.output_dir)
    try:
        train_cfg = apply_preset(OmegaConf.to_object(cfg))
    except ValueError as err:
        _fail(str(err))
    if train_cfg.num_threads is None:
        train_cfg.num_threads = default_threads(train_cfg, jobs=_parallel_jobs(HydraConfig.get()))
    return train_cfg, run_dir


def _parallel_jobs(hydra_cfg: DictConfig) -> int:
    """How many jobs share this process's cores, for the ``num_threads`` default.

    One outside a multirun; joblib's ``n_jobs`` (as many at a time). Submitit's launchers have no
    ``n_jobs`` but ask ``cpus_per_task`` cores per job: the cores count as ``ceil(cores /
    cpus_per_task)`` jobs, so no job gets more threads than it asked for. That matters for
    ``submitit_local``, which starts every job at once and confines none; under SLURM the job
    normally sees just its own cores, which makes it one job. Without ``cpus_per_task``, one.
    """
    if hydra_cfg.mode != RunMode.MULTIRUN:
        return 1
    launcher = hydra_cfg.launcher
    if launcher.get("n_jobs") is not None:
        return launcher.n_jobs  # default_threads reads joblib's negative values
    cpus = launcher.get("cpus_per_task")
    if cpus:
        return -(-available_cores() // cpus)
    return 1


@hydra.main(version_base="1.3", config_path=CONF_DIR, config_name="config")
def main(cfg: DictConfig) -> None:
    from torchrl_sors.trainer import NonFiniteError, Trainer

    train_cfg, run_dir = resolve_config(cfg)
    run_dir.mkdir(parents=True, exist_ok=True)
    OmegaConf.save(OmegaConf.structured(train_cfg), run_dir / "config.yaml")
    try:
        trainer = Trainer(train_cfg, run_dir)
    except CheckpointError as err:
        _fail(f"cannot resume from {run_dir}: {err}")

    def request_stop(signum, frame):
        trainer.stop_signal = signum

    signal.signal(signal.SIGINT, request_stop)
    signal.signal(signal.SIGTERM, request_stop)
    try:
        metrics = trainer.train()
    except NonFiniteError as err:
        _fail(f"{err}. The last good checkpoint is kept in {run_dir / 'checkpoints'}.", code=3)
    if trainer.stop_signal is not None:
        print(f"stopped by signal {trainer.stop_signal} at env step {trainer.env_steps}; resume with resume={run_dir}")
        sys.exit(128 + trainer.stop_signal)
    print(
        f"done: {trainer.env_steps} env steps, {trainer.sac_updates} SAC updates, "
        f"{trainer.reward_updates} reward updates; run dir {run_dir}"
    )
    return metrics.get("eval/true_return")


if __name__ == "__main__":
    main()
