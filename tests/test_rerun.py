"""Rerunning a command into a run directory that holds checkpoints goes through the resume path
(issue 35 items 1-3 and 9): the same refusals, before any file of the run is touched; the same
resumable keys; the run's record kept."""

import hashlib
import json
import shutil
from pathlib import Path

import pytest
from omegaconf import OmegaConf

from tests.test_train_cli import SMOKE, scalars, train

RUN_ARGS = [*SMOKE, "total_steps=1000", "logger.wandb=disabled"]


def fingerprint(run_dir: Path) -> dict[str, str]:
    """Every file of a run directory with the hash of its bytes."""
    return {
        str(p.relative_to(run_dir)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(run_dir.rglob("*"))
        if p.is_file()
    }


@pytest.fixture(scope="module")
def finished(tmp_path_factory):
    """A finished 1000-step smoke run in ``run/`` (checkpoints at 500 and 1000); copy it before changing it."""
    root = tmp_path_factory.mktemp("rerun")
    train(*RUN_ARGS, f"hydra.run.dir={root / 'run'}", cwd=root)
    return root / "run"


def copy_run(run: Path, tmp_path: Path) -> Path:
    shutil.copytree(run, tmp_path / "run")
    return tmp_path / "run"


@pytest.mark.parametrize(
    ("changes", "named"),
    [
        (["seed=1"], "seed (the run has 0, the command line 1)"),
        (["seed=2", "total_steps=2000"], "seed (the run has 0, the command line 2)"),
        (["reward.lr=0.01", "agent.batch_size=64"], "agent.batch_size (the run has 100, the command line 64)"),
    ],
)
def test_a_rerun_that_changes_what_is_learned_is_refused_touching_no_file(finished, tmp_path, changes, named):
    run_dir = copy_run(finished, tmp_path)
    before = fingerprint(run_dir)
    out = train(*RUN_ARGS, *changes, f"hydra.run.dir={run_dir}", cwd=tmp_path, check=False)
    assert out.returncode == 2, out.stderr
    assert f"rerun into {run_dir}: cannot change what the run learns" in out.stderr and named in out.stderr
    assert "Traceback" not in out.stderr
    assert fingerprint(run_dir) == before  # config.yaml, .hydra/, logs and checkpoints byte for byte


def test_a_rerun_below_the_checkpoints_step_is_refused_by_that_rule(finished, tmp_path):
    run_dir = copy_run(finished, tmp_path)
    before = fingerprint(run_dir)
    for args in (["total_steps=100"], ["total_steps=800"]):  # 100 is also below warmup_steps
        out = train(*RUN_ARGS, *args, f"hydra.run.dir={run_dir}", cwd=tmp_path, check=False)
        assert out.returncode == 2
        step = args[0].split("=")[1]
        assert f"the newest checkpoint (step 1000) is past total_steps={step}; pass total_steps >= 1000" in out.stderr
        assert "warmup_steps" not in out.stderr
    out = train(f"resume={run_dir}", "total_steps=100", cwd=tmp_path, check=False)
    assert out.returncode == 2 and "past total_steps=100; pass total_steps >= 1000" in out.stderr
    assert fingerprint(run_dir) == before


def test_a_rerun_with_a_larger_budget_extends_the_run_keeping_its_hydra_record(finished, tmp_path):
    run_dir = copy_run(finished, tmp_path)
    hydra_record = {k: v for k, v in fingerprint(run_dir).items() if k.startswith(".hydra")}
    same = train(*RUN_ARGS, f"hydra.run.dir={run_dir}", cwd=tmp_path)  # the same command: nothing left to do
    assert "done: 1000 env steps" in same.stdout and "resuming it (as resume=" in same.stderr
    out = train(*RUN_ARGS[:-2], "total_steps=1500", "logger.wandb=disabled", f"hydra.run.dir={run_dir}", cwd=tmp_path)
    assert f"resuming {run_dir} from step_000001000 at env step 1000 (to total_steps=1500)" in out.stdout
    assert "done: 1500 env steps" in out.stdout  # the buffer (1000 steps, the run's own) keeps working
    assert "exceeds the run's buffer_size=1000" in out.stderr
    assert [s for s, _ in scalars(run_dir, "eval/true_return")] == [0, 500, 1000, 1500]
    saved = OmegaConf.load(run_dir / "config.yaml")
    assert (saved.total_steps, saved.buffer_size, saved.seed) == (1500, 1000, 0)
    assert {k: v for k, v in fingerprint(run_dir).items() if k.startswith(".hydra")} == hydra_record
    # provenance: a line per start and stop, appended; the first start's lines are kept byte for byte
    lines = (run_dir / "provenance.jsonl").read_text().splitlines()
    assert lines[:2] == (finished / "provenance.jsonl").read_text().splitlines()
    records = [json.loads(line) for line in lines]
    assert [(r["event"], r.get("resumed_from_step"), r.get("step"), r.get("how")) for r in records] == [
        ("start", None, None, None),
        ("stop", None, 1000, "finished"),
        ("start", 1000, None, None),
        ("stop", None, 1000, "finished"),
        ("start", 1000, None, None),
        ("stop", None, 1500, "finished"),
    ]
    start = records[-2]
    assert start["impl"]["sac_impl"] == "torchrl" and start["cpu"]["model"] and start["versions"]["torch"]
    assert "torchrl_sors.train" in start["argv"] and "total_steps=1500" in start["overrides"]


def test_a_resume_takes_the_implementation_keys_and_auto_spelled_out(finished, tmp_path):
    """A run moved to another machine chooses how it computes; ``auto`` resolves on this machine."""
    run_dir = copy_run(finished, tmp_path)
    how = ["reward.kernel=auto", "reward.precision=auto", "collection=torchrl", "reward.concurrent=true"]
    how += ["num_threads=1", "sac.impl=compiled", "td3.impl=compiled"]
    out = train(f"resume={run_dir}", *how, "total_steps=1500", cwd=tmp_path)
    assert "done: 1500 env steps" in out.stdout
    saved = OmegaConf.load(run_dir / "config.yaml")
    assert (saved.collection, saved.reward.concurrent, saved.num_threads, saved.sac.impl) == (
        "torchrl",
        True,
        1,
        "compiled",
    )
    assert saved.reward.kernel in ("onednn", "autograd") and saved.reward.precision in ("fp32", "bf16")  # resolved
    assert [s for s, _ in scalars(run_dir, "counters/agent_updates")][-1] == 1500


def test_a_sweep_rerun_refuses_every_changed_job_and_extends_every_unchanged_one(tmp_path):
    """Hydra's joblib sweep into fixed job directories (as the Makefile's reproduce targets), rerun."""
    sweep = tmp_path / "sweep"
    args = ["-m", "algo=sors,sac", *SMOKE, "logger.wandb=disabled", f"hydra.sweep.dir={sweep}"]
    args += ["hydra.sweep.subdir=${sors_run_name:_}"]
    train(*args, "total_steps=1000", cwd=tmp_path)
    jobs = sorted(p for p in sweep.iterdir() if p.is_dir())
    assert [p.name for p in jobs] == ["hopper_sac_seed0", "hopper_sors_seed0"]
    before = {job.name: fingerprint(job) for job in jobs}
    out = train(*args, "total_steps=2000", "agent.batch_size=64", cwd=tmp_path, check=False)
    # each job is refused before it touches a file (joblib may stop the other job once one has failed)
    assert out.returncode != 0 and "agent.batch_size (the run has 100, the command line 64)" in out.stderr
    assert {job.name: fingerprint(job) for job in jobs} == before
    train(*args, "total_steps=1500", cwd=tmp_path)
    for job in jobs:
        assert [s for s, _ in scalars(job, "eval/true_return")] == [0, 500, 1000, 1500]
        hydra = {k: v for k, v in fingerprint(job).items() if k.startswith(".hydra")}
        assert hydra == {k: v for k, v in before[job.name].items() if k.startswith(".hydra")}


def test_a_new_run_refused_at_start_up_leaves_no_directory(tmp_path):
    for args in (["+env=hopper", "seed=-1"], ["+env=hopper", "reward.kernel=onednn", "device=cuda"], []):
        out = train(*args, cwd=tmp_path, check=False)
        assert out.returncode == 2 and "Traceback" not in out.stderr, out.stderr
        assert list(tmp_path.iterdir()) == [], args  # no outputs/hopper/sors/seed0_.../.hydra
    out = train("+env=hopper", "seed=-1", f"hydra.run.dir={tmp_path / 'named'}", cwd=tmp_path, check=False)
    assert out.returncode == 2 and not (tmp_path / "named").exists()
