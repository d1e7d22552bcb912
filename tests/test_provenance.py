"""Issue 35, item 7: RUN_DIR/provenance.jsonl (trainer/provenance.py) and what ``plot --details`` says of it."""

import copy
import datetime
import importlib.metadata
import json
import os
import subprocess
from pathlib import Path

import pytest
from omegaconf import OmegaConf

from torchrl_sors.trainer import provenance as prov
from torchrl_sors.trainer.provenance import (
    FILENAME,
    NO_RECORD,
    NO_STOP,
    describe,
    git_state,
    read_provenance,
    record_start,
    record_stop,
    summary,
)

ROOT = Path(__file__).resolve().parents[1]
START_KEYS = {
    "event", "time", "resumed_from_step", "commit", "dirty", "package_version", "versions", "cpu", "gpu", "impl",
    "argv", "overrides", "pid", "host",
}  # fmt: skip


@pytest.fixture(scope="module")
def cfg():
    """The config the CLI resolves from ``+env=hopper +experiment=smoke`` (as tests/test_train_cli.py builds it)."""
    from torchrl_sors.config import TrainConfig, apply_preset

    smoke = OmegaConf.load(ROOT / "torchrl_sors" / "conf" / "experiment" / "smoke.yaml")
    env = {"env": {"name": "hopper", "id": "Hopper-v5"}}
    merged = OmegaConf.merge(OmegaConf.structured(TrainConfig), smoke, env, {"reward": {"concurrent": True}})
    return apply_preset(OmegaConf.to_object(merged))


def _git(*args, cwd):
    return subprocess.run(["git", "-C", str(cwd), *args], capture_output=True, text=True, check=True).stdout.strip()


def test_record_start_writes_every_field(tmp_path, cfg):
    argv = ["+env=hopper", "+experiment=smoke"]
    record = record_start(tmp_path, cfg, argv=argv, resumed_from=None, collection="lean")
    assert set(record) == START_KEYS and read_provenance(tmp_path) == [record]
    assert record["event"] == "start" and record["resumed_from_step"] is None and record["argv"] == argv
    assert record["overrides"] is None  # a multirun job's own overrides, where the trainer passes them
    again = record_start(tmp_path, cfg, argv=argv, resumed_from=500, collection="lean", overrides=["seed=1"])
    assert again["overrides"] == ["seed=1"] and again["resumed_from_step"] == 500
    assert read_provenance(tmp_path) == [record, again]
    when = datetime.datetime.fromisoformat(record["time"])
    assert when.utcoffset() == datetime.timedelta(0)
    assert abs((datetime.datetime.now(datetime.timezone.utc) - when).total_seconds()) < 60
    assert record["commit"] == _git("rev-parse", "HEAD", cwd=ROOT)  # this checkout's own commit
    assert isinstance(record["dirty"], bool)
    assert record["package_version"] == importlib.metadata.version("torchrl_sors")
    versions = record["versions"]
    assert set(versions) == {"python", "torch", "torchrl", "tensordict", "gymnasium", "mujoco", "hydra-core"}
    assert versions["torch"] == importlib.metadata.version("torch")
    info = record["cpu"]
    assert set(info) == {"model", "cores", "affinity", "features", "torch_capability"}
    assert info["cores"] == os.cpu_count() and info["affinity"] == len(os.sched_getaffinity(0))
    assert set(info["features"]) == {"avx512f", "amx", "avx512_bf16"}
    assert all(isinstance(v, bool) for v in info["features"].values())
    import torch

    assert info["torch_capability"] == torch.backends.cpu.get_cpu_capability()
    assert record["gpu"] is None  # device=cpu
    assert record["impl"] == {
        "reward_kernel": cfg.reward.kernel,
        "reward_precision": cfg.reward.precision,
        "sac_impl": "compiled",
        "td3_impl": "compiled",
        "collection": "lean",
        "num_threads": None,
        "reward_concurrent": True,
    }
    assert record["pid"] == os.getpid() and record["host"]


def test_a_config_without_a_field_records_none(tmp_path):
    class Partial:  # an older or hand-made config: no td3, no reward section
        device = "cpu"
        sac = type("S", (), {"impl": "torchrl"})

    record = record_start(tmp_path, Partial(), argv=[], resumed_from=3, collection="torchrl")
    assert record["impl"]["sac_impl"] == "torchrl" and record["impl"]["td3_impl"] is None
    assert record["impl"]["reward_kernel"] is None and record["resumed_from_step"] == 3


