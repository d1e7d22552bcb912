"""The few-seed statistics (rliable) on run directories with known scores."""

import importlib.util
import subprocess
import sys
from pathlib import Path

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
STATS_MD = Path(__file__).resolve().parents[1] / "benchmarks" / "results" / "stats.md"


def tables(text):
    """Each markdown table of ``text`` as (header cells, {first cell: row cells})."""
    out, block = [], []
    for line in [*text.splitlines(), ""]:
        if line.startswith("|"):
            block.append([cell.strip() for cell in line.strip().strip("|").split("|")])
        elif block:
            out.append((block[0], {cells[0]: cells for cells in block[2:]}))
            block = []
    return out


def table(text, word):
    """The rows of the first table whose header has ``word`` in a cell, by their first cell."""
    return next(rows for header, rows in tables(text) if any(word in cell for cell in header))


def per_task(text):
    """The per-task table's rows by (env, method)."""
    header, _ = next(t for t in tables(text) if "mean ± std" in t[0])
    lines = text.split(" | ".join(header) + " |")[1].split("\n\n")[0].splitlines()[2:]
    rows = ([cell.strip() for cell in line.strip().strip("|").split("|")] for line in lines)
    return {tuple(cells[:2]): cells for cells in rows}


def point(cell):
    return float(cell.split(" [")[0])


def arrays(scores):
    return {env: {m: np.array(v, dtype=float) for m, v in methods.items()} for env, methods in scores.items()}


HOPPER = SCORES["hopper"]  # normalised by its own seeds' means 100 and 600: SORS 0.4, 0.8, 1.2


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
    assert per_task(text)["hopper", "SORS"][2:] == [
        "3 (0-2)", "500.0 ± 163.3", "500.0 [300.0, 700.0] ‡"  # population std; IQM of 3 = mean; range of 3
    ]  # fmt: skip
    # normalised: hopper (x - 100) / 500 -> SORS 0.4, 0.8, 1.2; walker2d (x - 150) / 250 -> -0.2, 0, 0.2
    agg = table(text, "median")
    assert point(agg["SORS"][2]) == 0.40  # mean of 0.4, 0.8, 1.2, -0.2, 0, 0.2
    assert agg["SAC (delayed reward)"][2].startswith("0.00 [")
    assert agg["SAC (dense reward)"][2].startswith("1.00 [")
    # SORS beats every delayed-SAC seed on hopper; on walker2d the scores are the same runs' values
    p = table(text, "P(SORS")
    assert p["hopper"][-1] == "all 9 seed pairs favour SORS"
    assert p["walker2d"][-1].startswith("0.50 [")
    assert p["all tasks"][-1].startswith("0.75 [")


@needs_rliable
def test_each_envs_probability_of_improvement_uses_all_its_seeds_the_aggregate_the_common_ones():
    five = {"sors": np.array([0.0, 0, 0, 10, 10]), "sac": np.ones(5), "sac_dense": np.full(5, 20.0)}
    text = aggregate_table({"halfcheetah": five, "hopper": arrays(SCORES)["hopper"]}, reps=200)
    p = table(text, "P(SORS")
    assert p["halfcheetah"][1:] == ["5 × 5", "0.40 [0.00, 0.80]: 10 of 25 seed pairs favour SORS"]
    assert p["all tasks"][1] == "2 tasks × 3 × 3"
    assert p["all tasks"][-1].startswith("0.50 [")  # halfcheetah's lowest 3: 0; hopper: 1


@needs_rliable
def test_rule_a_a_task_whose_dense_line_is_not_above_its_delayed_line_is_undefined_and_left_out():
    # walker2d: SAC-dense mean below SAC-delayed's (the normalised score would change sign);
    # swimmer: equal means (it would divide by zero)
    scores = {
        "hopper": HOPPER,
        "walker2d": {"sors": [200, 250, 300], "sac": [100, 150, 200], "sac_dense": [50, 50, 50]},
        "swimmer": {"sors": [1, 2, 3], "sac": [10, 20, 30], "sac_dense": [20, 20, 20]},
    }
    text = aggregate_table(arrays(scores), reps=200)
    alone = aggregate_table(arrays({"hopper": HOPPER}), reps=200)
    agg, agg_alone = table(text, "median"), table(alone, "median")
    for method in agg_alone:  # the same points as over hopper alone
        assert [point(c) for c in agg[method][1:]] == [point(c) for c in agg_alone[method][1:]], method
    assert point(agg["SORS"][2]) == 0.80
    anchors = table(text, "= 0)")
    for env in ("walker2d", "swimmer"):
        assert anchors[env][-1].startswith("undefined"), anchors[env]
        assert "left out" in anchors[env][-1]
    line = next(line for line in text.splitlines() if line.startswith("Aggregate"))
    assert "over hopper" in line and "swimmer and walker2d left out" in line
    assert "nan" not in text.lower()


