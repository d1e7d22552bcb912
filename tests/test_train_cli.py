"""The trainer as a user runs it: `python -m torchrl_sors.train ...` in a subprocess."""

import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
from omegaconf import OmegaConf

ROOT = Path(__file__).parents[1]
DEFAULTS = ["+env=hopper", "+experiment=smoke"]
# The CLI tests of launchers, signals, resume and logging run TorchRL's eager losses: compiling the
# updates costs each process 7-40 s here, and the compiled paths are tested in-process
# (test_compiled_sac, test_compiled_td3, test_reward_sources) and through the CLI by the smoke test.
SMOKE = [*DEFAULTS, "sac.impl=torchrl", "td3.impl=torchrl"]


def train(*args, cwd, check=True, timeout=300):
    result = subprocess.run(
        [sys.executable, "-m", "torchrl_sors.train", *args],
        cwd=cwd,
        capture_output=True,
        text=True,
        timeout=timeout,
        env={**os.environ, "WANDB_SILENT": "true"},
    )
    if check and result.returncode != 0:
        raise AssertionError(f"exit {result.returncode}\n{result.stdout[-3000:]}\n{result.stderr[-3000:]}")
    return result


def scalars(run_dir: Path, name: str) -> list[tuple[int, float]]:
    rows = (run_dir / "logs" / "scalars" / f"{name}.csv").read_text().split()
    return [(int(s), float(v)) for s, v in (row.split(",") for row in rows)]


def test_smoke_run_updates_reward_and_sac_and_writes_logs_and_checkpoint(tmp_path):
    run_dir = tmp_path / "run"
    out = train(*DEFAULTS, f"hydra.run.dir={run_dir}", cwd=tmp_path)  # every default, the compiled SAC update too
    assert "done: 1500 env steps" in out.stdout
    assert scalars(run_dir, "counters/reward_updates")[-1][1] >= 1
    assert scalars(run_dir, "counters/agent_updates")[-1][1] >= 1
    steps = [s for s, _ in scalars(run_dir, "eval/true_return")]
    assert steps == [0, 500, 1000, 1500]
    for name in ("reward/accuracy", "reward/kendall_tau", "sac/loss_qvalue", "sac/alpha", "train/true_return"):
        assert scalars(run_dir, name)
    assert (run_dir / "checkpoints" / "latest").read_text() == "step_000001500"
    assert (run_dir / "config.yaml").is_file()
    assert list((run_dir / "wandb").glob("offline-run-*"))  # wandb offline by default


