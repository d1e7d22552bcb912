import numpy as np
import pytest

from torchrl_sors.plot import aggregate, comparison, diagnostics, load_runs, main, per_seed, table

# (env, algo, seed) -> raw CSV rows. hopper/sors/0 repeats step 2000 (the last value, 20, counts);
# hopper/sors/2 stops early; walker/sors seeds evaluated at partly different steps.
RUNS = {
    ("hopper", "sors", 0): [(1000, 10), (2000, 99), (2000, 20), (3000, 30), (4000, 40)],
    ("hopper", "sors", 1): [(1000, 12), (2000, 22), (3000, 32), (4000, 42)],
    ("hopper", "sors", 2): [(1000, 14), (2000, 24), (3000, 34)],
    ("hopper", "sac", 0): [(1000, 1), (2000, 2), (3000, 3), (4000, 4)],
    ("hopper", "sac", 1): [(1000, 3), (2000, 4), (3000, 5), (4000, 6)],
    ("walker", "sors", 0): [(1500, 100), (3000, 200)],
    ("walker", "sors", 1): [(1000, 110), (1500, 120), (3000, 220), (4500, 300)],
    ("walker", "sac_dense", 0): [(1000, 50), (2000, 60)],
    ("walker", "sac_dense", 1): [(1000, 70), (2000, 80)],
}


def write_run(run_dir, env, algo, seed, rows):
    scalars = run_dir / "logs" / "scalars" / "eval"
    scalars.mkdir(parents=True)
    (run_dir / "config.yaml").write_text(f"env:\n  name: {env}\n  frames: 4000\nalgo: {algo}\nseed: {seed}\n")
    (scalars / "true_return.csv").write_text("".join(f"{s},{v}\n" for s, v in rows))
    (scalars / "episode_length.csv").write_text("1000,7.0\n")  # ignored neighbour
    hydra = run_dir / ".hydra"  # Hydra's own config.yaml: no logs beside it, so not a run
    hydra.mkdir()
    (hydra / "config.yaml").write_text("seed: 0\n")


@pytest.fixture(scope="module")
def multirun(tmp_path_factory):
    root = tmp_path_factory.mktemp("multirun")
    for i, ((env, algo, seed), rows) in enumerate(RUNS.items()):
        write_run(root / "2025-01-01" / "12-00-00" / str(i), env, algo, seed, rows)
    (root / "unrelated").mkdir()
    (root / "unrelated" / "config.yaml").write_text("algo: sors\n")  # no CSV: not a run
    return root


@pytest.fixture(scope="module")
def runs(multirun):
    return load_runs([multirun])


def test_load_runs_finds_all(multirun, runs):
    assert sorted((r.env, r.method, r.seed) for r in runs) == sorted(RUNS)
    run = next(r for r in runs if (r.env, r.method, r.seed) == ("hopper", "sors", 0))
    np.testing.assert_array_equal(run.steps, [1000, 2000, 3000, 4000])
    np.testing.assert_array_equal(run.returns, [10, 20, 30, 40])  # duplicated step keeps its last value
    assert (run.path / "config.yaml").is_file()
    # a run dir given both directly and through its parent is loaded once
    assert len(load_runs([multirun, run.path])) == len(RUNS)
    assert len(load_runs([run.path])) == 1


def test_load_runs_skips_run_without_evaluations(tmp_path):
    write_run(tmp_path / "a", "hopper", "sac", 0, [(1000, 1.0)])
    write_run(tmp_path / "b", "hopper", "sac", 1, [])
    with pytest.warns(UserWarning, match="no evaluations"):
        assert [r.seed for r in load_runs([tmp_path])] == [0]


def test_load_runs_warns_of_a_run_short_of_its_total_steps(tmp_path):
    for seed, rows in enumerate([[(1000, 1.0), (2000, 2.0)], [(1000, 1.0)]]):
        write_run(tmp_path / str(seed), "hopper", "sac", seed, rows)
        with (tmp_path / str(seed) / "config.yaml").open("a") as f:
            f.write("total_steps: 2000\n")
    with pytest.warns(UserWarning, match=r"1 is unfinished: its last evaluation is at step 1000 of total_steps=2000"):
        runs = load_runs([tmp_path])
    assert [r.seed for r in runs] == [0, 1]  # still loaded: the tables' "at or before" reads it


