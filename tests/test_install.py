"""The package as a user installs it: a real wheel, installed (not editable), run from elsewhere."""

import os
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

from tests.test_train_cli import SMOKE

ROOT = Path(__file__).parents[1]


def _build_wheel(tmp_path: Path) -> Path:
    """Builds the wheel from a copy of the sources, so the checkout gets no build/ or egg-info."""
    src = tmp_path / "src"
    shutil.copytree(ROOT / "torchrl_sors", src / "torchrl_sors", ignore=shutil.ignore_patterns("__pycache__"))
    for name in ("pyproject.toml", "README.md"):
        shutil.copy(ROOT / name, src / name)
    cmd = [
        sys.executable,
        "-m",
        "pip",
        "wheel",
        "--no-build-isolation",
        "--no-deps",
        "-q",
        "-w",
        str(tmp_path),
        str(src),
    ]
    subprocess.run(cmd, check=True, capture_output=True, timeout=300)
    (wheel,) = tmp_path.glob("torchrl_sors-*.whl")
    return wheel


def test_issue19_item1_wheel_carries_the_configs_and_its_cli_runs_from_another_directory(tmp_path):
    wheel = _build_wheel(tmp_path)
    shipped = {n for n in zipfile.ZipFile(wheel).namelist() if n.endswith(".yaml")}
    conf = ROOT / "torchrl_sors" / "conf"
    expected = {f"torchrl_sors/conf/{p.relative_to(conf).as_posix()}" for p in conf.rglob("*.yaml")}
    assert shipped == expected  # every config, the run presets and the launcher included

    site = tmp_path / "site"
    subprocess.run(
        [sys.executable, "-m", "pip", "install", "--no-deps", "-q", "--target", str(site), str(wheel)],
        check=True,
        capture_output=True,
        timeout=300,
    )
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    env = {**os.environ, "PYTHONPATH": str(site), "WANDB_SILENT": "true"}  # the wheel's copy shadows the checkout
    where = subprocess.run(
        [sys.executable, "-c", "import torchrl_sors; print(torchrl_sors.__file__)"],
        cwd=elsewhere, env=env, capture_output=True, text=True, check=True,
    )  # fmt: skip
    assert Path(where.stdout.strip()).is_relative_to(site)
    run_dir = elsewhere / "run"
    args = [*SMOKE, "total_steps=1000", "logger.wandb=disabled", f"hydra.run.dir={run_dir}"]
    out = subprocess.run(
        [sys.executable, "-m", "torchrl_sors.train", *args],
        cwd=elsewhere, env=env, capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert out.returncode == 0, out.stderr[-3000:]
    assert "done: 1000 env steps" in out.stdout
    assert (run_dir / "checkpoints" / "latest").read_text() == "step_000001000"


def test_a_bad_config_is_refused_before_torch_loads_and_every_public_name_imports():
    """``import torchrl_sors`` is lazy (PEP 562): the CLI validates a config, and refuses a bad one,
    without loading torch and torchrl (~4 s); each public name still imports from the package."""
    probe = (
        "import runpy, sys\n"
        "sys.argv = ['train', '+env=hopper', 'seed=-1']\n"
        "try:\n    runpy.run_module('torchrl_sors.train', run_name='__main__')\n"
        "except SystemExit as e:\n    print('exit', e.code, 'torch' in sys.modules)\n"
    )
    out = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, timeout=120)
    assert "seed=-1 is invalid" in out.stderr
    assert out.stdout.split() == ["exit", "2", "False"], out.stdout + out.stderr
    names = "import torchrl_sors as t; print(all(n in dir(t) and getattr(t, n) is not None for n in t.__all__))"
    out = subprocess.run([sys.executable, "-c", names], capture_output=True, text=True, timeout=120)
    assert out.stdout.strip() == "True", out.stderr
