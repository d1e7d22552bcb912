"""A run's saved ``config.yaml`` read back into the schema of this version (resume, analysis scripts)."""

from __future__ import annotations

from omegaconf import DictConfig, OmegaConf

from torchrl_sors.config import TrainConfig

__all__ = ["MOVED", "REMOVED", "load_saved"]

#: Keys since renamed: a saved run config that names the old key loads with the new one.
MOVED = {f"sac.{k}": f"agent.{k}" for k in ("batch_size", "update_every", "updates_per_round", "gamma", "polyak")}


#: Options since removed, each with the one path that remains: a saved run config that names them
#: still loads (``load_saved``), the run going on with that path.
REMOVED = {
    "compile": "the losses are compiled with sac.impl=compiled",
    "async_collection": "collection runs in the training process",
    "reward.relabel_cache": "learned rewards are always cached per row and reward round",
    "reward.chunk_size": "reward.kernel=chunked was removed; auto takes onednn or autograd",
    "flush_denormal": "fp32 denormals are always flushed to zero",
    "keep_freed_memory": "glibc always keeps freed memory mapped",
}


def load_saved(path) -> tuple[DictConfig, list[str]]:
    """A run's saved ``config.yaml`` merged into the schema, and a note per removed option it set.

    Removed options are dropped; ``sac.impl=fused`` becomes ``compiled`` (the same losses, to float
    summation order) and ``reward.kernel=chunked`` becomes ``auto``; a run from before ``td3.impl``
    goes on with TD3's eager update (``torchrl``), the one it ran with. Renamed keys (``MOVED``; the
    agent's name, once ``agent: sac``, is ``agent.name``) load under their new names."""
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
    for key, what in REMOVED.items():
        parent, _, name = key.rpartition(".")
        node = OmegaConf.select(saved, parent) if parent else saved
        if node is not None and name in node:
            if OmegaConf.select(saved, key) not in (None, False, True, 1024):  # not a removed default
                notes.append(f"{key}={OmegaConf.select(saved, key)} is no longer an option: {what}")
            node.pop(name)
    if "td3" in saved and "impl" not in saved.td3:  # runs before td3.impl ran TD3Loss eagerly: go on so
        saved.td3.impl = "torchrl"
    for key, old, new in (("sac.impl", "fused", "compiled"), ("reward.kernel", "chunked", "auto")):
        if OmegaConf.select(saved, key) == old:
            OmegaConf.update(saved, key, new)
            notes.append(f"{key}={old} is no longer an option: the run goes on with {key}={new}")
    return OmegaConf.merge(OmegaConf.structured(TrainConfig), saved), notes
