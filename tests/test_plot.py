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
    (run_dir / "config.yaml").write_text(f"env:\n  name: {env}\nalgo: {algo}\nseed: {seed}\n")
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
    text = table(runs, [500, 2000, 4000], nearest_before=True)
    lines = text.splitlines()
    # the header names the steps used; 500: none has an evaluation (n/a); no step-0 evaluations here
    assert lines[0] == "| env | method | untrained (step 0) | 500 | 2k (eval at 1.5k, 2k) | 4k (eval at 2k, 3k, 4k) |"
    # 4000: the short seed contributes its last evaluation (34 at 3000)
    assert "| hopper | SORS | n/a | n/a | 22.0 ± 1.6 (n=3) | 38.7 ± 3.4 (n=3) |" in lines
    assert "| hopper | SAC (delayed reward) | n/a | n/a | 3.0 ± 1.0 (n=2) | 5.0 ± 1.0 (n=2) |" in lines
    assert "| walker | SORS | n/a | n/a | 110.0 ± 10.0 (n=2) | 210.0 ± 10.0 (n=2) |" in lines
    assert "| walker | SAC (dense reward) | n/a | n/a | 70.0 ± 10.0 (n=2) | 70.0 ± 10.0 (n=2) |" in lines
    assert len(lines) == 8 and lines[6] == ""


def test_table_default_last_shared_step(runs):
    lines = table(runs).splitlines()
    assert lines[0] == "| env | method | untrained (step 0) | last shared step |"
    assert "| hopper | SORS | n/a | 32.0 ± 1.6 (n=3) @ 3000 |" in lines
    assert "| walker | SORS | n/a | 210.0 ± 10.0 (n=2) @ 3000 |" in lines
    assert "last step evaluated by all of its seeds" in lines[-1]


def test_comparison_puts_the_paper_beside_ours_with_the_sors_over_sac_ratio(runs):
    lines = comparison(runs, [2000, 100000], nearest_before=True).splitlines()
    assert lines[0] == (
        "| env | line | untrained (step 0) | 2k (eval at 1.5k, 2k) | 100k (eval at 2k, 3k, 4k, 4.5k) | paper 100k |"
    )
    assert "| hopper | SORS | n/a | 22.0 ± 1.6 (n=3) | 38.7 ± 3.4 (n=3) | 950 |" in lines
    assert "| hopper | SAC (delayed reward) | n/a | 3.0 ± 1.0 (n=2) | 5.0 ± 1.0 (n=2) | 480 |" in lines
    assert "| hopper | SORS / SAC (delayed) | - | 7.33x | 7.73x | 1.98x |" in lines
    # walker: not a paper env (n/a), and no SAC-delayed line, so no ratio
    assert "| walker | SAC (dense reward) | n/a | 70.0 ± 10.0 (n=2) | 70.0 ± 10.0 (n=2) | n/a |" in lines
    assert not any(line.startswith("| walker | SORS / SAC") for line in lines)


def test_per_seed_gives_each_seeds_last_evaluation_at_or_before_each_step(runs):
    lines = per_seed(runs, [500, 2000, 4000], nearest_before=True).splitlines()
    assert lines[0] == (
        "| env | method | seeds | untrained (step 0) | 500 | 2k (eval at 1.5k, 2k) | 4k (eval at 2k, 3k, 4k) |"
    )
    # seed 0 repeats step 2000 (its last value, 20, counts); seed 2 stops at 3000 (34)
    assert "| hopper | SORS | 0 / 1 / 2 | n/a / n/a / n/a | n/a / n/a / n/a | 20 / 22 / 24 | 40 / 42 / 34 |" in lines
    assert "| walker | SORS | 0 / 1 | n/a / n/a | n/a / n/a | 100 / 120 | 200 / 220 |" in lines
    assert len(lines) == 8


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
    assert lines[2:-2] == [
        "| hopper | SORS | 0 | 2.5 | 0.800 (0.500) | 0.600 (0.200) | 0.250 / 0.125 |",
        "| hopper | SAC (delayed reward) | 0 | n/a | - | - | - |",
        "| hopper | SAC (delayed reward) | 1 | 0.5 | - | - | - |",
    ]


