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
    args = ("--repeats", "1", "--episode-steps", "20", "--chunk-sizes", "8")
    lines = [line for line in run("reward_update.py", *args).splitlines() if "ms" in line]
    assert len(lines) == 12 and {"released", "paper"} <= {line.split()[0].split("=")[1] for line in lines}
    assert {line.split()[1] for line in lines} == {"autograd", "onednn", "chunk_size=8"}


def test_collection_floor_benchmark_prints_its_four_loops():
    lines = [line for line in run("collection_floor.py", "--steps", "100").splitlines() if "ms/step" in line]
    assert len(lines) == 4 and any("LeanCollector" in line for line in lines)


def test_throughput_benchmark_reports_steps_and_split():
    out = run("throughput.py", "--algo", "sac", "--steps", "100")
    assert "env steps/s over 100 steps" in out and "sac_update=" in out and "collect=" in out
    assert "start-up (imports, env, nets)" in out