def test_aggregate_shared_steps(runs):
    agg = aggregate(runs)
    assert list(agg) == [("hopper", "sors"), ("hopper", "sac"), ("walker", "sors"), ("walker", "sac_dense")]
    steps, mean, std, n = agg["hopper", "sors"]  # truncated at the shortest seed
    vals = np.array([[10, 20, 30], [12, 22, 32], [14, 24, 34]])
    np.testing.assert_array_equal(steps, [1000, 2000, 3000])
    np.testing.assert_allclose(mean, vals.mean(0))
    np.testing.assert_allclose(std, vals.std(0))
    assert n == 3
    steps, mean, std, n = agg["walker", "sors"]  # only the steps both seeds evaluated
    np.testing.assert_array_equal(steps, [1500, 3000])
    np.testing.assert_allclose(mean, [110, 210])
    np.testing.assert_allclose(std, [10, 10])
    assert n == 2


def test_aggregate_ema(runs):
    agg = aggregate(runs, ema=0.5)
    # s_0 = x_0, s_t = 0.5 s_{t-1} + 0.5 x_t, per seed
    seed0, seed1 = [1, 1.5, 2.25, 3.125], [3, 3.5, 4.25, 5.125]
    np.testing.assert_allclose(agg["hopper", "sac"][1], np.mean([seed0, seed1], 0))
    np.testing.assert_allclose(agg["hopper", "sac"][2], np.std([seed0, seed1], 0))
    # smoothed over each seed's own evaluations, then taken at the shared steps 1500 and 3000
    seed0, seed1 = [100, 150], [110, 115, 167.5, 233.75]
    np.testing.assert_allclose(agg["walker", "sors"][1], [(seed0[0] + seed1[1]) / 2, (seed0[1] + seed1[2]) / 2])
    np.testing.assert_allclose(aggregate(runs, ema=0.0)["hopper", "sac"][1], [2, 3, 4, 5])


def test_table_at_steps(runs):
    text = table(runs, [500, 2000, 4000])
    lines = text.splitlines()
    assert lines[0] == "| env | method | 500 | 2000 | 4000 |"
    # 4000: the short seed contributes its last evaluation (34 at 3000)
    assert "| hopper | SORS | n/a | 22.0 ± 1.6 (n=3) | 38.7 ± 3.4 (n=3) |" in lines
    assert "| hopper | SAC (delayed reward) | n/a | 3.0 ± 1.0 (n=2) | 5.0 ± 1.0 (n=2) |" in lines
    assert "| walker | SORS | n/a | 110.0 ± 10.0 (n=2) | 210.0 ± 10.0 (n=2) |" in lines
    assert "| walker | SAC (dense reward) | n/a | 70.0 ± 10.0 (n=2) | 70.0 ± 10.0 (n=2) |" in lines
    assert len(lines) == 6


def test_table_default_last_shared_step(runs):
    lines = table(runs).splitlines()
    assert lines[0] == "| env | method | last shared step |"
    assert "| hopper | SORS | 32.0 ± 1.6 (n=3) @ 3000 |" in lines
    assert "| walker | SORS | 210.0 ± 10.0 (n=2) @ 3000 |" in lines


def test_comparison_puts_the_paper_beside_ours_with_the_sors_over_sac_ratio(runs):
    lines = comparison(runs, [2000, 100000]).splitlines()
    assert lines[0] == "| env | line | 2000 | 100000 | paper 100k |"
    assert "| hopper | SORS | 22.0 ± 1.6 (n=3) | 38.7 ± 3.4 (n=3) | 950 |" in lines
    assert "| hopper | SAC (delayed reward) | 3.0 ± 1.0 (n=2) | 5.0 ± 1.0 (n=2) | 480 |" in lines
    assert "| hopper | SORS / SAC (delayed) | 7.33x | 7.73x | 1.98x |" in lines
    # walker: not a paper env (n/a), and no SAC-delayed line, so no ratio
    assert "| walker | SAC (dense reward) | 70.0 ± 10.0 (n=2) | 70.0 ± 10.0 (n=2) | n/a |" in lines
    assert not any(line.startswith("| walker | SORS / SAC") for line in lines)


