"""The results pages check themselves (issue 36 item 1): every generated table and every quoted
number in README.md, docs/ and benchmarks/ equals what the committed CSVs give now."""

import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))

import check_results  # noqa: E402

ANT = "benchmarks/results/ant_200k/runs"


CHECKED = [f for f in check_results.markdown_files() if "<!-- generated:" in f.read_text() or "<!--q " in f.read_text()]


def test_the_pages_that_quote_data_are_all_checked():
    names = {str(f.relative_to(ROOT)) for f in CHECKED}
    assert {"README.md", "benchmarks/results/stats.md", "benchmarks/results/ant_200k/README.md"} <= names


@pytest.mark.parametrize("path", CHECKED, ids=[str(f.relative_to(ROOT)) for f in CHECKED])
def test_every_committed_table_and_quoted_number_matches_the_csvs(path):
    diffs = check_results.check([path])  # one page per test: pytest-xdist spreads them over the cores
    assert not diffs, "\n".join(map(str, diffs)) + "\nrun `make check-results` (or its --write) and review the diff"


@pytest.fixture
def page(tmp_path):
    def write(text: str, name: str = "page.md") -> Path:
        path = tmp_path / name
        path.write_text(text)
        return path

    return write


def test_a_quoted_number_is_checked_at_its_precision_with_aliases(page):
    text = (
        f"<!-- q-runs: SORS={ANT}/ant_sors_seed* SAC={ANT}/ant_sac_seed* -->\n"
        "SORS 964<!--q mean SORS 200000--> +- 260.8<!--q std SORS 200000-->, "
        "1325 / 849 / 718<!--q seeds SORS 200000-->, 23.6x<!--q ratio SORS SAC 200000-->, "
        "episodes of 840 / 578 / 448<!--q seeds SORS eval/episode_length 200000--> steps\n"
    )
    assert check_results.check([page(text)]) == []
    wrong = text.replace("964<!--q", "965<!--q").replace("578 /", "577 /")
    path = page(wrong)
    found = [d.what for d in check_results.check([path])]
    assert found == ["quotes 965, the CSVs give 964", "quotes 840 / 577 / 448, the CSVs give 840 / 578 / 448"]
    check_results.check([path], write=True)
    assert path.read_text() == text  # --write puts the CSVs' values back


def test_a_quote_at_a_step_that_was_not_evaluated_names_the_nearest_steps(page):
    path = page("1796<!--q mean benchmarks/results/hopper_100k/runs/hopper_sors_seed* 25000-->\n")
    (diff,) = check_results.check([path])
    assert "no row at step 25000; nearest: [20000, 30000]" in diff.what


def test_a_stale_generated_block_is_found_and_regenerated(page, tmp_path):
    command = f"python -m torchrl_sors.plot {ANT} --steps 200000"
    fresh, _ = check_results.run_command(command, tmp_path)
    assert "963.8" in fresh  # the SORS mean at 200k
    text = f"before\n<!-- generated: {command} -->\n{fresh.strip()}\n<!-- end generated -->\nafter\n"
    assert check_results.check([page(text)]) == []
    path = page(text.replace("963.8", "999.9"))
    (diff,) = check_results.check([path])
    assert "block differs" in diff.what and diff.line == 2
    check_results.check([path], write=True)
    assert path.read_text() == text


def test_the_checker_refuses_commands_it_does_not_run(tmp_path):
    with pytest.raises(ValueError, match="unsupported command"):
        check_results.run_command("rm -rf /", tmp_path)


def test_a_command_that_exits_is_a_difference_and_the_check_goes_on(page):
    command = "python -m torchrl_sors.plot benchmarks/results/ant_200k/runs --steps 12345"  # no eval at 12345
    bad = f"<!-- generated: {command} -->\nx\n<!-- end generated -->\n"
    good = "964<!--q mean benchmarks/results/ant_200k/runs/ant_sors_seed* 200000-->\n"
    found = check_results.check([page(bad, "bad.md"), page(good.replace("964", "1"), "good.md")])
    assert [d.path.name for d in found] == ["bad.md", "good.md"]
    assert "exited with 2" in found[0].what