def test_records_are_appended_never_rewritten(tmp_path, cfg):
    record_start(tmp_path, cfg, argv=["a"], resumed_from=None, collection="lean")
    first = (tmp_path / FILENAME).read_bytes()
    assert first.endswith(b"\n") and first.count(b"\n") == 1
    record_stop(tmp_path, step=1000, how="signal", detail="signal 15")
    record_start(tmp_path, cfg, argv=["a", "resume=x"], resumed_from=1000, collection="lean")
    stop = record_stop(tmp_path, step=1500, how="finished")
    data = (tmp_path / FILENAME).read_bytes()
    assert data.startswith(first) and data.count(b"\n") == 4
    assert all(json.loads(line) for line in data.splitlines())  # one JSON object per line
    records = read_provenance(tmp_path)
    assert [r["event"] for r in records] == ["start", "stop", "start", "stop"]
    assert records[1] == {
        "event": "stop", "time": records[1]["time"], "step": 1000, "how": "signal", "detail": "signal 15",
        "pid": os.getpid(),
    }  # fmt: skip
    assert records[2]["resumed_from_step"] == 1000 and records[3] == stop
    with pytest.raises(ValueError, match="how='crashed'; expected finished, signal or error"):
        record_stop(tmp_path, step=1, how="crashed")
    assert (tmp_path / FILENAME).read_bytes() == data


def test_a_missing_file_reads_as_no_records(tmp_path):
    assert read_provenance(tmp_path) == [] and read_provenance(tmp_path / "absent") == []
    assert describe([]) == {"commit": NO_RECORD, "cpu": "-", "starts": "-"}


def test_a_torn_last_line_is_skipped_with_a_warning(tmp_path, cfg):
    start = record_start(tmp_path, cfg, argv=[], resumed_from=None, collection="lean")
    with (tmp_path / FILENAME).open("a") as f:
        f.write('{"event": "stop", "time": "2026-')  # killed mid-write: no newline
    with pytest.warns(UserWarning, match=rf"{FILENAME}:2: skipping a torn or invalid line"):
        assert read_provenance(tmp_path) == [start]
    stop = record_stop(tmp_path, step=7, how="error", detail="NonFiniteError")  # ends the torn line first
    with pytest.warns(UserWarning, match=rf"{FILENAME}:2: skipping"):
        assert read_provenance(tmp_path) == [start, stop]
    assert summary([start, stop])["starts"][0]["stop"] == {"step": 7, "how": "error", "detail": "NonFiniteError"}


def test_git_state_of_a_checkout_clean_dirty_and_outside(tmp_path):
    repo = tmp_path / "repo"
    package = repo / "pkg"
    package.mkdir(parents=True)
    (package / "__init__.py").write_text("x = 1\n")
    _git("init", "-q", cwd=repo)
    _git("add", "pkg/__init__.py", cwd=repo)
    _git("-c", "user.name=t", "-c", "user.email=t@t", "commit", "-q", "-m", "one", cwd=repo)
    head = _git("rev-parse", "HEAD", cwd=repo)
    assert git_state(package) == (head, False)
    (repo / "results.csv").write_text("1,2\n")  # untracked (a run's own output): still clean
    assert git_state(package) == (head, False)
    (package / "__init__.py").write_text("x = 2\n")
    assert git_state(package) == (head, True)
    wheel = repo / ".venv" / "site-packages" / "pkg"  # an installed copy inside some checkout: not its commit
    wheel.mkdir(parents=True)
    (wheel / "__init__.py").write_text("x = 1\n")
    assert git_state(wheel) == (None, None)
    outside = tmp_path / "plain"
    outside.mkdir()
    (outside / "__init__.py").write_text("")
    assert git_state(outside) == (None, None)
    assert git_state(tmp_path / "no_such_dir") == (None, None)


def _start(pid, commit, model="CPU A", *, dirty=False, resumed=None, amx=False):
    features = {"avx512f": amx, "amx": amx, "avx512_bf16": amx}
    return {
        "event": "start", "pid": pid, "commit": commit, "dirty": dirty, "resumed_from_step": resumed,
        "cpu": {"model": model, "features": features}, "gpu": None,
    }  # fmt: skip


def _stop(pid, step, how="finished", detail=None):
    return {"event": "stop", "pid": pid, "step": step, "how": how, "detail": detail}


