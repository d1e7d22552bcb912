"""Runs of earlier versions: their saved configs and checkpoints load under today's names."""

from pathlib import Path

import pytest
from omegaconf import OmegaConf

from tests.test_trainer import tiny_config
from torchrl_sors.config import Agent, RewardSource, TrainConfig, apply_preset, run_label
from torchrl_sors.saved_config import LEGACY_AUTO_STEPS, MOVED, REMOVED, load_saved
from torchrl_sors.trainer import Trainer
from torchrl_sors.trainer.resume import implementation_here

RESULTS = Path(__file__).resolve().parents[1] / "benchmarks" / "results"
COMMITTED = sorted(RESULTS.rglob("config.yaml"))


def _old_layout(saved: dict) -> dict:
    """A config in the layout before ``agent.*``: ``agent: NAME`` and the schedule under ``sac.*``."""
    old = dict(saved)
    agent = dict(old.pop("agent"))
    old["agent"] = agent.pop("name")
    old["sac"] = {**old["sac"], **agent}
    return old


def test_an_old_layout_config_loads_as_the_same_run(tmp_path):
    cfg = tiny_config(agent=Agent.td3)
    cfg.agent.batch_size, cfg.agent.gamma = 64, 0.98
    new = OmegaConf.to_container(OmegaConf.structured(cfg), enum_to_str=True)
    OmegaConf.save(OmegaConf.create(_old_layout(new)), tmp_path / "config.yaml")
    assert "batch_size" in OmegaConf.load(tmp_path / "config.yaml").sac  # the old layout, as written then
    loaded, notes = load_saved(tmp_path / "config.yaml")
    assert notes == []
    assert OmegaConf.to_object(loaded) == cfg
    assert run_label(OmegaConf.load(tmp_path / "config.yaml")) == run_label(cfg) == "sors_td3"


@pytest.mark.parametrize("path", COMMITTED, ids=[str(p.parent.relative_to(RESULTS)) for p in COMMITTED])
def test_every_committed_run_config_loads_with_its_schedule_under_agent(path):
    raw = OmegaConf.load(path)
    cfg = OmegaConf.to_object(load_saved(path)[0])
    implementation_here(cfg, given=[])  # as a resume here does: a saved kernel this CPU lacks goes back to auto
    cfg = apply_preset(cfg)
    assert isinstance(cfg, TrainConfig)
    for old, new in MOVED.items():
        if OmegaConf.select(raw, old) is not None:
            assert OmegaConf.select(OmegaConf.structured(cfg), new) == OmegaConf.select(raw, old)
    assert run_label(raw) == run_label(cfg)  # the plot groups old runs as before


def test_a_checkpoint_with_the_earlier_key_names_resumes(tmp_path):
    # Before one name per idea: "sac_updates", "algo", and the reward learner's "trained_net".
    cfg = tiny_config()
    trainer = Trainer(cfg, tmp_path / "new")
    trainer.train()
    state = trainer.state_dict()
    state["sac_updates"] = state.pop("agent_updates")
    state["algo"] = state.pop("run_label")
    for key in ("reward_source", "agent"):  # the oldest checkpoints named only the algo
        state.pop(key)
    learner = state["reward_learner"]
    learner["trained_net"] = learner.pop("trained_network")
    later = tiny_config()
    later.total_steps = 1500
    resumed = Trainer(later, tmp_path / "old")
    resumed.load_state(state)
    assert (resumed.agent_updates, resumed.reward_updates) == (trainer.agent_updates, trainer.reward_updates)
    for p, q in zip(resumed.reward.reward_network.parameters(), trainer.reward.reward_network.parameters()):
        assert p.equal(q)
    assert cfg.reward.source == RewardSource.sors


# ---- configs written by earlier versions (tests/data/, each naming the commit it came from) ------

DATA = Path(__file__).resolve().parent / "data"
OLDEST = DATA / "saved_config_15fdd17_hopper_sac_dense.yaml"  # the first committed run config
TD3_BEFORE_IMPL = DATA / "saved_config_5be7ac1_hopper_sors_td3.yaml"  # a TD3 run from before td3.impl
ASYNC_ON = DATA / "saved_config_6429a88_async_collection.yaml"  # async_collection: true, as run

#: Each removed option's default when it was removed (git show 8f6e7d1^:torchrl_sors/config.py; none
#: changed default in its lifetime), pinned here apart from ``REMOVED`` itself.
OLD_DEFAULTS = {
    "compile": False,
    "async_collection": False,
    "reward.relabel_cache": True,
    "reward.chunk_size": 1024,
    "flush_denormal": True,
    "keep_freed_memory": True,
}


def _removed_notes(notes: list[str]) -> list[str]:
    return [note for note in notes if any(note.startswith(f"{key}=") for key in REMOVED)]


def test_every_removed_option_has_its_old_default():
    assert {key: default for key, (default, _) in REMOVED.items()} == OLD_DEFAULTS


