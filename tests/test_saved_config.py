"""Runs of earlier versions: their saved configs and checkpoints load under today's names."""

from pathlib import Path

import pytest
from omegaconf import OmegaConf

from tests.test_trainer import tiny_config
from torchrl_sors.config import Agent, RewardSource, TrainConfig, apply_preset, run_label
from torchrl_sors.saved_config import MOVED, load_saved
from torchrl_sors.trainer import Trainer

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
    cfg = apply_preset(OmegaConf.to_object(load_saved(path)[0]))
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