def test_per_seed_gives_each_seeds_last_evaluation_at_or_before_each_step(runs):
    lines = per_seed(runs, [500, 2000, 4000]).splitlines()
    assert lines[0] == "| env | method | seeds | 500 | 2000 | 4000 |"
    # seed 0 repeats step 2000 (its last value, 20, counts); seed 2 stops at 3000 (34)
    assert "| hopper | SORS | 0 / 1 / 2 | n/a / n/a / n/a | 20 / 22 / 24 | 40 / 42 / 34 |" in lines
    assert "| walker | SORS | 0 / 1 | n/a / n/a | 100 / 120 | 200 / 220 |" in lines
    assert len(lines) == 6


def _scalars(run_dir, name, values):
    path = run_dir / "logs" / "scalars" / f"{name}.csv"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("".join(f"{1000 * (i + 1)},{v}\n" for i, v in enumerate(values)))


def test_diagnostics_summarise_each_runs_reward_csvs_and_wall_time(tmp_path):
    write_run(tmp_path / "sors0", "hopper", "sors", 0, [(1000, 1.0)])
    for name, values in {
        "reward/accuracy": [0.5, 0.9, 1.0],
        "reward/kendall_tau": [0.2, 0.8, 0.6],
        "reward/learned_mean": [9.0, 0.25],
        "reward/learned_std": [9.0, 0.125],
        "time/wall": [60.0, 150.0],
    }.items():
        _scalars(tmp_path / "sors0", name, values)
    write_run(tmp_path / "sac1", "hopper", "sac", 1, [(1000, 1.0)])
    _scalars(tmp_path / "sac1", "time/wall", [30.0])
    write_run(tmp_path / "sac0", "hopper", "sac", 0, [(1000, 1.0)])  # no wall-time CSV
    lines = diagnostics(load_runs([tmp_path])).splitlines()
    assert lines[2:] == [
        "| hopper | SORS | 0 | 2.5 | 0.800 (0.500) | 0.600 (0.200) | 0.250 / 0.125 |",
        "| hopper | SAC (delayed reward) | 0 | n/a | - | - | - |",
        "| hopper | SAC (delayed reward) | 1 | 0.5 | - | - | - |",
    ]


def test_main_paper_needs_steps(multirun, runs, tmp_path, capsys):
    with pytest.raises(SystemExit):
        main([str(multirun), "--out", str(tmp_path / "f.png"), "--paper"])
    assert "--paper needs --steps" in capsys.readouterr().err
    main([str(multirun), "--out", str(tmp_path / "f.png"), "--paper", "--steps", "2000,100000"])
    assert "| hopper | SORS / SAC (delayed) | 7.33x | 7.73x | 1.98x |" in (tmp_path / "f.md").read_text()
    with pytest.raises(SystemExit):
        main([str(multirun), "--out", str(tmp_path / "f.png"), "--details"])
    assert "--details needs --steps" in capsys.readouterr().err
    main([str(multirun), "--out", str(tmp_path / "f.png"), "--details", "--steps", "2000"])
    assert (tmp_path / "f.md").read_text() == "\n".join(
        [table(runs, [2000]), per_seed(runs, [2000]), diagnostics(runs)]
    )


def test_main_writes_png_and_table(multirun, runs, tmp_path, capsys):
    out = tmp_path / "figs" / "result.png"
    main([str(multirun), "--out", str(out), "--ema", "0.6", "--steps", "2000,4000"])
    data = out.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 1000
    md = out.with_suffix(".md").read_text()
    assert md == table(runs, [2000, 4000])
    assert md in capsys.readouterr().out


def test_issue35_item9_by_default_the_figure_and_table_go_to_outputs_plots_and_are_named(
    multirun, tmp_path, monkeypatch, capsys
):
    """Not the current directory (the repo root, where git saw them): ``outputs/`` is git-ignored."""
    monkeypatch.chdir(tmp_path)
    main([str(multirun)])
    written = sorted(str(p.relative_to(tmp_path)) for p in tmp_path.rglob("*") if p.is_file())
    assert written == ["outputs/plots/sors_figure.md", "outputs/plots/sors_figure.png"]
    printed = capsys.readouterr().out
    assert f"wrote outputs/plots/sors_figure.png and outputs/plots/sors_figure.md ({len(RUNS)} runs)" in printed
    with pytest.raises(SystemExit):
        main(["--help"])
    usage = " ".join(capsys.readouterr().out.split())
    assert "(default: outputs/plots/sors_figure.png, below the current directory)" in usage