def test_main_paper_needs_steps(multirun, runs, tmp_path, capsys):
    with pytest.raises(SystemExit):
        main([str(multirun), "--out", str(tmp_path / "f.png"), "--paper"])
    assert "--paper needs --steps" in capsys.readouterr().err
    main([str(multirun), "--out", str(tmp_path / "f.png"), "--paper", "--steps", "2000,100000", "--nearest-before"])
    assert "| hopper | SORS / SAC (delayed) | - | 7.33x | 7.73x | 1.98x |" in (tmp_path / "f.md").read_text()
    with pytest.raises(SystemExit):
        main([str(multirun), "--out", str(tmp_path / "f.png"), "--details"])
    assert "--details needs --steps" in capsys.readouterr().err
    args = [str(multirun), "--out", str(tmp_path / "f.png"), "--details", "--steps", "2000", "--nearest-before"]
    main(args)
    header = f"<!-- generated: python -m torchrl_sors.plot {' '.join(args)} -->\n"  # how the file was made
    assert (tmp_path / "f.md").read_text() == header + "\n".join(
        [table(runs, [2000], nearest_before=True), per_seed(runs, [2000], nearest_before=True), diagnostics(runs)]
    )


def test_main_writes_png_and_table(multirun, runs, tmp_path, capsys):
    out = tmp_path / "figs" / "result.png"
    main([str(multirun), "--out", str(out), "--ema", "0.6", "--steps", "2000,4000", "--nearest-before"])
    data = out.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 1000
    header, md = out.with_suffix(".md").read_text().split("\n", 1)
    assert header.startswith("<!-- generated: python -m torchrl_sors.plot ") and "--ema 0.6" in header
    assert md == table(runs, [2000, 4000], nearest_before=True)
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
    assert lines[2:-2] == ["| hopper | RRD + SAC | 0 | 2.0 | - | 0.300 (0.100) | 0.500 / 0.250 |"]


def test_runs_with_step_subsets_are_a_line_of_their_own(tmp_path):
    write_run(tmp_path / "full", "halfcheetah", "sors", 0, [(1000, 1.0)])
    write_run(tmp_path / "k100", "halfcheetah", "sors", 0, [(1000, 2.0)])
    with (tmp_path / "k100" / "config.yaml").open("a") as f:
        f.write("reward:\n  steps_per_episode: 100\n")
    assert sorted(r.method for r in load_runs([tmp_path])) == ["sors", "sors_k100"]
    for name, draw in (
        ("s100", "subset_draw: stratified\n"),
        ("s100c", "subset_draw: stratified\n  common_offsets: true\n"),
    ):
        write_run(tmp_path / name, "halfcheetah", "sors", 0, [(1000, 3.0)])
        with (tmp_path / name / "config.yaml").open("a") as f:
            f.write("reward:\n  steps_per_episode: 100\n  " + draw)
    assert sorted(r.method for r in load_runs([tmp_path])) == ["sors", "sors_k100", "sors_s100", "sors_s100c"]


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


# ---- issue 36: no other step or run silently; the untrained policy in every table --------------------------


def _write(run_dir, env, algo, seed, rows, **settings):
    """A run whose ``config.yaml`` also sets ``settings`` (dotted keys)."""
    from omegaconf import OmegaConf

    write_run(run_dir, env, algo, seed, rows)
    cfg = OmegaConf.load(run_dir / "config.yaml")
    for key, value in settings.items():
        OmegaConf.update(cfg, key, value, force_add=True)
    OmegaConf.save(cfg, run_dir / "config.yaml")


EVERY_10K = [(s, s / 100) for s in range(0, 100_001, 10_000)]