def test_summary_and_describe_of_a_mixed_run():
    records = [
        _start(1, "a" * 40),
        _stop(1, 1000, "signal", "signal 15"),
        _start(2, "a" * 40, dirty=True, resumed=1000),  # killed: no stop record
        _stop(9, 1200),  # another process's stop: not this start's
        _start(3, "b" * 40, "CPU B", resumed=1000, amx=True),
        _stop(3, 2000),
    ]
    s = summary(records)
    assert s["commits"] == [{"commit": "a" * 40, "dirty": True}, {"commit": "b" * 40, "dirty": False}]
    amx = ["amx", "avx512_bf16", "avx512f"]
    assert s["cpus"] == [{"model": "CPU A", "features": []}, {"model": "CPU B", "features": amx}]
    assert s["mixed_commits"] and s["mixed_cpus"]
    assert [x["stop"] for x in s["starts"]] == [
        {"step": 1000, "how": "signal", "detail": "signal 15"},
        None,
        {"step": 2000, "how": "finished", "detail": None},
    ]
    text = describe(records)
    assert text["commit"] == "MIXED: 2 commits: aaaaaaaaaa (dirty), bbbbbbbbbb"
    assert text["cpu"] == "MIXED: 2 CPUs: CPU A (no AVX-512/AMX); CPU B (amx, avx512_bf16, avx512f)"
    assert text["starts"] == (f"start: signal@1000 (signal 15); resume@1000: {NO_STOP}; resume@1000: finished@2000")
    one = describe([_start(1, None, dirty=None), _stop(1, 5)])
    assert one["commit"] == "not a git checkout (dirty: unknown)" and "MIXED" not in one["cpu"]


def _write_run(run_dir, cfg, seed, records=None):
    scalars = run_dir / "logs" / "scalars" / "eval"
    scalars.mkdir(parents=True)
    cfg = copy.deepcopy(cfg)
    cfg.seed = seed
    OmegaConf.save(OmegaConf.structured(cfg), run_dir / "config.yaml")
    (scalars / "true_return.csv").write_text("0,1.0\n500,2.0\n1500,3.0\n")
    if records is not None:
        (run_dir / FILENAME).write_text("".join(json.dumps(r) + "\n" for r in records))


def _row(text, seed):
    """The provenance table's row of ``seed`` (the diagnostics table above it has rows of the same start)."""
    table = text[text.index("| env | method | seed | commit | CPU | starts |") :]
    return next(line for line in table.splitlines() if line.startswith(f"| hopper | SORS | {seed} | "))


def test_plot_details_names_each_runs_commits_and_cpus(tmp_path, cfg, capsys, monkeypatch):
    from torchrl_sors.plot import main

    mixed = tmp_path / "runs" / "mixed"
    _write_run(mixed, cfg, 0)
    for i, commit in enumerate(["1" * 40, "2" * 40]):  # resumed after a commit: two commits in one run
        monkeypatch.setattr(prov, "git_state", lambda commit=commit: (commit, False))
        record_start(mixed, cfg, argv=[], resumed_from=[None, 500][i], collection="lean")
        record_stop(mixed, step=[500, 1500][i], how=["signal", "finished"][i])
    _write_run(tmp_path / "runs" / "old", cfg, 1)  # from before provenance.jsonl
    _write_run(tmp_path / "runs" / "same", cfg, 2, [_start(1, "3" * 40), _stop(1, 1500)])
    main([str(tmp_path / "runs"), "--out", str(tmp_path / "f.png"), "--steps", "1500", "--details"])
    out = capsys.readouterr().out
    assert "| commit | CPU | starts |" not in (tmp_path / "f.md").read_text()  # printed, not in the results table
    row = _row(out, 0)
    assert "MIXED: 2 commits: 1111111111, 2222222222" in row and "MIXED: 2 CPUs" not in row
    assert "start: signal@500; resume@500: finished@1500" in row
    assert NO_RECORD in _row(out, 1)
    assert "| 3333333333 | CPU A (no AVX-512/AMX) | start: finished@1500 |" in _row(out, 2)


def test_committed_benchmark_runs_say_whether_they_have_a_record():
    results = ROOT / "benchmarks" / "results" / "hopper_100k"
    if not results.is_dir():
        pytest.skip("no committed hopper_100k runs")
    from torchrl_sors.plot import load_runs, provenance

    runs = load_runs([results])
    rows = provenance(runs).splitlines()[2:]
    assert len(rows) == len(runs)
    recorded = sum((run.path / "provenance.jsonl").is_file() for run in runs)
    assert sum(NO_RECORD not in row for row in rows) == recorded > 0  # the runs_s50c runs carry their records
    assert all(NO_RECORD not in row for row in rows if "| sors_s50c |" in row)
    assert any(NO_RECORD in row for row in rows)  # the older runs say they have none
