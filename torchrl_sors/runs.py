"""Run directories as the plot and stats read them: a run's config, its evaluation curve and scalar
CSVs, the grouping of runs into lines (which must differ only in their seed), and fixed reference
policies' returns (``benchmarks/untrained.py``)."""

from __future__ import annotations

import csv
import dataclasses
import warnings
from collections import defaultdict
from dataclasses import dataclass, field
from functools import reduce
from pathlib import Path

import numpy as np
from omegaconf import OmegaConf

from torchrl_sors.config import run_label
from torchrl_sors.saved_config import load_saved
from torchrl_sors.trainer.resume import IMPLEMENTATION

__all__ = ["CSV", "IGNORED", "LABELS", "Reference", "Run", "aggregate", "check_groups", "load_reference", "load_runs"]

CSV = Path("logs", "scalars", "eval", "true_return.csv")
LABELS = {
    "sors": "SORS",
    "sac": "SAC (delayed reward)",
    "sac_dense": "SAC (dense reward)",
    "rrd_sac": "RRD + SAC",
    "ircr_sac": "IRCR + SAC",
    "sors_td3": "SORS + TD3",
    "delayed_td3": "TD3 (delayed reward)",
}

#: Config keys that runs of one line may differ in (with every key below them): the seed; bookkeeping
#: (``resume`` is where a run was continued from, ``logger.*`` what it logged to, ``checkpoint_interval``
#: how often it saved: none changes the updates); the thread count; the implementation-only keys, which
#: choose how the same updates are computed, not what is learned (``sac.impl``/``td3.impl``: compiled or
#: TorchRL's loss, the same losses to float summation order; ``collection``: lean or TorchRL's collector of
#: the same env steps; ``reward.kernel``/``reward.precision``: how the reward net's SGD step runs, bf16 or
#: fp32 products; ``reward.concurrent``: reward rounds on a thread, as the resume rules treat them); and
#: ``algo``, ``reward.source``, ``agent.name``, which the line's method already fixes (an old config without
#: ``reward.source`` names the same pair). Everything else counts: ``total_steps`` (another budget is another
#: line), ``eval_episodes`` (another measurement), ``reward.steps_per_episode`` (another estimator), ...
IGNORED = ("seed", "resume", "logger", "checkpoint_interval", *IMPLEMENTATION, "algo", "reward.source", "agent.name")


@dataclass
class Run:
    """One training run: its evaluation curve (true return against env steps) and where it came from."""

    env: str
    method: str
    seed: int
    steps: np.ndarray
    returns: np.ndarray
    path: Path
    #: its config flattened (``"reward.num_pairs": 10``), as this version names the keys, less ``IGNORED``
    settings: dict = field(default_factory=dict, repr=False)


def _read_csv(path: Path) -> tuple[np.ndarray, np.ndarray]:
    values = {}  # step -> value; a repeated step (resumed run) keeps its last value
    for line in path.read_text().splitlines():
        try:
            step, value = line.split(",")
            values[int(float(step))] = float(value)
        except ValueError:  # blank, header-like or half-written line
            continue
    steps = np.array(sorted(values), dtype=np.int64)
    return steps, np.array([values[s] for s in steps.tolist()], dtype=np.float64)


def _ignored(key: str) -> bool:
    return any(key == k or key.startswith(k + ".") for k in IGNORED)


def _flatten(node, prefix: str = "") -> dict:
    out = {}
    for key, value in node.items():
        if isinstance(value, dict):
            out.update(_flatten(value, f"{prefix}{key}."))
        else:
            out[f"{prefix}{key}"] = tuple(value) if isinstance(value, list) else value
    return out


def _settings(path: Path) -> dict:
    """The run's config, flattened, as :func:`~torchrl_sors.saved_config.load_saved` reads it into this
    version's names (old layouts compare in today's names; a removed option's note is about how, not what),
    less the ``IGNORED`` keys."""
    try:
        cfg, _notes = load_saved(path)
    except Exception as err:  # noqa: BLE001 - a config this schema cannot read: compared as saved
        warnings.warn(f"{path}: not readable into this version's config ({err}); compared as saved", stacklevel=3)
        cfg = OmegaConf.load(path)
    flat = _flatten(OmegaConf.to_container(cfg, resolve=False, throw_on_missing=False, enum_to_str=True))
    return {key: value for key, value in flat.items() if not _ignored(key)}


