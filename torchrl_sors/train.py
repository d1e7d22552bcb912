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

import signal
import sys
from enum import Enum
from pathlib import Path

import hydra
from hydra.core.hydra_config import HydraConfig
from hydra.types import RunMode
from omegaconf import DictConfig, OmegaConf

from torchrl_sors.config import TrainConfig, apply_preset, register_configs, run_label
from torchrl_sors.saved_config import MOVED, load_saved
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
    """Hydra's ``.hydra/`` record of the composed config: kept from the run's start, not overwritten on resume."""
    return None if _root_.resume else default


OmegaConf.register_new_resolver("sors_run_name", _run_name)
OmegaConf.register_new_resolver("sors_run_dir", _run_dir)
OmegaConf.register_new_resolver("sors_output_subdir", _output_subdir)

#: What a resume may change: how long it trains, and resources, logging, evaluation and checkpoints.
#: Everything else decides what is learned, and a resume refuses to change it.
RESUMABLE = ("total_steps", "num_threads", "eval_interval", "eval_episodes", "checkpoint_interval", "logger")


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
        saved_cfg, notes = load_saved(saved)
        for note in notes:
            print(f"torchrl_sors.train: note: {note}.", file=sys.stderr)
        cfg = _resumed_config(saved_cfg, cfg, HydraConfig.get())
        cfg.resume = str(run_dir)
    else:
        if _env_missing(cfg):
            _fail(f"choose an env with +env=NAME; choices: {', '.join(ENV_CHOICES)}.")
        run_dir = Path(HydraConfig.get().runtime.output_dir)
    try:
        train_cfg = apply_preset(OmegaConf.to_object(cfg))
        check_device_available(train_cfg.device)
    except ValueError as err:
        _fail(str(err))
    if train_cfg.num_threads is None:
        train_cfg.num_threads = default_threads(train_cfg, jobs=_parallel_jobs(HydraConfig.get()))
    return train_cfg, run_dir


def _override_keys(hydra_cfg: DictConfig) -> list[str]:
    """The config keys the command line set: each ``key=value``, and every key of each chosen group
    option (``+env=walker2d``: ``env.name``, ``env.id``, ...; ``+experiment=smoke``: its keys)."""
    from hydra.core.override_parser.overrides_parser import OverridesParser

    keys = []
    for override in OverridesParser.create().parse_overrides(list(hydra_cfg.overrides.task)):
        key = override.key_or_group
        if key == "resume" or key.startswith("hydra"):
            continue
        if key not in hydra_cfg.runtime.choices:  # a plain key
            keys.append(key)
            continue
        option = Path(CONF_DIR) / key / f"{override.value()}.yaml"
        header = option.read_text().split("\n", 1)[0] if option.is_file() else ""
        package = header.removeprefix("# @package").strip() if header.startswith("# @package") else key
        prefix = "" if package == "_global_" else f"{package}."
        flat = _flatten(OmegaConf.to_container(OmegaConf.load(option))) if option.is_file() else {}
        keys += [f"{prefix}{k}" for k in flat] or [key]
    return keys


def _flatten(tree: dict, prefix: str = "") -> dict:
    """``{"a": {"b": 1}}`` as ``{"a.b": 1}``."""
    flat = {}
    for name, value in tree.items():
        if isinstance(value, dict) and value:
            flat.update(_flatten(value, f"{prefix}{name}."))
        else:
            flat[f"{prefix}{name}"] = value
    return flat


def _resumed_config(saved: DictConfig, given: DictConfig, hydra_cfg: DictConfig) -> DictConfig:
    """The saved run config with the command line's resumable overrides applied (``RESUMABLE``).

    An override of anything else is refused, naming it, unless it repeats the saved value: a
    resumed run must go on learning what it learned (env, reward, agent, networks, schedule)."""
    changed = []
    for key in dict.fromkeys(_override_keys(hydra_cfg)):
        value = OmegaConf.select(given, key, default=None, throw_on_missing=False)
        value = OmegaConf.to_container(value, resolve=True) if OmegaConf.is_config(value) else value
        if key.split(".")[0] in RESUMABLE:
            OmegaConf.update(saved, key, value, merge=False)
            continue
        old = OmegaConf.select(saved, key, default=None, throw_on_missing=False)
        old = OmegaConf.to_container(old, resolve=True) if OmegaConf.is_config(old) else old
        if _plain(value) != _plain(old):
            changed.append(f"{key} (the run has {_plain(old)!r}, the command line {_plain(value)!r})")
    if changed:
        _fail(
            f"resume={given.resume!r} cannot change what the run learns: {'; '.join(changed)}. A resume may "
            f"change only {', '.join(k + ('.*' if k == 'logger' else '') for k in RESUMABLE)}; "
            "start a new run for the rest."
        )
    if saved.buffer_size < saved.total_steps:
        print(
            f"torchrl_sors.train: note: total_steps={saved.total_steps} exceeds the run's buffer_size="
            f"{saved.buffer_size}: from then on the newest {saved.buffer_size} steps are kept.",
            file=sys.stderr,
        )
    return saved


def _plain(value):
    """Enums as their values, for comparing the composed config with the saved one."""
    if isinstance(value, Enum):
        return value.value
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    if isinstance(value, dict):
        return {k: _plain(v) for k, v in value.items()}
    return value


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

    run_dir.mkdir(parents=True, exist_ok=True)
    try:
        trainer = Trainer(train_cfg, run_dir)
    except CheckpointError as err:
        _fail(f"cannot resume from {run_dir}: {err}")
    OmegaConf.save(OmegaConf.structured(train_cfg), run_dir / "config.yaml")  # a refused resume keeps the old

    def request_stop(signum, frame):
        trainer.stop_signal = signum

    signal.signal(signal.SIGINT, request_stop)
    signal.signal(signal.SIGTERM, request_stop)
    try:
        metrics = trainer.train()
    except NonFiniteError as err:
        kept = latest_checkpoint(run_dir / "checkpoints")
        where = f"The last good checkpoint is {kept}." if kept else "No checkpoint was written yet."
        _fail(f"{err}. {where}", code=3)
    except CheckpointError as err:  # a checkpoint could not be written (disk full, file-size limit)
        _fail(str(err), code=1)
    if trainer.stop_signal is not None:
        print(f"stopped by signal {trainer.stop_signal} at env step {trainer.env_steps}; resume with resume={run_dir}")
        sys.exit(128 + trainer.stop_signal)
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