def test_main_table_path(multirun, tmp_path):
    main([str(multirun), "--out", str(tmp_path / "f.png"), "--table", str(tmp_path / "t.md")])
    assert "last shared step" in (tmp_path / "t.md").read_text()


def test_main_no_runs(tmp_path, capsys):
    (tmp_path / "empty").mkdir()
    with pytest.raises(SystemExit) as exc:
        main([str(tmp_path / "empty"), "--out", str(tmp_path / "f.png")])
    assert exc.value.code == 2
    assert str(tmp_path / "empty") in capsys.readouterr().err
    with pytest.raises(SystemExit) as exc:
        main([str(tmp_path / "missing")])
    assert exc.value.code == 2
    assert not (tmp_path / "f.png").exists()


@pytest.mark.parametrize(("option", "value"), [("--ema", "1.0"), ("--ema", "-0.1"), ("--ema", "x"), ("--steps", "25k")])
def test_main_bad_option(multirun, tmp_path, capsys, option, value):
    with pytest.raises(SystemExit) as exc:
        main([str(multirun), "--out", str(tmp_path / "f.png"), option, value])
    assert exc.value.code == 2
    assert value in capsys.readouterr().err


def test_issue19_item11_details_show_rrd_runs_kendall_tau_and_learned_scale(tmp_path):
    """An RRD run logs no pair accuracy (RRD fits single episodes) but does log Kendall tau and the
    learned reward's scale: --details shows them instead of "-"."""
    run_dir = tmp_path / "rrd0"
    write_run(run_dir, "hopper", "sors", 0, [(1000, 1.0)])
    (run_dir / "config.yaml").write_text(  # what a `reward=rrd agent=sac` run saves
        "env:\n  name: hopper\nalgo: null\nagent: sac\nseed: 0\nreward:\n  source: rrd\n"
    )
    # the reward CSVs a smoke `reward=rrd agent=sac` run writes (no reward/accuracy.csv)
    for name, values in {
        "reward/kendall_tau": [0.1, 0.5, 0.3],
        "reward/learned_mean": [2.0, 0.5],
        "reward/learned_std": [1.0, 0.25],
        "reward/loss_rrd": [3.0, 1.0],
        "time/wall": [120.0],
    }.items():
        _scalars(run_dir, name, values)
    lines = diagnostics(load_runs([tmp_path])).splitlines()
    assert lines[2:] == ["| hopper | RRD + SAC | 0 | 2.0 | - | 0.300 (0.100) | 0.500 / 0.250 |"]


def test_runs_with_step_subsets_are_a_line_of_their_own(tmp_path):
    write_run(tmp_path / "full", "halfcheetah", "sors", 0, [(1000, 1.0)])
    write_run(tmp_path / "k100", "halfcheetah", "sors", 0, [(1000, 2.0)])
    with (tmp_path / "k100" / "config.yaml").open("a") as f:
        f.write("reward:\n  steps_per_episode: 100\n")
    assert sorted(r.method for r in load_runs([tmp_path])) == ["sors", "sors_k100"]


def test_every_line_of_a_figure_gets_its_own_colour(tmp_path):
    """A line the plot has no colour for (a sweep's ``sors_k100``) must not take a known line's."""
    from matplotlib.colors import to_hex

    from torchrl_sors.plot import COLORS, line_colors, plot

    methods = [*COLORS, "sors_k100", "sors_k50"]
    colors = line_colors(methods)
    assert colors["sors"] == COLORS["sors"] and len({to_hex(c) for c in colors.values()}) == len(methods)
    for method in ("sors", "sac", "sors_k100"):
        write_run(tmp_path / method, "halfcheetah", "sors", 0, [(1000, 1.0), (2000, 2.0)])
    with (tmp_path / "sors_k100" / "config.yaml").open("a") as f:
        f.write("reward:\n  steps_per_episode: 100\n")
    (tmp_path / "sac" / "config.yaml").write_text("env:\n  name: halfcheetah\nalgo: sac\nseed: 0\n")
    figure = plot(load_runs([tmp_path]), tmp_path / "fig.png")
    assert figure.is_file()