@needs_rliable
def test_rule_b_probability_of_improvement_is_on_raw_returns_whatever_the_normalisation():
    base = {"hopper": HOPPER, "walker2d": {"sors": [200, 250, 300], "sac": [100, 150, 200], "sac_dense": [400] * 3}}
    texts = []
    for dense in ([400] * 3, [4000] * 3, [50] * 3):  # the normaliser scaled, then below SAC-delayed
        scores = arrays(base)
        scores["walker2d"]["sac_dense"] = np.array(dense, dtype=float)
        texts.append(aggregate_table(scores, reps=200))
    p = [table(text, "P(SORS") for text in texts]
    assert p[0] == p[1] == p[2]
    # (i, j) pairs with SORS_i > SAC_j: 8 of 9, one tie (200 = 200): P = 8.5 / 9
    assert p[0]["walker2d"][-1].startswith("0.94 [")
    assert p[0]["walker2d"][-1].endswith("] ‡: 8 of 9 seed pairs favour SORS, 1 tie")
    assert p[0]["all tasks"][-1].startswith(f"{(1 + 8.5 / 9) / 2:.2f} [")


@needs_rliable
def test_rule_c_the_normalisers_are_the_means_of_the_seeds_the_aggregate_uses():
    # halfcheetah's seeds 3 and 4 are far off; hopper has 3 seeds, so the aggregate takes seeds 0-2
    wild = {"sors": [40, 50, 60, 0, 0], "sac": [0, 10, 20, 5000, 9000], "sac_dense": [100, 100, 100, 20000, 30000]}
    text = aggregate_table(arrays({"halfcheetah": wild, "hopper": HOPPER}), reps=200)
    agg = table(text, "median")
    assert point(agg["SORS"][2]) == round((0.44444 * 3 + 2.4) / 6, 2)
    assert agg["SAC (delayed reward)"][2].startswith("0.00 [")  # each anchor's mean is its own 0 ...
    assert agg["SAC (dense reward)"][2].startswith("1.00 [")  # ... and 1
    anchors = table(text, "= 0)")
    assert anchors["halfcheetah"][1:] == ["0-2", "10.0", "100.0", "0.44"]  # SORS (x - 10) / 90
    assert anchors["hopper"][1:] == ["0-2", "100.0", "600.0", "0.80"]


@needs_rliable
def test_rule_d_the_bootstrap_is_stratified_by_task():
    from rliable import library as rly
    from rliable import metrics

    # normalised SORS is 0 on every seed of one task and 2 on every seed of the other: a bootstrap that
    # resamples runs within each task keeps three of each, so every replicate's IQM, mean and median
    # is 1; one over tasks, or over the pooled runs, gives replicates of 0 or 2
    scores = {
        "ant": {"sors": [10, 10, 10], "sac": [5, 10, 15], "sac_dense": [20, 20, 20]},
        "hopper": {"sors": [30, 30, 30], "sac": [5, 10, 15], "sac_dense": [15, 20, 25]},
    }
    text = aggregate_table(arrays(scores), reps=200)
    agg = table(text, "median")
    assert agg["SORS"][1:] == ["1.00 [1.00, 1.00]"] * 3
    # and the intervals are rliable's StratifiedBootstrap's on the same stream
    sac = np.array([[-0.5, -0.5], [0, 0], [0.5, 0.5]])  # SAC-delayed, normalised: (x - 10) / 10 on both

    def summary(x):
        return np.array([metrics.aggregate_iqm(x), metrics.aggregate_mean(x), metrics.aggregate_median(x)])

    np.random.seed(0)
    _, interval = rly.get_interval_estimates({"sac": sac}, summary, reps=200, random_state=np.random.RandomState(0))
    expected = [f"[{interval['sac'][0, i]:.2f}, {interval['sac'][1, i]:.2f}]" for i in range(3)]
    assert [cell.split(" ", 1)[1] for cell in agg["SAC (delayed reward)"][1:]] == expected