def test_reward_and_agent_choices_run_and_sweep_into_named_dirs_and_one_plot(tmp_path):
    """reward=/agent= through the CLI: a sweep over two pairs, then the plot puts both on one figure."""
    sweep = tmp_path / "sweep"
    train(
        "-m", *SMOKE, "reward=rrd,ircr", "agent=td3", "logger.wandb=disabled", f"hydra.sweep.dir={sweep}",
        cwd=tmp_path, timeout=400,
    )  # fmt: skip
    runs = sorted(p.name for p in sweep.iterdir() if (p / "checkpoints" / "latest").exists())
    assert runs == ["0_hopper_rrd_td3_seed0", "1_hopper_ircr_td3_seed0"]
    saved = OmegaConf.load(sweep / runs[0] / "config.yaml")
    assert (saved.reward.source, saved.agent.name, saved.algo) == ("rrd", "td3", None)
    assert scalars(sweep / runs[0], "counters/reward_updates")[-1][1] >= 1
    for run in runs:
        assert scalars(sweep / run, "counters/agent_updates")[-1][1] >= 1
        assert scalars(sweep / run, "td3/loss_qvalue")
    out = subprocess.run(
        [sys.executable, "-m", "torchrl_sors.plot", str(sweep), "--out", str(tmp_path / "fig.png")],
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert out.returncode == 0, out.stderr
    table = (tmp_path / "fig.md").read_text()
    assert "rrd_td3" in table or "RRD" in table


def test_sigkill_then_resume_continues_to_the_end_with_one_log(tmp_path):
    run_dir = tmp_path / "run"
    args = [*SMOKE, "total_steps=3000", "logger.wandb=disabled", f"hydra.run.dir={run_dir}"]
    proc = subprocess.Popen(
        [sys.executable, "-m", "torchrl_sors.train", *args],
        cwd=tmp_path,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    latest = run_dir / "checkpoints" / "latest"
    deadline = time.time() + 240
    while not latest.exists() and proc.poll() is None and time.time() < deadline:
        time.sleep(0.2)
    time.sleep(1.5)  # let it log past the checkpoint, so that resume must drop those rows
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    killed_at = int(latest.read_text().split("_")[1])
    assert 500 <= killed_at < 3000, "the run was killed after its first checkpoint and before its end"

    out = train(f"resume={run_dir}", cwd=tmp_path)
    assert "done: 3000 env steps" in out.stdout
    assert [s for s, _ in scalars(run_dir, "eval/true_return")] == [0, 500, 1000, 1500, 2000, 2500, 3000]
    updates = scalars(run_dir, "counters/agent_updates")
    assert [s for s, _ in updates] == list(range(250, 3001, 250))  # one row per step, no duplicates
    assert all(b[1] > a[1] for a, b in zip(updates, updates[1:]) if a[0] >= 500)


def test_sigterm_checkpoints_and_exits_then_resumes(tmp_path):
    run_dir = tmp_path / "run"
    args = [*SMOKE, "total_steps=2500", "checkpoint_interval=100000", "logger.wandb=disabled"]
    proc = subprocess.Popen(
        [sys.executable, "-m", "torchrl_sors.train", *args, f"hydra.run.dir={run_dir}"],
        cwd=tmp_path,
        stdout=subprocess.PIPE,
        stderr=subprocess.DEVNULL,
        text=True,
    )
    eval_csv = run_dir / "logs" / "scalars" / "counters" / "agent_updates.csv"  # past warm-up
    deadline = time.time() + 240
    while not eval_csv.exists() and time.time() < deadline:
        time.sleep(0.2)
    proc.send_signal(signal.SIGTERM)
    stdout, _ = proc.communicate(timeout=120)
    assert proc.returncode == 128 + signal.SIGTERM, stdout
    assert "resume with resume=" in stdout
    assert (run_dir / "checkpoints" / "latest").exists()
    assert "done: 2500 env steps" in train(f"resume={run_dir}", cwd=tmp_path).stdout
    # provenance.jsonl says how each part ended: the signal, then the finish (issue 35 item 7)
    records = [json.loads(line) for line in (run_dir / "provenance.jsonl").read_text().splitlines()]
    stops = [(r["how"], r["detail"]) for r in records if r["event"] == "stop"]
    assert stops == [("signal", f"signal {int(signal.SIGTERM)}"), ("finished", None)]
    assert records[2]["resumed_from_step"] == records[1]["step"] > 0


@pytest.fixture(scope="module")
def finished_run(tmp_path_factory):
    """A finished smoke run of 1000 env steps (checkpoints at 500 and 1000); copy it before changing it."""
    root = tmp_path_factory.mktemp("finished")
    train(*SMOKE, "total_steps=1000", "logger.wandb=disabled", f"hydra.run.dir={root / 'run'}", cwd=root)
    return root / "run"


def _copy_run(run: Path, tmp_path: Path) -> Path:
    shutil.copytree(run, tmp_path / "run")
    return tmp_path / "run"


def test_issue19_item9_corrupt_newest_checkpoint_falls_back_to_the_previous_one(finished_run, tmp_path):
    run_dir = _copy_run(finished_run, tmp_path)
    newest = run_dir / "checkpoints" / "step_000001000" / "state.pt"
    newest.write_bytes(newest.read_bytes()[:1000])
    out = train(f"resume={run_dir}", "total_steps=1500", cwd=tmp_path)
    assert "skipped 1 checkpoint(s)" in out.stderr and "step_000001000/state.pt is corrupt" in out.stderr
    assert "Resuming from" in out.stderr and "step_000000500" in out.stderr
    assert "done: 1500 env steps" in out.stdout
    assert [s for s, _ in scalars(run_dir, "eval/true_return")] == [0, 500, 1000, 1500]  # one row per step


def test_corrupt_or_foreign_checkpoints_give_a_clear_error(finished_run, tmp_path):
    run_dir = _copy_run(finished_run, tmp_path)
    for step in (500, 1000):  # every kept checkpoint corrupt: nothing to fall back to
        state = run_dir / "checkpoints" / f"step_{step:09d}" / "state.pt"
        state.write_bytes(state.read_bytes()[: state.stat().st_size // 2])
    out = train(f"resume={run_dir}", cwd=tmp_path, check=False)
    assert out.returncode != 0 and "corrupt or truncated" in out.stderr and "no kept checkpoint" in out.stderr

    # a pickled object where tensors are expected is refused, not executed
    for step in (500, 1000):
        torch.save({"env_steps": step, "payload": Path("/")}, run_dir / "checkpoints" / f"step_{step:09d}" / "state.pt")
    out = train(f"resume={run_dir}", cwd=tmp_path, check=False)
    assert out.returncode != 0 and "corrupt or truncated" in out.stderr


def test_issue19_item2_resume_extends_the_run_and_takes_logging_keys_leaving_no_stray_dir(finished_run, tmp_path):
    run_dir = _copy_run(finished_run, tmp_path)
    cwd = tmp_path / "cwd"
    cwd.mkdir()
    hydra_record = (run_dir / ".hydra" / "overrides.yaml").read_text()
    out = train(f"resume={run_dir}", "total_steps=1500", "eval_interval=250", "logger.log_interval=500", cwd=cwd)
    assert "done: 1500 env steps" in out.stdout
    assert [s for s, _ in scalars(run_dir, "eval/true_return")] == [0, 500, 1000, 1250, 1500]
    assert [s for s, _ in scalars(run_dir, "counters/agent_updates")][-2:] == [1000, 1500]
    saved = OmegaConf.load(run_dir / "config.yaml")  # the next resume goes on from the extended run
    assert (saved.total_steps, saved.eval_interval, saved.logger.log_interval) == (1500, 250, 500)
    assert list(cwd.iterdir()) == []  # no outputs/resumed/... directory
    assert (run_dir / ".hydra" / "overrides.yaml").read_text() == hydra_record  # the run's own record kept
    # repeating the run's own settings is no change
    assert "done: 1500 env steps" in train(f"resume={run_dir}", "+env=hopper", "seed=0", cwd=cwd).stdout


REFUSED_ON_RESUME = [
    (["+env=walker2d"], "env.id (the run has 'Hopper-v5', the command line 'Walker2d-v5')"),
    (["reward.num_members=2"], "reward.num_members (the run has 4, the command line 2)"),
    (["total_steps=2000", "agent.batch_size=64"], "agent.batch_size (the run has 100, the command line 64)"),
]


@pytest.mark.parametrize(("args", "message"), REFUSED_ON_RESUME, ids=[" ".join(a) for a, _ in REFUSED_ON_RESUME])
def test_issue19_item2_resume_refuses_overrides_that_change_what_is_learned(finished_run, tmp_path, args, message):
    before = (finished_run / "config.yaml").read_text()
    out = train(f"resume={finished_run}", *args, cwd=tmp_path, check=False)
    assert out.returncode == 2 and message in out.stderr and "Traceback" not in out.stderr
    assert "start a new run" in out.stderr
    assert (finished_run / "config.yaml").read_text() == before
    assert (finished_run / "checkpoints" / "latest").read_text() == "step_000001000"


def test_issue19_item2_resume_past_total_steps_is_refused_keeping_the_run_config(finished_run, tmp_path):
    before = (finished_run / "config.yaml").read_text()
    out = train(f"resume={finished_run}", "total_steps=800", cwd=tmp_path, check=False)
    assert out.returncode == 2 and "past total_steps=800; pass total_steps >= 1000" in out.stderr
    assert (finished_run / "config.yaml").read_text() == before  # a later plain resume still works


START_UP_ERRORS = [
    ({"seed": -1}, "seed=-1 is invalid; it must be an integer >= 0"),
    ({"sac": {"actor_lr": float("nan")}}, "SACConfig.actor_lr=nan is invalid; it must be a finite number"),
    ({"reward": {"lr": float("inf")}}, "RewardConfig.lr=inf is invalid; it must be a finite number"),
    ({"td3": {"policy_noise": float("nan")}, "agent": {"name": "td3"}}, "TD3Config.policy_noise=nan is invalid"),
    ({"warmup_steps": 1500}, "warmup_steps=1500 must be below total_steps=1500"),
    ({"reward": {"update_every": 2000}}, "reward.update_every=2000 must be below total_steps=1500"),
    ({"device": "tpu"}, "device='tpu'; expected cpu or cuda[:N]"),
]


@pytest.mark.parametrize(("given", "message"), START_UP_ERRORS, ids=[str(g) for g, _ in START_UP_ERRORS])
def test_issue19_item8_bad_settings_are_refused_naming_the_field(given, message):
    """What the CLI composes from ``+env=hopper +experiment=smoke`` and the bad setting, validated
    as ``resolve_config`` does (the CLI case below shows the same error ends the process cleanly)."""
    from torchrl_sors.config import TrainConfig, apply_preset

    smoke = OmegaConf.load(ROOT / "torchrl_sors" / "conf" / "experiment" / "smoke.yaml")
    env = {"env": {"name": "hopper", "id": "Hopper-v5"}}
    cfg = OmegaConf.merge(OmegaConf.structured(TrainConfig), smoke, env, given)
    with pytest.raises(ValueError, match=re.escape(message)):
        apply_preset(OmegaConf.to_object(cfg))


def test_issue19_item8_a_missing_cuda_device_and_a_bad_seed_stop_the_cli_at_start_up(tmp_path):
    from torchrl_sors.trainer.runtime import check_device_available

    with pytest.raises(ValueError, match=re.escape("device='cuda:7', but ")):
        check_device_available("cuda:7")
    for bad, message in (("seed=-1", "seed=-1 is invalid"), ("device=cuda:7", "device='cuda:7', but ")):
        out = train(*SMOKE, "logger.wandb=disabled", bad, cwd=tmp_path, check=False)
        assert out.returncode == 2 and message in out.stderr and "Traceback" not in out.stderr
    assert not (tmp_path / "outputs").exists() or not list((tmp_path / "outputs").rglob("checkpoints"))


NO_ENV = "choose an env with +env=NAME; choices: ant, halfcheetah, hopper, humanoid, swimmer, walker2d"


CONFIG_ERRORS = [
    ([], NO_ENV),
    # without +env=, whatever else is given: +experiment=smoke sets env.max_episode_steps, so the
    # env node exists with no name (the run-dir resolver reads env.name) and no gymnasium id
    (["+experiment=smoke"], NO_ENV),
    (["+experiment=smoke", "env.name=hopper"], NO_ENV),
    (["algo=sac"], NO_ENV),
    (["seed=3"], NO_ENV),
    (["-m", "seed=0,1", "+experiment=smoke"], NO_ENV),
    (["+env=hopper", "sac.batch_size=64"], "sac.batch_size is now agent.batch_size"),  # a key that moved
    (["+env=pong"], "env/pong"),
    (["+env=hopper", "total_steps=-5"], "total_steps=-5"),
    (["+env=hopper", "agent.batch_size=0"], "batch_size=0"),
    (["+env=hopper", "algo=ppo"], "algo"),
    (["+env=hopper", "total_steps=many"], "total_steps"),
]


@pytest.mark.parametrize(("args", "message"), CONFIG_ERRORS, ids=[" ".join(a) or "no args" for a, _ in CONFIG_ERRORS])
def test_config_errors_name_the_problem(tmp_path, args, message):
    out = train(*args, cwd=tmp_path, check=False)
    assert out.returncode != 0
    assert message in out.stderr + out.stdout
    assert "Traceback" not in out.stderr
    if message == NO_ENV:  # our own usage error, not Hydra's
        assert out.returncode == 2 and message in out.stderr


def test_joblib_multirun_and_plot(tmp_path):
    sweep = tmp_path / "sweep"
    train("-m", "seed=0,1", *SMOKE, "logger.wandb=disabled", f"hydra.sweep.dir={sweep}", cwd=tmp_path, timeout=400)
    runs = sorted(p.name for p in sweep.iterdir() if (p / "checkpoints" / "latest").exists())
    assert runs == ["0_hopper_sors_seed0", "1_hopper_sors_seed1"]
    saved = OmegaConf.load(sweep / runs[0] / "config.yaml")  # n_jobs=2: each job gets half the cores,
    omp = os.environ.get("OMP_NUM_THREADS")  # or what OMP_NUM_THREADS gives (conftest sets it under xdist)
    assert saved.num_threads == (int(omp) if omp else max(1, len(os.sched_getaffinity(0)) // 2))
    out = subprocess.run(
        [sys.executable, "-m", "torchrl_sors.plot", str(sweep), "--out", str(tmp_path / "fig.png")],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert out.returncode == 0, out.stderr
    assert (tmp_path / "fig.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "n=2" in (tmp_path / "fig.md").read_text()


def test_submitit_local_multirun(tmp_path):
    """The scale-out path of the README: Hydra's submitit launcher, through its local executor (the
    same plugin and config path as submitit_slurm, with local processes instead of SLURM jobs)."""
    pytest.importorskip("hydra_plugins.hydra_submitit_launcher", reason="needs hydra-submitit-launcher (dev extra)")
    sweep = tmp_path / "sweep"
    args = ["-m", "seed=0,1", *SMOKE, "logger.wandb=disabled", "hydra/launcher=submitit_local"]
    train(*args, "hydra.launcher.cpus_per_task=1", f"hydra.sweep.dir={sweep}", cwd=tmp_path, timeout=400)
    runs = sorted(p.name for p in sweep.iterdir() if (p / "checkpoints" / "latest").exists())
    assert runs == ["0_hopper_sors_seed0", "1_hopper_sors_seed1"]
    for run in runs:
        assert (sweep / run / "checkpoints" / "latest").read_text() == "step_000001500"
        assert [s for s, _ in scalars(sweep / run, "eval/true_return")] == [0, 500, 1000, 1500]
        # submitit_local starts both jobs at once: each takes the one core it asked for
        assert OmegaConf.load(sweep / run / "config.yaml").num_threads == 1
    assert list((sweep / ".submitit").glob("*/*_result.pkl"))

    # the README's SLURM command line composes (the scheduler itself is not available here)
    slurm = ["hydra/launcher=submitit_slurm", "hydra.launcher.partition=gpu", "hydra.launcher.timeout_min=4320"]
    out = train("+env=hopper", *slurm, "hydra.launcher.cpus_per_task=2", "--cfg", "hydra", cwd=tmp_path)
    launcher = OmegaConf.create(out.stdout).hydra.launcher
    assert launcher._target_.endswith("SlurmLauncher")
    assert (launcher.partition, launcher.timeout_min, launcher.cpus_per_task) == ("gpu", 4320, 2)
