"""Command line: ``python -m torchrl_sors.train +env=hopper [algo=A | reward=R agent=A] [key=value ...]``.

``reward=sors|rrd|ircr|delayed|dense`` (conf/reward/) picks what the agent learns from and
``agent=sac|td3`` the learner; ``algo`` is the paper's shorthand for three of the pairs.

Examples::

    python -m torchrl_sors.train +env=walker2d                      # the paper's SORS run, 1M steps
    python -m torchrl_sors.train +env=hopper +experiment=quick       # about ten minutes
    python -m torchrl_sors.train +env=hopper env.delay=null          # episodic reward
    python -m torchrl_sors.train resume=outputs/hopper/sors/seed0_...  # continue a run
    python -m torchrl_sors.train resume=outputs/hopper/sors/seed0_... total_steps=2000000  # extend it
    python -m torchrl_sors.train -m seed=0,1,2 algo=sors,sac +env=hopper   # joblib sweep
    python -m torchrl_sors.train +env=hopper reward=rrd agent=sac   # RRD's reward, SAC
"""

from __future__ import annotations

import contextlib
import shutil
import signal
import sys
from pathlib import Path

import hydra
from hydra.core.hydra_config import HydraConfig
from hydra.types import RunMode
from omegaconf import DictConfig, OmegaConf

from torchrl_sors.config import TrainConfig, apply_preset, register_configs, run_label
from torchrl_sors.saved_config import MOVED, load_saved
from torchrl_sors.trainer.resume import (
    ResumeRefused,
    checkpoint_steps,
    implementation_here,
    override_keys,
    resumed_config,
)
from torchrl_sors.trainer.runtime import available_cores, check_device_available, default_threads

CONF_DIR = str(Path(__file__).resolve().parent / "conf")  # shipped in the wheel (package data)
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


def _run_dir(default: str, *, _root_) -> str:
    """Hydra's run directory: the run itself on ``resume=RUN_DIR`` (no stray new directory), else ``default``."""
    return str(_root_.resume) if _root_.resume else default


def _output_subdir(default: str, *, _root_) -> str | None:
    """Hydra's ``.hydra/`` record of the composed config: kept from the run's start, not overwritten on
    resume, nor by a rerun into a run directory that holds checkpoints (which resumes it). Hydra resolves
    this after it has set ``hydra.runtime.output_dir`` and before it writes the record."""
    if _root_.resume:
        return None
    run_dir = OmegaConf.select(_root_, "hydra.runtime.output_dir", default=None)
    return None if run_dir and _has_checkpoints(Path(run_dir)) else default


OmegaConf.register_new_resolver("sors_run_name", _run_name)
OmegaConf.register_new_resolver("sors_run_dir", _run_dir)
OmegaConf.register_new_resolver("sors_output_subdir", _output_subdir)


def _fail(message: str, code: int = 2, *, run_dir: Path | None = None) -> None:
    """Prints the error and exits; a new run's directory that holds only what Hydra wrote before
    ``main`` (``.hydra/``) is removed with it, so a refused start leaves nothing behind."""
    if run_dir is not None:
        _remove_unstarted(run_dir)
    print(f"torchrl_sors.train: error: {message}", file=sys.stderr)
    sys.exit(code)


def _remove_unstarted(run_dir: Path) -> None:
    run_dir = Path(run_dir)
    if not run_dir.is_dir() or any(p.name not in (".hydra", "train.log") for p in run_dir.iterdir()):
        return
    shutil.rmtree(run_dir, ignore_errors=True)
    cwd = Path.cwd().resolve()
    for parent in run_dir.resolve().parents:  # outputs/hopper/sors/ left empty by it
        if parent == cwd or cwd not in parent.parents or any(parent.iterdir()):
            break
        parent.rmdir()


def _has_checkpoints(run_dir: Path) -> bool:
    return bool(checkpoint_steps(run_dir)) or (Path(run_dir) / "checkpoints" / "latest").is_file()