def test_issue36_a_step_some_run_did_not_evaluate_is_refused_naming_the_nearest_evaluated_steps(tmp_path, capsys):
    for seed in range(2):
        _write(tmp_path / f"sors{seed}", "hopper", "sors", seed, EVERY_10K)
    runs = load_runs([tmp_path])
    for build in (table, per_seed, comparison):
        with pytest.raises(ValueError, match=r"--steps 25000: no evaluation at 25000 in hopper/SORS seed 0 .*"):
            build(runs, [20000, 25000])
    with pytest.raises(ValueError) as err:
        table(runs, [25000])
    assert "nearest: 20000, 30000" in str(err.value) and "--nearest-before" in str(err.value)
    with pytest.raises(ValueError, match=r"no evaluation at 120000 in hopper/SORS seed 0 .*nearest: 100000\b"):
        table(runs, [120000])
    out = tmp_path / "f.png"
    with pytest.raises(SystemExit) as exc:
        main([str(tmp_path), "--out", str(out), "--steps", "20000,25000"])
    assert exc.value.code == 2 and "nearest: 20000, 30000" in capsys.readouterr().err
    assert not out.exists() and not out.with_suffix(".md").exists()
    # evaluated steps: no refusal, plain headers
    assert table(runs, [20000, 100000]).splitlines()[0] == "| env | method | untrained (step 0) | 20k | 100k |"


def test_issue36_nearest_before_takes_the_last_evaluation_and_the_header_names_the_step_used(tmp_path):
    for seed in range(2):
        _write(tmp_path / f"sors{seed}", "hopper", "sors", seed, EVERY_10K)
    runs = load_runs([tmp_path])
    lines = table(runs, [25000, 50000, 75000], nearest_before=True).splitlines()
    assert lines[0] == "| env | method | untrained (step 0) | 25k (eval at 20k) | 50k | 75k (eval at 70k) |"
    assert lines[2] == "| hopper | SORS | 0.0 ± 0.0 (n=2) | 200.0 ± 0.0 (n=2) | 500.0 ± 0.0 (n=2) | 700.0 ± 0.0 (n=2) |"
    assert "each seed's last evaluation at or before the step" in table(runs, [25000], nearest_before=True)
    assert per_seed(runs, [25000], nearest_before=True).splitlines()[0].endswith("| 25k (eval at 20k) |")
    main([str(tmp_path), "--out", str(tmp_path / "f.png"), "--steps", "25000", "--nearest-before", "--details"])
    assert "25k (eval at 20k)" in (tmp_path / "f.md").read_text()


def test_issue36_runs_of_one_line_must_differ_only_in_their_seed(tmp_path, capsys):
    from torchrl_sors.plot import check_groups

    rows = [(0, 1.0), (1000, 2.0)]
    # keys that choose how, not what, and the seed: one line
    _write(tmp_path / "a", "hopper", "sors", 0, rows, total_steps=1000, num_threads=1, **{"sac.impl": "torchrl"})
    _write(tmp_path / "b", "hopper", "sors", 1, rows, total_steps=1000, resume="/x", **{
        "logger.progress": False, "checkpoint_interval": 7, "reward.kernel": "autograd", "reward.precision": "bf16",
        "reward.concurrent": True, "collection": "lean", "td3.impl": "torchrl",
    })  # fmt: skip
    # an old layout (sac.batch_size, now agent.batch_size) at the default compares equal
    _write(tmp_path / "c", "hopper", "sors", 2, rows, total_steps=1000, **{"sac.batch_size": 100})
    runs = load_runs([tmp_path])
    assert check_groups(runs) == runs
    # another budget in the group: refused naming the runs and the key
    _write(tmp_path / "d", "hopper", "sors", 0, [(0, 1.0), (30000, 2.0)], total_steps=30000)
    with pytest.raises(ValueError) as err:
        check_groups(load_runs([tmp_path]))
    text = str(err.value)
    assert "hopper/SORS" in text and "total_steps" in text and "30000" in text and "1000" in text
    assert str(tmp_path / "d") in text and str(tmp_path / "a") in text and "--split-settings" in text
    with pytest.raises(SystemExit) as exc:
        main([str(tmp_path), "--out", str(tmp_path / "f.png")])
    assert exc.value.code == 2 and "total_steps" in capsys.readouterr().err
    assert not (tmp_path / "f.png").exists()
    # with --split-settings: one line per setting, labelled by the differing key
    main([str(tmp_path), "--out", str(tmp_path / "f.png"), "--split-settings"])
    md = (tmp_path / "f.md").read_text()
    assert "| hopper | SORS [total_steps=1000] | 1.0 ± 0.0 (n=3) |" in md
    assert "| hopper | SORS [total_steps=30000] | 1.0 ± 0.0 (n=1) |" in md
    # eval_episodes and the reward estimator count too
    for key, value in (("eval_episodes", 10), ("reward.num_pairs", 3)):
        _write(tmp_path / key, "walker2d", "sac", 0, rows, **{key: value})
        _write(tmp_path / f"{key}1", "walker2d", "sac", 1, rows)
        with pytest.raises(ValueError, match=key.replace(".", r"\.")):
            check_groups(load_runs([tmp_path / key, tmp_path / f"{key}1"]))