def load_runs(paths) -> list[Run]:
    """Finds and loads every run directory at or below ``paths`` (runs without any evaluation are skipped;
    a run whose last evaluation is short of its ``total_steps`` is loaded with a warning). Loading checks
    nothing across runs: :func:`check_groups` does."""
    dirs = set()
    for root in map(Path, paths):
        dirs.update(c.parent.resolve() for c in [root / "config.yaml", *root.rglob("config.yaml")] if c.is_file())
    runs = []
    for d in sorted(d for d in dirs if (d / CSV).is_file()):
        cfg = OmegaConf.load(d / "config.yaml")
        meta = {key: OmegaConf.select(cfg, key) for key in ("env.name", "seed")}
        if None in meta.values():
            raise ValueError(f"{d / 'config.yaml'} lacks one of env.name, seed: {meta}")
        meta["method"] = run_label(cfg)  # the shorthand (sors, sac, sac_dense) or SOURCE_AGENT
        subset = OmegaConf.select(cfg, "reward.steps_per_episode", default=None)
        if subset is not None:  # returns from K steps: a line of its own (sors_k100; stratified sors_s100, +c)
            stratified = OmegaConf.select(cfg, "reward.subset_draw", default="uniform") == "stratified"
            common = "c" if OmegaConf.select(cfg, "reward.common_offsets", default=False) else ""
            meta["method"] += f"_s{subset}{common}" if stratified else f"_k{subset}"
        steps, returns = _read_csv(d / CSV)
        if len(steps) == 0:
            warnings.warn(f"skipping {d}: no evaluations in {CSV} yet", stacklevel=2)
            continue
        total = OmegaConf.select(cfg, "total_steps", default=None)
        if total is not None and steps[-1] < total:  # e.g. a sweep stopped mid-run: say so, tables still read it
            warnings.warn(
                f"{d} is unfinished: its last evaluation is at step {steps[-1]} of total_steps={total}; "
                "a table at a later step refuses it (--nearest-before reads that evaluation)",
                stacklevel=2,
            )
        settings = _settings(d / "config.yaml")
        runs.append(Run(str(meta["env.name"]), str(meta["method"]), int(meta["seed"]), steps, returns, d, settings))
    return runs


def _label(method: str) -> str:
    """The line's name: ``LABELS`` of the method, and a split line's settings (``sors [total_steps=1500]``)."""
    base, sep, variant = method.partition(" [")
    return LABELS.get(base, base) + (f" [{variant}" if sep else "")


def _name(run: Run) -> str:
    """The run directory, relative to the current directory where it is below it."""
    try:
        return str(run.path.relative_to(Path.cwd()))
    except ValueError:
        return str(run.path)


_UNSET = "(unset)"


def check_groups(runs, *, split: bool = False) -> list[Run]:
    """``runs``, checked that the runs of each (env, method) line differ only in their seed.

    Runs whose settings (:attr:`Run.settings`: every config key but ``IGNORED``) differ are refused with a
    ``ValueError`` naming the runs and the differing keys; with ``split=True`` they become one line per
    setting instead, the method suffixed by the differing keys (``sors [total_steps=1500]``). Two runs of
    one line with the same seed are refused either way (a line averages one run per seed)."""
    replaced = {}
    for (env, method), group in _groups(runs).items():
        keys = sorted({key for run in group for key in run.settings})
        differing = [k for k in keys if len({repr(r.settings.get(k, _UNSET)) for r in group}) > 1]
        lines = defaultdict(list)  # one line per setting of the differing keys
        for run in group:
            variant = ", ".join(f"{k}={_shown(run.settings.get(k, _UNSET))}" for k in differing)
            lines[f"{method} [{variant}]" if variant else method].append(run)
        if differing and not split:
            shown = "; ".join(
                f"[{line.partition(' [')[2]} in {', '.join(map(_name, rs))}" for line, rs in lines.items()
            )
            raise ValueError(
                f"{env}/{_label(method)}: runs of one line must differ only in their seed, but these differ in "
                f"{', '.join(differing)}: {shown}. Pass the run directories of one setting, "
                "or --split-settings for one line per setting"
            )
        for line, members in lines.items():
            seeds = defaultdict(list)
            for run in members:
                seeds[run.seed].append(run)
            for seed, same in seeds.items():
                if len(same) > 1:
                    raise ValueError(
                        f"{env}/{_label(line)}: {len(same)} runs have seed {seed} ({', '.join(map(_name, same))}) "
                        "and the same settings; a line averages one run per seed: pass only one of them"
                    )
            if line != method:
                replaced.update({id(run): dataclasses.replace(run, method=line) for run in members})
    return [replaced.get(id(run), run) for run in runs]