def test_a_committed_config_with_a_removed_option_away_from_its_default_keeps_the_note():
    assert OmegaConf.load(ASYNC_ON).async_collection is True  # the fixture as committed
    loaded, notes = load_saved(ASYNC_ON)
    assert notes == ["async_collection=true is no longer an option: collection runs in the training process"]
    assert "async_collection" not in loaded


@pytest.mark.parametrize("path", [OLDEST, TD3_BEFORE_IMPL], ids=["15fdd17", "5be7ac1"])
def test_removed_options_at_their_old_default_give_no_note(path):
    assert _removed_notes(load_saved(path)[1]) == []


@pytest.mark.parametrize("key", list(OLD_DEFAULTS))
def test_a_removed_option_gets_a_note_exactly_when_it_differs_from_its_old_default(tmp_path, key):
    default = OLD_DEFAULTS[key]
    other = (not default) if isinstance(default, bool) else 512
    for value, noted in ((default, False), (other, True), (None, True)):
        saved = OmegaConf.load(TD3_BEFORE_IMPL)  # a real config of that time; only `key` changes
        OmegaConf.update(saved, key, value, force_add=True)
        OmegaConf.save(saved, tmp_path / "config.yaml")
        notes = _removed_notes(load_saved(tmp_path / "config.yaml")[1])
        shown = "null" if value is None else str(value).lower()
        assert notes == ([f"{key}={shown} is no longer an option: {REMOVED[key][1]}"] if noted else []), value


def test_a_td3_run_from_before_td3_impl_goes_on_with_torchrls_eager_td3loss():
    # td3.impl arrived in 4805668 (compiled, the default since); the runs before it ran TD3Loss eagerly
    raw = OmegaConf.load(TD3_BEFORE_IMPL)
    assert raw.agent == "td3" and "impl" not in raw.td3
    loaded, _ = load_saved(TD3_BEFORE_IMPL)
    assert loaded.td3.impl == "torchrl"
    assert OmegaConf.to_object(loaded).td3.impl == "torchrl"


@pytest.mark.parametrize("path", [OLDEST, ASYNC_ON], ids=["15fdd17", "6429a88"])
def test_any_config_from_before_td3_impl_loads_with_td3_impl_torchrl(path):
    assert "td3" not in OmegaConf.load(path)  # SAC runs from before TD3 existed
    assert load_saved(path)[0].td3.impl == "torchrl"


RUN_CONFIGS = [p for p in COMMITTED if p.parent.name != ".hydra"]  # resolved as each run started (train.py)


@pytest.mark.parametrize("path", RUN_CONFIGS, ids=[str(p.parent.relative_to(RESULTS)) for p in RUN_CONFIGS])
def test_every_committed_run_goes_on_with_the_reward_estimator_it_ran(path):
    # whole episodes before reward.steps_per_episode existed, uniform draws before reward.subset_draw:
    # not today's defaults (steps_per_episode=auto, stratified), which a resume must not switch to
    raw = OmegaConf.load(path).get("reward", {})
    cfg = OmegaConf.to_object(load_saved(path)[0])
    implementation_here(cfg, given=[])  # a saved kernel this CPU lacks goes back to auto, as a resume does
    cfg = apply_preset(cfg)
    assert cfg.reward.steps_per_episode == raw.get("steps_per_episode")
    assert cfg.reward.subset_draw == raw.get("subset_draw", "uniform")
    assert cfg.reward.common_offsets is raw.get("common_offsets", False)


def test_a_sors_config_from_before_the_estimator_keys_keeps_whole_episodes():
    raw = OmegaConf.load(TD3_BEFORE_IMPL)
    assert raw.reward.source == "sors" and "steps_per_episode" not in raw.reward
    cfg = apply_preset(OmegaConf.to_object(load_saved(TD3_BEFORE_IMPL)[0]))
    assert (cfg.reward.steps_per_episode, cfg.reward.subset_draw, cfg.reward.common_offsets) == (None, "uniform", False)
    fresh = TrainConfig(env=cfg.env, algo="sors")  # a new run asking for K steps: stratified, common offsets
    fresh.reward.steps_per_episode = 50
    fresh = apply_preset(fresh)
    assert (fresh.reward.steps_per_episode, fresh.reward.subset_draw, fresh.reward.common_offsets) == (
        50,
        "stratified",
        True,
    )


def test_hydras_record_of_a_run_from_when_auto_was_the_default_loads_as_it_ran():
    # e8d474b-57a5015: reward.steps_per_episode=auto, K=50 for SORS under the released preset
    for run in sorted(RESULTS.glob("*/runs_s50c/*_sors_seed0")):
        assert OmegaConf.load(run / ".hydra" / "config.yaml").reward.steps_per_episode == "auto"
        loaded = apply_preset(OmegaConf.to_object(load_saved(run / ".hydra" / "config.yaml")[0]))
        assert (
            loaded.reward.steps_per_episode
            == LEGACY_AUTO_STEPS
            == OmegaConf.load(run / "config.yaml").reward.steps_per_episode
        )
        assert loaded.reward.common_offsets is True