def resolve_config(cfg: DictConfig) -> tuple[TrainConfig, Path]:
    """The validated config and the run directory (a resumed run keeps its own of both).

    ``resume=RUN_DIR`` resumes; so does a command whose run directory already holds checkpoints (a
    rerun of a sweep or a Makefile target): both go through the same checks and keep the run's record."""
    hydra_cfg = HydraConfig.get()
    keys: list[str] = []
    run_dir = Path(cfg.resume) if cfg.resume else Path(hydra_cfg.runtime.output_dir)
    rerun = not cfg.resume and _has_checkpoints(run_dir)
    if cfg.resume or rerun:
        what = f"resume={cfg.resume!r}" if cfg.resume else f"rerun into {run_dir}"
        saved = run_dir / "config.yaml"
        if not saved.is_file():
            _fail(f"{what}: no config.yaml there; expected a run directory of this trainer.")
        if rerun:
            note = f"{run_dir} holds checkpoints: resuming it (as resume={run_dir})"
            print(f"torchrl_sors.train: note: {note}.", file=sys.stderr)
        saved_cfg, notes = load_saved(saved)
        for note in notes:
            print(f"torchrl_sors.train: note: {note}.", file=sys.stderr)
        keys = override_keys(hydra_cfg, Path(CONF_DIR))
        try:
            cfg = resumed_config(saved_cfg, cfg, keys, run_dir)
        except ResumeRefused as err:
            _fail(f"{what}: {err}")
        cfg.resume = str(run_dir)
    elif _env_missing(cfg):
        _fail(f"choose an env with +env=NAME; choices: {', '.join(ENV_CHOICES)}.", run_dir=run_dir)
    fresh = None if cfg.resume else run_dir
    try:
        train_cfg = OmegaConf.to_object(cfg)
        fallback = implementation_here(train_cfg, keys) if cfg.resume else []
        train_cfg = apply_preset(train_cfg)
        check_device_available(train_cfg.device)
    except ValueError as err:
        _fail(str(err), run_dir=fresh)
    for key, old in fallback:
        new = OmegaConf.select(OmegaConf.structured(train_cfg), key)
        print(
            f"torchrl_sors.train: note: the run's {key}={old} cannot run here; it goes on with {key}={new} "
            f"(set {key}=... to choose).",
            file=sys.stderr,
        )
    if cfg.resume and train_cfg.reward.precision == "bf16" and "reward.precision" not in keys:
        _note_emulated_bf16(train_cfg)
    if train_cfg.num_threads is None:
        train_cfg.num_threads = default_threads(train_cfg, jobs=_parallel_jobs(hydra_cfg))
    if cfg.resume and train_cfg.buffer_size < train_cfg.total_steps:
        print(
            f"torchrl_sors.train: note: total_steps={train_cfg.total_steps} exceeds the run's buffer_size="
            f"{train_cfg.buffer_size}: from then on the newest {train_cfg.buffer_size} steps are kept.",
            file=sys.stderr,
        )
    return train_cfg, run_dir


def _note_emulated_bf16(cfg: TrainConfig) -> None:
    from torchrl_sors.modules.onednn_kernel import native_bf16_matmul

    if cfg.device == "cpu" and not native_bf16_matmul():
        print(
            "torchrl_sors.train: note: the run's reward.precision=bf16 runs emulated on this CPU (no AMX or "
            "AVX512-BF16), slower than fp32; resume with reward.precision=fp32 to change it.",
            file=sys.stderr,
        )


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
    train_cfg, run_dir = resolve_config(cfg)
    # torch and torchrl load here, once the config is known to be good: a bad one is refused in ~1 s
    from torchrl_sors.trainer import NonFiniteError, Trainer
    from torchrl_sors.trainer.checkpoint import CheckpointError, latest_checkpoint
    from torchrl_sors.trainer.provenance import record_start, record_stop

    run_dir.mkdir(parents=True, exist_ok=True)
    try:
        trainer = Trainer(train_cfg, run_dir)
    except CheckpointError as err:
        _fail(f"cannot resume from {run_dir}: {err}")
    if trainer.resumed_from is not None:
        print(
            f"torchrl_sors.train: resuming {run_dir} from {trainer.resumed_from.name} at env step "
            f"{trainer.env_steps} (to total_steps={train_cfg.total_steps})."
        )
    OmegaConf.save(OmegaConf.structured(train_cfg), run_dir / "config.yaml")  # a refused resume keeps the old
    resumed_from = trainer.env_steps if trainer.resumed_from is not None else None
    collection = "lean" if trainer._lean_collection() else "torchrl"
    overrides = list(HydraConfig.get().overrides.task)
    argv = list(getattr(sys, "orig_argv", sys.argv))  # the interpreter and -m too
    record_start(run_dir, train_cfg, argv=argv, resumed_from=resumed_from, collection=collection, overrides=overrides)

    def request_stop(signum, frame):
        trainer.stop_signal = signum

    signal.signal(signal.SIGINT, request_stop)
    signal.signal(signal.SIGTERM, request_stop)
    try:
        metrics = trainer.train()
    except BaseException as err:  # the record says how the run ended; the error itself is reported below
        with contextlib.suppress(OSError):
            record_stop(run_dir, step=trainer.env_steps, how="error", detail=f"{type(err).__name__}: {err}")
        if isinstance(err, NonFiniteError):
            kept = latest_checkpoint(run_dir / "checkpoints")
            where = f"The last good checkpoint is {kept}." if kept else "No checkpoint was written yet."
            _fail(f"{err}. {where}", code=3)
        if isinstance(err, CheckpointError):  # a checkpoint could not be written (disk full, file-size limit)
            _fail(str(err), code=1)
        raise
    if trainer.stop_signal is not None:
        record_stop(run_dir, step=trainer.env_steps, how="signal", detail=f"signal {trainer.stop_signal}")
        print(f"stopped by signal {trainer.stop_signal} at env step {trainer.env_steps}; resume with resume={run_dir}")
        sys.exit(128 + trainer.stop_signal)
    record_stop(run_dir, step=trainer.env_steps, how="finished")
    print(
        f"done: {trainer.env_steps} env steps, {trainer.agent_updates} agent updates, "
        f"{trainer.reward_updates} reward updates; run dir {run_dir}"
    )
    return metrics.get("eval/true_return")


def refuse_moved_keys(argv: list[str]) -> None:
    """Refuses, by name, an override of a key that has moved (``sac.batch_size`` is ``agent.batch_size``):
    Hydra would only say that ``SACConfig`` has no such key."""
    for arg in argv:
        key = arg.lstrip("+~").split("=", 1)[0]
        if key in MOVED:
            _fail(f"{key} is now {MOVED[key]} (the update schedule SAC and TD3 share); write {MOVED[key]}=...")


if __name__ == "__main__":
    refuse_moved_keys(sys.argv[1:])
    main()
