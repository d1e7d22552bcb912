"""The few-seed statistics (rliable) on run directories with known scores."""

import importlib.util
import subprocess
import sys

import numpy as np
import pytest

from tests.test_plot import write_run
from torchrl_sors.plot import load_runs
from torchrl_sors.stats import aggregate_table, env_scores, main

needs_rliable = pytest.mark.skipif(importlib.util.find_spec("rliable") is None, reason="needs the stats extra")

# env -> method -> the three seeds' returns at the env's step (an earlier evaluation is 0)
SCORES = {
    "hopper": {"sors": [300, 500, 700], "sac": [90, 100, 110], "sac_dense": [600, 500, 700]},
    "walker2d": {"sors": [100, 150, 200], "sac": [100, 150, 200], "sac_dense": [400, 400, 400]},
}
AT = {"hopper": 2000, "walker2d": 4000}


@pytest.fixture(scope="module")
def root(tmp_path_factory):
    root = tmp_path_factory.mktemp("runs")
    for env, methods in SCORES.items():
        for method, values in methods.items():
            for seed, value in enumerate(values):  # a later evaluation past --at is not read
                rows = [(1000, 0.0), (AT[env], value), (AT[env] + 1000, 9999.0)]
                write_run(root / f"{env}_{method}_{seed}", env, method, seed, rows)
    return root


@needs_rliable
def test_scores_are_each_seeds_evaluation_at_the_envs_step(root):
    scores = env_scores(load_runs([root]), AT)
    for env, methods in SCORES.items():
        for method, values in methods.items():
            np.testing.assert_array_equal(scores[env][method], values)


@needs_rliable
def test_table_normalises_by_the_two_baselines_and_compares_sors_with_sac_delayed(root):
    text = aggregate_table(env_scores(load_runs([root]), AT), reps=200)
    assert "| hopper | SORS | 3 | 500.0 ± 163.3 | 500.0 [" in text  # population std, IQM of 3 = mean
    # normalised: hopper (x - 100) / 500 -> SORS 0.4, 0.8, 1.2; walker2d (x - 150) / 250 -> -0.2, 0, 0.2
    assert "seeds 3 per env" in text
    rows = {line.split(" | ")[0].lstrip("| "): line for line in text.splitlines() if line.startswith("| ")}
    sors = rows["SORS"].split(" | ")
    assert sors[2].startswith("0.40 [")  # mean of 0.4, 0.8, 1.2, -0.2, 0, 0.2
    assert rows["SAC (delayed reward)"].split(" | ")[2].startswith("0.00 [")
    assert rows["SAC (dense reward)"].split(" | ")[2].startswith("1.00 [")
    # SORS beats every delayed-SAC seed on hopper; on walker2d the scores are the same runs' values
    assert rows["hopper"].endswith("| 1.00 [1.00, 1.00] |")
    assert rows["walker2d"].startswith("| walker2d | 0.50 [")
    assert rows["all envs"].startswith("| all envs | 0.75 [")


@needs_rliable
def test_each_envs_probability_of_improvement_uses_all_its_seeds_the_aggregate_the_common_ones():
    five = {"sors": np.array([0.0, 0, 0, 10, 10]), "sac": np.ones(5), "sac_dense": np.full(5, 20.0)}
    three = {k: np.array(v, dtype=float) for k, v in SCORES["hopper"].items()}
    text = aggregate_table({"halfcheetah": five, "hopper": three}, reps=200)
    rows = {line.split(" | ")[0].lstrip("| "): line for line in text.splitlines() if line.startswith("| ")}
    assert rows["halfcheetah"].startswith("| halfcheetah | 0.40 [")  # 2 of 5 SORS seeds beat every SAC seed
    assert "all envs on 3 each" in text and "seeds 3 per env" in text
    assert rows["all envs"].startswith("| all envs | 0.50 [")  # halfcheetah's lowest 3: 0; hopper: 1


@needs_rliable
def test_cli_writes_the_table_and_refuses_a_bad_step(root, tmp_path, capsys):
    out = tmp_path / "stats.md"
    main([str(root), "--at", "hopper=2000,walker2d=4000", "--reps", "100", "--out", str(out)])
    assert "P(SORS > SAC-delayed)" in out.read_text() and "P(SORS > SAC-delayed)" in capsys.readouterr().out
    with pytest.raises(SystemExit):
        main([str(root), "--at", "hopper"])
    assert "need ENV=STEP" in capsys.readouterr().err


@needs_rliable
def test_the_table_is_the_same_on_every_call_and_leaves_numpys_global_stream_alone(root):
    # rliable draws its resampling indices from NumPy's global RNG: the table must not depend on it
    scores = env_scores(load_runs([root]), AT)
    np.random.seed(1)
    first = aggregate_table(scores, reps=200)
    after = np.random.random()
    np.random.seed(2)
    assert aggregate_table(scores, reps=200) == first
    np.random.seed(1)
    aggregate_table(scores, reps=200)
    assert np.random.random() == after
    assert aggregate_table(scores, reps=200, seed=1) != first  # the seed is what picks the stream


MISSING = (
    'python -m torchrl_sors.stats: error: needs the stats extra (rliable); pip install ".[stats]" in the '
    'repository, or pip install "rliable>=1.2" "pandas<3"'
)


def test_issue35_item9_without_rliable_the_cli_names_the_install_and_exits_2(root, monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "rliable", None)  # import rliable fails as if not installed
    with pytest.raises(SystemExit) as exit_:
        main([str(root), "--at", "hopper=2000"])
    assert exit_.value.code == 2
    assert MISSING in capsys.readouterr().err


def test_issue35_item9_without_rliable_python_m_stats_ends_without_a_traceback(root):
    block = "import sys; sys.modules['rliable'] = None; import runpy; runpy.run_module('torchrl_sors.stats', "
    block += "run_name='__main__')"
    args = [sys.executable, "-c", block, str(root), "--at", "hopper=2000"]
    out = subprocess.run(args, capture_output=True, text=True, timeout=120)
    assert out.returncode == 2 and "Traceback" not in out.stderr, out.stderr
    assert MISSING in out.stderr