@needs_rliable
def test_rule_e_few_seed_intervals_say_seed_range_and_p_of_1_or_0_is_a_count_of_seed_pairs():
    scores = {
        "hopper": HOPPER,  # SORS above every SAC-delayed seed
        "walker2d": {"sors": [200, 250, 300], "sac": [100, 150, 200], "sac_dense": [400] * 3},
        "halfcheetah": {"sors": [0] * 5, "sac": [1, 2, 3, 4, 5], "sac_dense": [100] * 5},  # below every one
    }
    text = aggregate_table(arrays(scores), reps=200)
    rows = per_task(text)
    assert len(rows) == 9
    for (env, _), cells in rows.items():
        assert cells[-1].endswith(" ‡") == (env != "halfcheetah"), cells  # marked where n <= 4
    footnote = [line for line in text.splitlines() if line.startswith("‡")]
    assert len(footnote) == 1 and "seed range" in footnote[0] and "not a 95 % confidence interval" in footnote[0]
    p = table(text, "P(SORS")
    assert p["hopper"][1:] == ["3 × 3", "all 9 seed pairs favour SORS"]
    assert p["halfcheetah"][1:] == ["5 × 5", "no seed pair favours SORS"]
    assert p["walker2d"][-1].startswith("0.94 [") and "‡" in p["walker2d"][-1]
    assert "1.00 [1.00, 1.00]" not in "".join(c[-1] for c in p.values())
    assert "overlap" not in text.lower()


@needs_rliable
def test_rule_f_the_aggregate_says_its_seeds_and_anchors(tmp_path):
    seeds = {"hopper": {m: [3, 5, 7] for m in HOPPER}, "halfcheetah": {"sors": range(5), "sac": range(5)}}
    seeds["halfcheetah"]["sac_dense"] = range(1, 6)
    for env, methods in seeds.items():
        for method, ids in methods.items():
            for i, seed in enumerate(ids):
                write_run(tmp_path / f"{env}_{method}_{seed}", env, method, seed, [(1000, 100.0 * (i + 1))])
    out = tmp_path / "stats.md"
    main([str(tmp_path), "--at", "hopper=1000,halfcheetah=1000", "--reps", "100", "--out", str(out)])
    header, text = out.read_text().split("\n", 1)
    command = f"python -m torchrl_sors.stats {tmp_path} --at hopper=1000,halfcheetah=1000 --reps 100 --out {out}"
    assert header == f"<!-- generated: {command} -->"  # the file says how it was made
    anchors = table(text, "= 0)")
    assert anchors["hopper"][1] == "3, 5, 7"
    assert anchors["halfcheetah"][1] == "SORS 0-2; SAC (delayed reward) 0-2; SAC (dense reward) 1-3"
    assert per_task(text)["hopper", "SORS"][2] == "3 (3, 5, 7)"
    head = text.split("| method | IQM")[0]
    assert "SAC-delayed = 0" in head and "SAC-dense = 1" in head and "the lowest 3 of each task" in head
    assert text.startswith("Scores: each run's last evaluation of the true return at or before step halfcheetah 1000, ")


def test_the_committed_stats_md_labels_few_seed_intervals_and_argues_from_no_overlap():
    text = STATS_MD.read_text()
    assert "overlap" not in text.lower() and "‡" in text and "1.00 [1.00, 1.00]" not in text
    assert "SAC-delayed = 0" in text and "SAC-dense = 1" in text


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


def test_the_untrained_row_and_every_line_not_above_it_are_named():
    """Issue 36 item 3: a line whose mean is not above the step-0 policy has not learned, and says so."""
    scores = {"ant": {"sors": np.array([1325.0, 849.0, 718.0]), "sac": np.array([-5.0, 59.0, 68.0])}}
    scores["ant"]["sac_dense"] = np.array([2723.0, 2272.0, 2588.0])
    text = aggregate_table(scores, reps=50, untrained={"ant": np.array([982.0, 990.0, 981.0])})
    assert "| ant | untrained (step 0) | 3 | 984.3 ± 4.0 | - |" in text
    assert "Not above the untrained policy (mean at the step against step 0): ant SORS (964.0 against 984.3); " in text
    assert "SAC (dense reward) (" not in text.split("Not above")[1].split("\n")[0]
    assert "Not above" not in aggregate_table(scores, reps=50)  # without step-0 scores, no such claim
