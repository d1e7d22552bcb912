"""What a run logs to (TorchRL's loggers, ``logger.backends``) and what it prints and leaves in its
run directory besides, as a user runs it: ``python -m torchrl_sors.train ...`` in a subprocess."""

import importlib.util
import re
import shutil
import warnings
from pathlib import Path

import pytest
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

from tests.test_train_cli import SMOKE, scalars, train
from tests.test_trainer import tiny_config
from torchrl_sors.config import LoggerConfig
from torchrl_sors.trainer import Trainer

#: What TorchRL printed on every run before issue 19 (a UserWarning and a FutureWarning).
NOISE = ("No target network updater", "FutureWarning", "InitTracker")


@pytest.fixture(scope="module")
def smoke_run(tmp_path_factory):
    """One 1000-step smoke run with the default loggers (CSV, wandb offline) plus TensorBoard."""
    tmp = tmp_path_factory.mktemp("loggers")
    run_dir = tmp / "run"
    out = train(
        *SMOKE, "total_steps=1000", "logger.backends=[csv,wandb,tensorboard]", f"hydra.run.dir={run_dir}", cwd=tmp
    )
    return run_dir, out


def tensorboard_scalars(run_dir, tag: str) -> list[tuple[int, float]]:
    """``tag``'s (step, value) events as TensorBoard's own reader loads them from every event file."""
    reader = EventAccumulator(str(run_dir / "tensorboard"))
    reader.Reload()
    return [(event.step, event.value) for event in reader.Scalars(tag)]


def test_issue19_item13_a_run_prints_no_torchrl_warnings_and_leaves_no_empty_train_log(smoke_run):
    run_dir, out = smoke_run
    printed = out.stdout + out.stderr
    for message in NOISE:
        assert message not in printed, printed[-3000:]
    log = run_dir / "train.log"  # Hydra's job log: written only when something is logged to it
    assert not log.exists() or log.stat().st_size > 0
    assert "done: 1000 env steps" in out.stdout


def test_issue19_item13_the_torchrl_collector_warns_of_no_missing_init_tracker(tmp_path):
    """``collection=torchrl`` (and ParallelEnv, async collection) build TorchRL's Collector, which
    warned on every run that the env lacked an InitTracker the (non-recurrent) policy never needs."""
    trainer = Trainer(tiny_config(collection="torchrl"), tmp_path)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        collector = trainer._make_collector()
    collector.shutdown()
    assert [str(w.message) for w in caught if issubclass(w.category, FutureWarning)] == []


def test_issue19_item15_tensorboard_backend_writes_events_tensorboard_reads_beside_the_csv(smoke_run):
    run_dir, _ = smoke_run
    assert list((run_dir / "tensorboard").glob("events.out.tfevents.*"))
    csv = scalars(run_dir, "eval/true_return")
    board = tensorboard_scalars(run_dir, "eval/true_return")
    assert [s for s, _ in board] == [s for s, _ in csv] == [0, 500, 1000]
    assert [v for _, v in board] == pytest.approx([v for _, v in csv], rel=1e-5)
    assert tensorboard_scalars(run_dir, "counters/agent_updates") == scalars(run_dir, "counters/agent_updates")
    assert list((run_dir / "wandb").glob("offline-run-*"))  # the default loggers are still there


def test_issue19_item15_resumed_run_appends_to_tensorboard_as_one_series(smoke_run, tmp_path):
    """A run killed after its last checkpoint (500) had logged up to 1000: on resume the CSV drops
    those rows and TensorBoard hides them, so each step appears once, with the resumed value."""
    run_dir = tmp_path / "run"
    shutil.copytree(smoke_run[0], run_dir)
    shutil.rmtree(run_dir / "checkpoints" / "step_000001000")
    (run_dir / "checkpoints" / "latest").write_text("step_000000500")
    out = train(f"resume={run_dir}", "logger.wandb=disabled", cwd=tmp_path)
    assert "done: 1000 env steps" in out.stdout
    assert len(list((run_dir / "wandb").glob("offline-run-*"))) == 1  # wandb listed, but disabled
    assert len(list((run_dir / "tensorboard").glob("events.out.tfevents.*"))) == 2  # one per session
    csv = scalars(run_dir, "eval/true_return")
    board = tensorboard_scalars(run_dir, "eval/true_return")
    assert [s for s, _ in board] == [s for s, _ in csv] == [0, 500, 1000]
    assert [v for _, v in board] == pytest.approx([v for _, v in csv], rel=1e-5)
    assert [s for s, _ in tensorboard_scalars(run_dir, "counters/agent_updates")] == [
        s for s, _ in scalars(run_dir, "counters/agent_updates")
    ]


@pytest.mark.parametrize(
    ("backends", "expected"),
    [
        ("[csv,tensorbord]", "unknown backend 'tensorbord'; expected a list of csv, wandb, tensorboard, mlflow"),
        pytest.param(
            "[mlflow]",
            "has 'mlflow', but the mlflow package is not installed; pip install mlflow",
            marks=pytest.mark.skipif(importlib.util.find_spec("mlflow") is not None, reason="mlflow is installed"),
        ),
    ],
)
def test_issue19_item15_a_backend_that_cannot_log_is_refused_at_start_up(tmp_path, backends, expected):
    out = train(*SMOKE, f"logger.backends={backends}", f"hydra.run.dir={tmp_path / 'run'}", cwd=tmp_path, check=False)
    assert out.returncode == 2
    assert expected in out.stderr
    assert not (tmp_path / "run" / "checkpoints").exists()