def _shown(value) -> str:
    if isinstance(value, tuple):
        return "[" + ",".join(map(_shown, value)) + "]"
    return "null" if value is None else str(value).lower() if isinstance(value, bool) else str(value)


@dataclass
class Reference:
    """A fixed policy's returns on an env's eval envs (a ``--reference`` CSV's rows of one env and policy)."""

    env: str
    policy: str
    returns: dict[int, np.ndarray]  # seed -> its episodes' returns
    source: str  # the CSV it came from

    @property
    def label(self) -> str:
        return self.policy.replace("_", " ")

    def seed_means(self) -> np.ndarray:
        """Per seed (ascending) the mean over its episodes."""
        return np.array([self.returns[s].mean() for s in sorted(self.returns)])


def load_reference(paths) -> list[Reference]:
    """The rows of CSVs with the columns ``env,policy,seed,episode,return,length`` (``benchmarks/untrained.py``),
    one :class:`Reference` per (env, policy). A ``ValueError`` names a file that lacks a column."""
    refs = []
    for path in map(Path, paths or ()):
        rows = defaultdict(lambda: defaultdict(list))
        with path.open(newline="") as f:
            reader = csv.DictReader(f)
            missing = {"env", "policy", "seed", "return"} - set(reader.fieldnames or ())
            if missing:
                raise ValueError(f"--reference {path}: lacks the column(s) {', '.join(sorted(missing))}")
            for row in reader:
                rows[row["env"], row["policy"]][int(row["seed"])].append(float(row["return"]))
        for (env, policy), seeds in rows.items():
            refs.append(Reference(env, policy, {s: np.array(v) for s, v in seeds.items()}, str(path)))
    return refs


def _ema(x: np.ndarray, alpha: float) -> np.ndarray:
    out = np.array(x, dtype=np.float64)
    for t in range(1, len(out)):
        out[t] = alpha * out[t - 1] + (1 - alpha) * out[t]
    return out


def _order(key):
    env, method = key
    base = method.partition(" [")[0]
    return env, list(LABELS).index(base) if base in LABELS else len(LABELS), method


def _groups(runs) -> dict:
    groups = defaultdict(list)
    for run in runs:
        groups[run.env, run.method].append(run)
    return {key: groups[key] for key in sorted(groups, key=_order)}


def aggregate(runs, ema: float = 0.0) -> dict:
    """Maps (env, method) to (steps, mean, std, n seeds) over the steps that all of the group's seeds evaluated."""
    result = {}
    for key, group in _groups(runs).items():
        shared = reduce(np.intersect1d, [r.steps for r in group])
        curves = np.stack([_ema(r.returns, ema)[np.isin(r.steps, shared)] for r in group])
        result[key] = (shared, curves.mean(0), curves.std(0), len(group))
    return result


def _values_at(group, step) -> np.ndarray | None:
    """Each seed's last evaluation at or before ``step`` (None if some seed has none)."""
    idx = [_index_at(r, step) for r in group]
    return None if min(idx) < 0 else np.array([r.returns[i] for r, i in zip(group, idx)])


def _index_at(run: Run, step: int) -> int:
    """The index of the run's last evaluation at or before ``step`` (-1 if none)."""
    return int(np.searchsorted(run.steps, step, side="right")) - 1