def test_issue36_two_runs_of_one_line_with_the_same_seed_are_refused(tmp_path, capsys):
    from torchrl_sors.plot import check_groups

    rows = [(0, 1.0), (1000, 2.0)]
    _write(tmp_path / "x" / "seed0", "hopper", "sors", 0, rows)
    _write(tmp_path / "y" / "seed0", "hopper", "sors", 0, rows)
    for split in (False, True):
        with pytest.raises(ValueError) as err:
            check_groups(load_runs([tmp_path]), split=split)
        text = str(err.value)
        assert "seed 0" in text and str(tmp_path / "x" / "seed0") in text and str(tmp_path / "y" / "seed0") in text
    with pytest.raises(SystemExit) as exc:
        main([str(tmp_path), "--out", str(tmp_path / "f.png"), "--split-settings"])
    assert exc.value.code == 2


def test_issue36_the_readme_smoke_and_quick_runs_are_not_averaged_as_two_seeds(tmp_path):
    """``plot outputs/hopper`` after ``+experiment=smoke`` and ``+experiment=quick``: two seed-0 SORS runs."""
    from omegaconf import OmegaConf

    from torchrl_sors.config import TrainConfig

    for name, steps in (("smoke", 1500), ("quick", 30000)):
        run_dir = tmp_path / "hopper" / "sors" / f"seed0_{name}"
        cfg = OmegaConf.merge(
            OmegaConf.structured(TrainConfig),
            {"env": OmegaConf.load("torchrl_sors/conf/env/hopper.yaml")},  # @package env
            OmegaConf.load(f"torchrl_sors/conf/experiment/{name}.yaml"),
        )
        write_run(run_dir, "hopper", "sors", 0, [(0, 1.0), (steps, 2.0)])
        OmegaConf.save(cfg, run_dir / "config.yaml")
    with pytest.raises(SystemExit) as exc:
        main([str(tmp_path / "hopper"), "--out", str(tmp_path / "f.png")])
    assert exc.value.code == 2 and not (tmp_path / "f.png").exists()


def _untrained_runs(root):
    """hopper SORS / SAC seeds 0-2 (the same step-0 evaluations, as the same actor init) and ant SORS, seeds 0-1."""
    for seed, start in enumerate([10.0, 20.0, 60.0]):
        for algo in ("sors", "sac"):
            _write(root / f"hopper_{algo}{seed}", "hopper", algo, seed, [(0, start), (10000, start + 100)],
                   eval_episodes=3)  # fmt: skip
    for seed, start in enumerate([980.0, 990.0]):
        _write(root / f"ant_sors{seed}", "ant", "sors", seed, [(0, start), (10000, 5.0)], eval_episodes=3)
    return load_runs([root])


