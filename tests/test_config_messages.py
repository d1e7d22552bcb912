"""What the config's refusals say: only the settings the user gave (issue 35, item 9)."""

import re

import pytest
from omegaconf import OmegaConf

from tests.test_train_cli import ROOT, SMOKE, train
from torchrl_sors.config import TrainConfig


def compose(**groups):
    """``TrainConfig`` from ``+env=hopper +experiment=smoke`` and ``GROUP=NAME`` choices (conf/GROUP/NAME.yaml),
    with ``algo``, as the CLI composes them."""
    conf = ROOT / "torchrl_sors" / "conf"
    algo = groups.pop("algo", None)
    parts = [OmegaConf.structured(TrainConfig), OmegaConf.load(conf / "experiment" / "smoke.yaml")]
    parts.append({"env": {"name": "hopper", "id": "Hopper-v5"}, "algo": algo})
    parts += [{group: OmegaConf.load(conf / group / f"{name}.yaml")} for group, name in groups.items()]
    return OmegaConf.to_object(OmegaConf.merge(*parts))


@pytest.mark.parametrize(
    ("given", "message"),
    [
        (
            {"algo": "sac", "reward": "sors"},
            "config: algo=sac means reward=delayed agent=sac, but reward=sors was given; "
            "drop algo= to choose reward= and agent= freely.",
        ),
        (
            {"algo": "sors", "agent": "td3"},
            "config: algo=sors means reward=sors agent=sac, but agent=td3 was given; ",
        ),
        (
            {"algo": "sac_dense", "reward": "rrd", "agent": "td3"},
            "config: algo=sac_dense means reward=dense agent=sac, but reward=rrd agent=td3 were given; ",
        ),
    ],
    ids=["reward", "agent", "both"],
)
def test_issue35_item9_an_algo_that_contradicts_reward_or_agent_names_only_what_was_given(given, message):
    with pytest.raises(ValueError, match=re.escape(message)) as err:
        compose(**given)
    assert "None" not in str(err.value)


def test_issue35_item9_algo_sac_reward_sors_stops_the_cli_naming_only_what_was_given(tmp_path):
    out = train(*SMOKE, "logger.wandb=disabled", "algo=sac", "reward=sors", cwd=tmp_path, check=False)
    assert out.returncode == 2 and "Traceback" not in out.stderr
    assert "algo=sac means reward=delayed agent=sac, but reward=sors was given;" in out.stderr
    assert "None" not in out.stderr
