"""A run's saved ``config.yaml`` read back into the schema of this version (resume, analysis scripts)."""

from __future__ import annotations

from omegaconf import DictConfig, OmegaConf

from torchrl_sors.config import TrainConfig

__all__ = ["LEGACY_AUTO_STEPS", "LEGACY_SUBSETS", "LEGACY_TD3_IMPL", "MOVED", "REMOVED", "load_saved"]

#: ``td3.impl`` of a config saved before the option (commit 4805668): TD3 then ran TorchRL's
#: ``TD3Loss`` eagerly, today's ``td3.impl=torchrl``; ``compiled`` is the default of new runs only.
LEGACY_TD3_IMPL = "torchrl"

#: The reward estimator's keys of a config saved before each existed, as those runs ran: whole episodes
#: before reward.steps_per_episode; uniform draws before reward.subset_draw (stratified and
#: reward.steps_per_episode=auto are the defaults of new runs only).
LEGACY_SUBSETS = {"steps_per_episode": None, "subset_draw": "uniform", "common_offsets": False}

#: ``reward.steps_per_episode=auto``, the default between e8d474b and 57a5015 (Hydra's unresolved
#: ``.hydra/config.yaml`` of those runs names it): K=50 for ``reward=sors`` under the released preset.
LEGACY_AUTO_STEPS = 50

#: Keys since renamed: a saved run config that names the old key loads with the new one.
MOVED = {f"sac.{k}": f"agent.{k}" for k in ("batch_size", "update_every", "updates_per_round", "gamma", "polyak")}


#: Options since removed: each with its default when it was removed (none changed default in its
#: lifetime; ``git show 8f6e7d1^:torchrl_sors/config.py``) and the one path that remains. A saved run
#: config that names them still loads (``load_saved``), the run going on with that path; a value
#: other than that default gets a note.
REMOVED = {
    "compile": (False, "the losses are compiled with sac.impl=compiled"),
    "async_collection": (False, "collection runs in the training process"),
    "reward.relabel_cache": (True, "learned rewards are always cached per row and reward round"),
    "reward.chunk_size": (1024, "reward.kernel=chunked was removed; auto takes onednn or autograd"),
    "flush_denormal": (True, "fp32 denormals are always flushed to zero"),
    "keep_freed_memory": (True, "glibc always keeps freed memory mapped"),
}


def _shown(value) -> str:
    """``value`` as a command line writes it (``true``, ``null``, ``512``)."""
    return "null" if value is None else str(value).lower() if isinstance(value, bool) else str(value)


def load_saved(path) -> tuple[DictConfig, list[str]]:
    """A run's saved ``config.yaml`` merged into the schema, and a note per removed option it set.

    Removed options are dropped; ``sac.impl=fused`` becomes ``compiled`` (the same losses, to float
    summation order) and ``reward.kernel=chunked`` becomes ``auto``; a config saved before
    ``td3.impl`` existed goes on with TD3's eager update (``LEGACY_TD3_IMPL``), the one it ran with,
    and one saved before the reward estimator's keys with the estimator it ran (``LEGACY_SUBSETS``).
    Renamed keys (``MOVED``; the agent's name, once ``agent: sac``, is ``agent.name``) load under
    their new names."""
    saved = OmegaConf.load(path)
    notes = []
    if "agent" in saved and not OmegaConf.is_dict(saved.agent):  # agent: sac (a plain name until 0.2)
        name = saved.pop("agent")
        saved.agent = {"name": name}
    for old, new in MOVED.items():
        parent, _, name = old.rpartition(".")
        node = OmegaConf.select(saved, parent)
        if node is not None and name in node:
            OmegaConf.update(saved, new, node.pop(name), merge=True)
    for key, (default, what) in REMOVED.items():
        parent, _, name = key.rpartition(".")
        node = OmegaConf.select(saved, parent) if parent else saved
        if node is not None and name in node:
            value = node.pop(name)
            if type(value) is not type(default) or value != default:  # True == 1, yet not the default
                notes.append(f"{key}={_shown(value)} is no longer an option: {what}")
    if OmegaConf.select(saved, "td3.impl") is None:  # saved before td3.impl: TD3 ran TD3Loss eagerly
        OmegaConf.update(saved, "td3.impl", LEGACY_TD3_IMPL, force_add=True)
    reward = saved.get("reward") or {}
    for key, value in LEGACY_SUBSETS.items():
        if key not in reward:
            OmegaConf.update(saved, f"reward.{key}", value, force_add=True)
    if OmegaConf.select(saved, "reward.steps_per_episode") == "auto":  # e8d474b-57a5015: K=50 for SORS, released
        sors = OmegaConf.select(saved, "reward.source") in (None, "sors") and saved.get("algo") in (None, "sors")
        released = saved.get("preset", "released") == "released"
        OmegaConf.update(saved, "reward.steps_per_episode", LEGACY_AUTO_STEPS if sors and released else None)
    for key, old, new in (("sac.impl", "fused", "compiled"), ("reward.kernel", "chunked", "auto")):
        if OmegaConf.select(saved, key) == old:
            OmegaConf.update(saved, key, new)
            notes.append(f"{key}={old} is no longer an option: the run goes on with {key}={new}")
    return OmegaConf.merge(OmegaConf.structured(TrainConfig), saved), notes