def test_issue36_every_table_has_the_untrained_policy_and_says_how_it_was_made(tmp_path):
    runs = _untrained_runs(tmp_path)
    lines = table(runs, [10000]).splitlines()
    assert lines[0] == "| env | method | untrained (step 0) | 10k |"
    assert "| hopper | SORS | 30.0 ± 21.6 (n=3) | 130.0 ± 21.6 (n=3) |" in lines
    assert "| ant | SORS | 985.0 ± 5.0 (n=2) | 5.0 ± 0.0 (n=2) |" in lines
    note = lines[-1]
    assert lines[-2] == "" and "mean ± population std over n seeds" in note and "10k" in note
    assert "3 deterministic evaluation episodes" in note and "step 0" in note
    assert table(runs).splitlines()[0] == "| env | method | untrained (step 0) | last shared step |"
    seeds = per_seed(runs, [10000]).splitlines()
    assert seeds[0] == "| env | method | seeds | untrained (step 0) | 10k |"
    assert "| hopper | SAC (delayed reward) | 0 / 1 / 2 | 10 / 20 / 60 | 110 / 120 / 160 |" in seeds
    assert seeds[-2] == "" and "per seed" in seeds[-1].lower()
    paper = comparison(runs, [10000]).splitlines()
    assert paper[0] == "| env | line | untrained (step 0) | 10k |"
    assert "| hopper | SORS | 30.0 ± 21.6 (n=3) | 130.0 ± 21.6 (n=3) |" in paper
    assert "| hopper | SORS / SAC (delayed) | - | 1.00x |" in paper
    assert paper[-2] == "" and "paper" in paper[-1]
    assert diagnostics(runs).splitlines()[-2] == ""
    # a run without a step-0 evaluation: n/a there, not another step
    _write(tmp_path / "walker", "walker2d", "sac", 0, [(10000, 1.0)])
    assert "| walker2d | SAC (delayed reward) | n/a | 1.0 ± 0.0 (n=1) |" in table(load_runs([tmp_path]), [10000])


REFERENCE = (
    "env,policy,seed,episode,return,length\n"
    + "".join(f"ant,zero_action,{s},{e},{1000 + s + e},1000\n" for s in range(3) for e in range(5))
    + "".join(f"humanoid,zero_action,{s},{e},100,20\n" for s in range(3) for e in range(5))
)


def test_issue36_a_reference_csv_adds_a_zero_action_row_to_the_tables_of_its_envs(tmp_path, capsys):
    from torchrl_sors.plot import load_reference

    runs = _untrained_runs(tmp_path / "runs")
    (tmp_path / "ref.csv").write_text(REFERENCE)
    ref = load_reference([tmp_path / "ref.csv"])
    lines = table(runs, [10000], reference=ref).splitlines()
    # per seed the mean of its 5 episodes (1002, 1003, 1004), then mean ± std over the 3 seeds; first in its env
    assert lines[lines.index("| ant | SORS | 985.0 ± 5.0 (n=2) | 5.0 ± 0.0 (n=2) |") - 1] == (
        "| ant | zero action | 1003.0 ± 0.8 (n=3) | - |"
    )
    assert not any("humanoid" in line for line in lines[:-1])  # no runs of that env: no row
    assert not any(line.startswith("| hopper | zero action") for line in lines)
    assert "zero action" in lines[-1] and "each seed's mean over its 5 episodes, then mean ± std" in lines[-1]
    seeds = per_seed(runs, [10000], reference=ref).splitlines()
    assert "| ant | zero action | 0 / 1 / 2 | 1002 / 1003 / 1004 | - |" in seeds
    assert "| ant | zero action | 1003.0 ± 0.8 (n=3) | - |" in comparison(runs, [10000], reference=ref)
    main([str(tmp_path / "runs"), "--out", str(tmp_path / "f.png"), "--steps", "10000", "--details", "--paper",
          "--reference", str(tmp_path / "ref.csv")])  # fmt: skip
    md = (tmp_path / "f.md").read_text()
    assert md.count("| ant | zero action |") == 3
    with pytest.raises(SystemExit) as exc:
        main([str(tmp_path / "runs"), "--out", str(tmp_path / "g.png"), "--reference", str(tmp_path / "no.csv")])
    assert exc.value.code == 2 and "no.csv" in capsys.readouterr().err