def test_issue19_item15_csv_is_always_on():
    assert LoggerConfig().backends == ["csv", "wandb"]  # the default: CSV + wandb (offline)
    assert LoggerConfig(backends=["tensorboard"]).backends == ["csv", "tensorboard"]  # as config.yaml saves it


def test_issue19_item14_run_directory_listing_names_what_a_run_writes(smoke_run):
    """Every entry and CSV a smoke run writes is in the docs' RUN_DIR listing, checkpoint names
    as they are written (zero-padded)."""
    readme = (Path(__file__).parents[1] / "docs" / "run_directory.md").read_text()
    listing = readme.split("    RUN_DIR/\n", 1)[1].split("\n\n", 1)[0]
    words = set(re.findall(r"[\w.]+", listing))
    run_dir, _ = smoke_run
    for entry in [*run_dir.iterdir(), *(run_dir / "logs").iterdir()]:
        assert entry.name in words, entry.name
    for csv in (run_dir / "logs" / "scalars").rglob("*.csv"):
        assert f"{csv.parent.name}/" in listing and csv.stem in words, f"{csv.parent.name}/{csv.stem}"
    written = sorted(p.name for p in (run_dir / "checkpoints").glob("step_*"))
    assert written == ["step_000000500", "step_000001000"]
    assert re.search(r"`step_\d{9}`", listing)  # an example name as they are written


def test_issue19_item15_mlflow_backend_logs_the_runs_metrics_to_a_store_mlflow_reads(tmp_path):
    mlflow = pytest.importorskip("mlflow", reason="needs mlflow (the dev extra installs mlflow-skinny)")
    run_dir = tmp_path / "run"
    train(*SMOKE, "total_steps=1000", "logger.wandb=disabled", "logger.backends=[mlflow]", f"hydra.run.dir={run_dir}",
          cwd=tmp_path)  # fmt: skip
    client = mlflow.tracking.MlflowClient(tracking_uri=f"sqlite:///{run_dir.resolve() / 'mlflow.db'}")
    experiment = client.get_experiment_by_name("torchrl_sors")
    (run,) = client.search_runs([experiment.experiment_id])
    history = client.get_metric_history(run.info.run_id, "eval/true_return")
    csv = scalars(run_dir, "eval/true_return")
    logged = sorted((m.step, m.value) for m in history)
    assert [s for s, _ in logged] == [s for s, _ in csv] == [0, 500, 1000]
    assert [v for _, v in logged] == pytest.approx([v for _, v in csv], rel=1e-5)
    assert run.info.status == "FINISHED"


def test_a_fresh_start_hides_the_tensorboard_events_of_an_attempt_killed_before_its_first_checkpoint(tmp_path):
    """TensorBoard's reader shows each step once: the earlier attempt's step-0 value is hidden."""
    import time

    from torchrl_sors.trainer.loggers import close_loggers, make_loggers

    cfg = tiny_config()
    cfg.logger.backends = ["csv", "tensorboard"]
    for value in (-123.0, 7.0):  # the killed attempt, then the fresh start (no checkpoint: resumed=False)
        loggers = make_loggers(cfg, tmp_path, env_steps=0, wandb_id="x", resumed=False)
        for logger in loggers:
            logger.log_scalar("eval/true_return", value, step=0)
        close_loggers(loggers)
        time.sleep(1.1)  # one event file per second: the second session must not overwrite the first
    assert len(list((tmp_path / "tensorboard").rglob("events.*"))) == 2
    assert tensorboard_scalars(tmp_path, "eval/true_return") == [(0, 7.0)]


def test_issue35_item9_an_offline_wandb_run_prints_one_line_saying_where_it_is_and_how_to_sync_it(
    tmp_path, monkeypatch, capfd
):
    """wandb printed ~30 lines per run (version, offline notice, history and summary panels, sync
    hint, log dir); an offline run now prints one: its directory and the ``wandb sync`` command."""
    from torchrl_sors.trainer.loggers import close_loggers, make_loggers

    monkeypatch.delenv("WANDB_MODE", raising=False)  # TorchRL's offline logger sets it: restored after
    monkeypatch.delenv("WANDB_SILENT", raising=False)
    cfg = tiny_config()
    cfg.logger.wandb = "offline"
    loggers = make_loggers(cfg, tmp_path, env_steps=0, wandb_id="issue35", resumed=False)
    for step in (0, 500):
        for logger in loggers:
            logger.log_scalar("eval/true_return", float(step), step=step)
    close_loggers(loggers)
    captured = capfd.readouterr()
    printed = [line for line in (captured.out + captured.err).splitlines() if "wandb" in line.lower()]
    (run,) = (tmp_path / "wandb").glob("offline-run-*")
    assert printed == [f"wandb: offline run written to {run}; upload it with: wandb sync {run}"], printed
    assert (run / "run-issue35.wandb").exists()  # the run itself is still written
