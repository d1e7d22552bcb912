"""The benchmark scripts run (no timing is asserted: speed is reported, not tested)."""

import subprocess
import sys
from pathlib import Path

BENCH = Path(__file__).parents[1] / "benchmarks"


def run(script, *args):
    out = subprocess.run([sys.executable, str(BENCH / script), *args], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    return out.stdout


def test_reward_update_benchmark_prints_every_preset_path_and_precision():
    from torchrl_sors.modules.onednn_kernel import onednn_available

    args = ("--repeats", "1", "--episode-steps", "20", "--precisions", "fp32")
    lines = [line for line in run("reward_update.py", *args).splitlines() if "ms" in line]
    paths = {"autograd", "onednn"} if onednn_available() else {"autograd"}
    assert len(lines) == 2 * len(paths) and {"released", "paper"} == {line.split()[0].split("=")[1] for line in lines}
    assert {line.split()[1] for line in lines} == paths


def test_collection_floor_benchmark_prints_its_four_loops():
    lines = [line for line in run("collection_floor.py", "--steps", "100").splitlines() if "ms/step" in line]
    assert len(lines) == 4 and any("LeanCollector" in line for line in lines)


def test_throughput_benchmark_reports_steps_and_split():
    out = run("throughput.py", "--algo", "sac", "--steps", "100")
    assert "env steps/s over 100 steps" in out and "agent_update=" in out and "collect=" in out
    assert "start-up (imports, env, nets)" in out


def test_round_profile_splits_the_window_into_phases_that_add_up_and_counts_flops():
    out = run("round_profile.py", "--env", "Hopper-v5", "--steps", "1000")
    assert "1 reward rounds (100 SGD steps)" in out  # one reward round inside the window
    rows = [line.split(" | ") for line in out.splitlines() if line.startswith("| ") and " % |" in line]
    assert len(rows) == 9
    shares = [float(row[-1].rstrip(" %|")) for row in rows]
    assert abs(sum(shares) - 100.0) < 0.5  # collection is the rest: the phases cover the window
    timed = {row[0].lstrip("| "): float(row[1]) for row in rows}
    assert timed["reward: loss forward"] > 0 and timed["SAC: update (compiled)"] > 0
    flops = next(line for line in out.splitlines() if line.startswith("FLOPs:"))
    assert float(flops.split("reward SGD step ")[1].split(" MFLOP")[0]) > 0
    assert sum(line.startswith("floor ") for line in out.splitlines()) == 3


def test_reward_alignment_restores_a_sors_run_and_agrees_with_its_own_diagnostics(tmp_path):
    import numpy as np
    from omegaconf import OmegaConf

    sys.path.insert(0, str(BENCH))
    try:
        import reward_alignment
    finally:
        sys.path.remove(str(BENCH))
    from tests.test_trainer import tiny_config
    from torchrl_sors.config import Algo
    from torchrl_sors.rewards.diagnostics import reward_diagnostics
    from torchrl_sors.trainer import Trainer

    run_dir = tmp_path / "run"
    cfg = tiny_config()
    trainer = Trainer(cfg, run_dir)
    trainer.train()
    OmegaConf.save(OmegaConf.structured(cfg), run_dir / "config.yaml")  # as train.py writes it
    files = {p: p.stat().st_mtime_ns for p in run_dir.rglob("*")}
    restored = reward_alignment.restore(run_dir, tmp_path / "copy")
    assert restored.env_steps == trainer.env_steps and restored.reward_updates == trainer.reward_updates
    # over the run's own Kendall window, the same tau as the trainer's diagnostic
    a = reward_alignment.alignment(restored, cfg.reward.kendall_episodes)
    assert (
        a["tau"]
        == reward_diagnostics(trainer.reward, trainer.storage, cfg.reward.kendall_episodes)["reward/kendall_tau"]
    )
    index, episode_id, _ = trainer.reward.pairs.latest_episodes(cfg.reward.kendall_episodes)
    steps = trainer.storage[index]
    learned = (
        trainer.reward.reward_network.reward(trainer.reward.reward_network.inputs(steps))
        .reshape(-1)
        .detach()
        .double()
        .numpy()
    )
    true = steps["next", "dense_reward"].reshape(-1).double().numpy()
    assert a["steps"] == len(true) and np.isclose(a["step_r"], np.corrcoef(learned, true)[0, 1])
    ids = episode_id.numpy()
    means = [np.bincount(ids, v) / np.bincount(ids) for v in (learned, true)]
    within = np.corrcoef(learned - means[0][ids], true - means[1][ids])[0, 1]
    assert np.isclose(a["within_r"], within)
    restored.reward.learner.close()
    trainer.reward.learner.close()
    assert {p: p.stat().st_mtime_ns for p in run_dir.rglob("*")} == files  # the run dir is only read
    # the command line prints one row per run, and refuses a run without a learned reward
    out = run("reward_alignment.py", str(run_dir), "--episodes", "5")
    assert f"| run | {trainer.env_steps} | 5 |" in out
    sac_dir = tmp_path / "sac"
    sac_dir.mkdir()
    OmegaConf.save(OmegaConf.structured(tiny_config(algo=Algo.sac)), sac_dir / "config.yaml")
    fail = subprocess.run(
        [sys.executable, str(BENCH / "reward_alignment.py"), str(sac_dir)], capture_output=True, text=True
    )
    assert fail.returncode != 0 and "not sors" in fail.stderr


def test_agent_update_benchmark_times_td3_compiled_against_torchrls_eager_loss():
    out = run("agent_update.py", "--agent", "td3", "--updates", "6")
    assert "td3 compile (first calls)" in out and "td3 compiled:" in out and "td3 eager:" in out
    assert "td3 ratio eager / compiled" in out


def test_env_check_reports_the_v5_task_and_a_delay_that_keeps_every_episodes_return():
    out = run("env_check.py", "--envs", "humanoid", "--episodes", "2", "--steps", "200")
    assert "Humanoid-v5: obs 348, act 17, max episode steps 1000, delay 20" in out
    assert "'cfrc_ext': 78" in out and "random actions, 2 episodes" in out
    gap = float(out.rsplit("episode return ", 1)[1].split()[0])
    assert gap < 1e-3
    bad = [sys.executable, str(BENCH / "env_check.py"), "--envs", "hoper"]
    fail = subprocess.run(bad, capture_output=True, text=True)
    assert fail.returncode != 0 and "'hoper'" in fail.stderr and "'hopper'" in fail.stderr


def test_untrained_zero_action_returns_are_rolled_out_on_the_trainers_own_eval_env(tmp_path):
    import csv

    import torch
    from omegaconf import OmegaConf

    from tests.test_trainer import tiny_config
    from torchrl_sors.trainer import Trainer

    cfg = tiny_config(seed=1)
    cfg.eval_episodes = 2
    run_dir = tmp_path / "run"
    trainer = Trainer(cfg, run_dir)  # its eval env, as the step-0 evaluation finds it
    OmegaConf.save(OmegaConf.structured(cfg), run_dir / "config.yaml")
    zero = torch.zeros(trainer.eval_env.action_spec.shape)
    expected = []
    for _ in range(cfg.eval_episodes):
        td = trainer.eval_env.rollout(200, lambda td: td.set("action", zero.clone()), break_when_any_done=True)
        expected.append((td["next", "dense_reward"].sum().item(), td.numel()))
    out = tmp_path / "untrained.csv"
    assert "hopper: zero action" in run("untrained.py", "--runs", str(run_dir), "--seeds", "1", "--out", str(out))
    rows = list(csv.DictReader(out.open()))
    assert list(rows[0]) == ["env", "policy", "seed", "episode", "return", "length"]
    assert [(r["env"], r["policy"], r["seed"], r["episode"]) for r in rows] == [
        ("hopper", "zero_action", "1", "0"), ("hopper", "zero_action", "1", "1")
    ]  # fmt: skip
    for row, (ret, length) in zip(rows, expected):
        assert abs(float(row["return"]) - ret) < 1e-3 and int(row["length"]) == length


def test_ant_survival_splits_the_committed_returns_rebuilds_the_terms_and_probes_standing(tmp_path):
    import csv

    import torch

    sys.path.insert(0, str(BENCH))
    try:
        import ant_survival
    finally:
        sys.path.remove(str(BENCH))
    # the committed SORS seed-0 run at 200k: return 1324.8 in episodes of 840.4 steps
    out = tmp_path / "split.csv"
    table = run("ant_survival.py", "split", "--csv", str(out))
    assert "| sors | 200k | 0 / 1 / 2 | 1325 / 849 / 718 | 840 / 578 / 448 |" in table
    row = next(r for r in csv.DictReader(out.open()) if (r["method"], r["seed"], r["step"]) == ("sors", "0", "200000"))
    assert (row["true_return"], row["episode_length"], row["rest"]) == ("1324.8", "840.4", "484.4")
    # the terms rebuilt from stored (float16) steps match the info dict's
    data, info = ant_survival._gym_episodes(4, 0, "random")
    rebuilt = ant_survival.reward_terms(data, 1000)
    inner = torch.ones(len(info), dtype=torch.bool)
    inner[data.lengths.cumsum(0) - 1] = False
    for i, name in enumerate(("forward", "survive", "ctrl", "contact")):
        assert (rebuilt[name] - info[:, i])[inner].abs().max() < 2e-3, name
    # the learned-reward probe runs end to end on a few random episodes
    data.delayed_reward = data.dense_reward.clone()  # the same returns, all the sampler reads
    data.save(tmp_path / "tiny.npz")
    args = ["reward", str(tmp_path / "tiny.npz"), "--seeds", "0", "--rounds", "1", "--steps-per-round", "2",
            "--max-episode-steps", "20", "--standing-seeds", "0", "--top", "1", "--actions", "8",
            "--ascent-steps", "2", "--csv", str(tmp_path / "learned.csv")]  # fmt: skip
    assert "lengths [20]" in run("ant_survival.py", *args)
    (row,) = csv.DictReader((tmp_path / "learned.csv").open())
    assert row["seed"] == "0" and 0 <= float(row["standing_percentile"]) <= 100 and row["probe_states"] == "2"
