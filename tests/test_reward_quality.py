"""The offline reward benchmark: its datasets, its metrics (against numpy) and its command line."""

import csv
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from omegaconf import OmegaConf

from tests.random_episodes import random_hopper_batches
from torchrl_sors.rewards.offline import SETTINGS, EpisodeDataset, quality, train_offline

SCRIPT = Path(__file__).parents[1] / "benchmarks" / "reward_quality.py"


@pytest.fixture(scope="module")
def hopper_data():
    steps = torch.cat(random_hopper_batches(2400, seed=2))  # ~100 random-action episodes, the last one open
    return steps, EpisodeDataset.from_steps(steps, "hopper", "Hopper-v5")


def _kendall_tau_b(x, y):
    concordant = discordant = tx = ty = 0
    for i in range(len(x)):
        for j in range(i + 1, len(x)):
            sx, sy = np.sign(x[i] - x[j]), np.sign(y[i] - y[j])
            concordant += sx * sy > 0
            discordant += sx * sy < 0
            tx += sx != 0
            ty += sy != 0
    return (concordant - discordant) / np.sqrt(tx * ty)


def test_quality_metrics_equal_numpy_on_a_small_case():
    gen = torch.Generator().manual_seed(0)
    episode_id = torch.repeat_interleave(torch.arange(6), torch.tensor([3, 5, 2, 4, 6, 3]))
    dense = torch.randn(23, generator=gen)
    learned = 0.5 * dense + torch.randn(23, generator=gen)
    learned[:3] = 1.0  # a tie in the learned returns is possible too: tau-b
    q = quality(learned, dense, episode_id)
    ids, lv, dv = episode_id.numpy(), learned.double().numpy(), dense.double().numpy()
    returns = [np.bincount(ids, v) for v in (lv, dv)]
    means = [r / np.bincount(ids) for r in returns]
    assert np.isclose(q["tau"], _kendall_tau_b(*returns))
    assert np.isclose(q["step_r"], np.corrcoef(lv, dv)[0, 1])
    assert np.isclose(q["within_r"], np.corrcoef(lv - means[0][ids], dv - means[1][ids])[0, 1])
    assert np.isclose(q["scale"], lv.std(ddof=1))


def test_a_dataset_holds_the_complete_episodes_and_round_trips(hopper_data, tmp_path):
    steps, data = hopper_data
    traj = steps["collector", "traj_ids"]
    complete = traj[steps["next", "done"].reshape(-1)].unique()
    assert data.num_episodes == len(complete) and int(data.lengths.sum()) < len(steps)  # the open one dropped
    true = torch.tensor([float(steps["next", "dense_reward"][traj == t].sum()) for t in complete.tolist()])
    torch.testing.assert_close(data.dense_returns.float(), true, rtol=1e-5, atol=1e-4)
    data.save(tmp_path / "d.npz")
    loaded = EpisodeDataset.load(tmp_path / "d.npz")
    assert torch.equal(loaded.lengths, data.lengths) and torch.equal(loaded.dense_reward, data.dense_reward)
    torch.testing.assert_close(loaded.observation, data.observation, rtol=1e-3, atol=1e-3)  # float16
    train, test = loaded.split(0.3, seed=0)
    assert train.num_episodes + test.num_episodes == data.num_episodes
    assert sorted(train.lengths.tolist() + test.lengths.tolist()) == sorted(data.lengths.tolist())
    assert test.num_episodes == round(0.3 * data.num_episodes)


@pytest.mark.parametrize("setting", ["fp32", "k25", "rrd", "groups4", "state_only"])
def test_each_setting_trains_with_the_runs_components_and_learns_to_rank(hopper_data, setting):
    train, test = hopper_data[1].split(0.3, seed=0)
    reward, ms = train_offline(train, setting, seed=0, rounds=1, steps_per_round=30)
    with torch.no_grad():
        learned = reward.step_rewards(test.steps())
    reward.close()
    q = quality(learned, test.dense_reward, test.episode_id)
    assert ms > 0 and q["tau"] > 0.3, q  # random-policy Hopper: the return is mostly the episode's length
    if setting == "state_only":
        assert reward.reward_network.in_keys == ["observation"]
    with pytest.raises(ValueError, match="setting='bf32'; expected one of fp32, bf16"):
        train_offline(train, "bf32", seed=0)
    assert set(SETTINGS) >= {"fp32", "bf16", "groups4", "rrd", "paper_net", "state_only"}


def test_the_fp32_reference_stays_fp32_where_the_default_would_take_bf16(hopper_data, monkeypatch):
    """The default precision is auto (bf16 on CPUs with bf16 units): the benchmark's reference must not follow it."""
    from torchrl_sors.modules import onednn_kernel

    monkeypatch.setattr(onednn_kernel, "native_bf16_matmul", lambda: True)
    monkeypatch.setattr(onednn_kernel, "onednn_available", lambda precision="fp32": True)
    train, _ = hopper_data[1].split(0.3, seed=0)
    reward, _ = train_offline(train, "fp32", seed=0, rounds=1, steps_per_round=1)
    reward.close()
    assert reward.learner.loss.precision == "fp32"


def test_the_command_line_builds_a_dataset_runs_resumably_and_tabulates(tmp_path):
    from tests.test_trainer import tiny_config
    from torchrl_sors.trainer import Trainer

    run_dir = tmp_path / "run"
    cfg = tiny_config(algo="sac_dense")
    Trainer(cfg, run_dir).train()
    OmegaConf.save(OmegaConf.structured(cfg), run_dir / "config.yaml")  # as train.py writes it

    def bench(*args):
        out = subprocess.run([sys.executable, str(SCRIPT), *args], capture_output=True, text=True, timeout=300)
        assert out.returncode == 0, out.stderr[-2000:]
        return out.stdout

    data = tmp_path / "hopper_1k.npz"
    assert "complete episodes" in bench("dataset", str(run_dir), "--out", str(data))
    assert EpisodeDataset.load(data).num_episodes >= 10
    results = tmp_path / "results.csv"
    args = ["run", str(data), "--settings", "fp32,k25", "--seeds", "0,1", "--rounds", "1", "--csv", str(results)]
    bench(*args, "--steps-per-round", "5")
    bench(*args, "--steps-per-round", "5")  # done rows are skipped: a stopped sweep goes on
    with results.open() as f:
        rows = list(csv.DictReader(f))
    assert [(r["setting"], r["seed"]) for r in rows] == [("fp32", "0"), ("fp32", "1"), ("k25", "0"), ("k25", "1")]
    table = bench("table", str(results))
    assert "| fp32 | 2 |" in table and "| k25 | 2 |" in table and "(the reference)" in table
    assert "The rule over" not in table
    # issue 37's rule: each metric against fp32's mean - 1 std, then the verdict (no HalfCheetah data: no speed)
    k25 = [r for r in rows if r["setting"] == "k25"]
    fp32 = torch.tensor([float(r["tau"]) for r in rows if r["setting"] == "fp32"], dtype=torch.float64)
    below_tau = sum(float(r["tau"]) for r in k25) / 2 < float(fp32.mean() - fp32.std(unbiased=False))
    assert ("below: tau" in table.split("| k25 |")[1].split("\n")[0]) == below_tau
    ruled = bench("table", str(results), "--rule")
    assert "**The rule over" in ruled and "| k25 | " in ruled.split("The rule over")[1]
    assert "not measured | does not win |" in ruled  # the speed half of the rule needs HalfCheetah
