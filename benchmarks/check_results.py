"""Checks every committed table and every number that prose quotes against the committed CSVs.

Usage (from the repository root; ``make check-results``, and ``tests/test_check_results.py``)::

    python benchmarks/check_results.py            # exit 1, listing each difference
    python benchmarks/check_results.py --write    # regenerate them in place

It reads every markdown file under ``README.md``, ``docs/`` and ``benchmarks/`` and knows three
markers, all HTML comments (invisible where the markdown is rendered):

- A generated file: its first line is ``<!-- generated: COMMAND -->``. COMMAND is run again with its
  ``--out`` and ``--table`` paths sent to a temporary directory; the file it writes there must equal
  the committed one (the figure is not compared: PNG bytes differ across matplotlib builds).
- A generated block: ``<!-- generated: COMMAND -->``, then the block, then ``<!-- end generated -->``.
  The block must equal what COMMAND prints (less its ``wrote PATH`` lines; ``--out`` goes to a
  temporary file too).
- A quoted number: ``NUMBER<!--q QUERY-->``, the number written just before the marker, checked at
  the precision it is written with (``964`` against 963.8 passes, ``965`` does not). QUERY:

  ``STAT RUNS [METRIC] STEP``
      ``RUNS`` is a glob of run directories (relative to the repository root), ``METRIC`` a scalar
      CSV under ``logs/scalars/`` (default ``eval/true_return``), ``STEP`` an env step that every run
      logged (``last``: each run's last row). ``STAT``: ``mean``, ``std`` (population, ``ddof=0``),
      ``min``, ``max``, ``n``, ``seeds`` (the values in seed order, written ``a / b / c``), ``sum``.
  ``ratio RUNS_A RUNS_B [METRIC] STEP`` / ``ratios RUNS_A RUNS_B [METRIC] STEP``
      the ratio of the two groups' means, or seed by seed (``a / b / c``); ``diff RUNS_A RUNS_B ...``
      the difference of their means.
  ``reference ENV POLICY STAT [CSV]``
      a fixed policy's returns (default ``benchmarks/results/untrained_returns.csv``, written by
      ``benchmarks/untrained.py``): STAT over the per-seed mean returns (``zero_action``).

  A file may name its globs once, ``<!-- q-runs: SORS=benchmarks/results/ant_200k/runs/ant_sors_seed* -->``
  (several ``NAME=GLOB`` separated by spaces), and then write ``<!--q mean SORS 200000-->``.

COMMAND may be ``python -m torchrl_sors.plot ...``, ``python -m torchrl_sors.stats ...`` or
``python benchmarks/SCRIPT.py ...``; it runs in this process, from the repository root.
"""

from __future__ import annotations

import argparse
import contextlib
import glob
import io
import os
import re
import runpy
import shlex
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
GENERATED = re.compile(r"<!-- generated: (.+?) -->\n")
END = "<!-- end generated -->"
NUMBER = r"-?\d[\d,]*(?:\.\d+)?"
ALIASES = re.compile(r"<!-- q-runs: (.+?) -->")
QUOTE = re.compile(rf"(?P<value>{NUMBER}(?: / {NUMBER})*)(?P<x>x?)<!--q (?P<query>[^>]+?)-->")


@dataclass
class Difference:
    path: Path
    line: int
    what: str

    def __str__(self) -> str:
        path = self.path.relative_to(ROOT) if self.path.is_relative_to(ROOT) else self.path
        return f"{path}:{self.line}: {self.what}"


def markdown_files(root: Path = ROOT) -> list[Path]:
    files = [root / "README.md", *sorted((root / "docs").rglob("*.md")), *sorted((root / "benchmarks").rglob("*.md"))]
    return [f for f in files if f.is_file() and "checkpoints" not in f.parts]


# ---- commands -------------------------------------------------------------------------------------
def run_command(command: str, tmp: Path) -> tuple[str, dict[str, Path]]:
    """Runs COMMAND here (``--out``/``--table`` sent to ``tmp``); its stdout and the files it wrote."""
    args = shlex.split(command)
    written: dict[str, Path] = {}
    for flag in ("--out", "--table"):
        if flag in args:
            i = args.index(flag) + 1
            written[flag] = tmp / f"{flag[2:]}{Path(args[i]).suffix}"
            args[i] = str(written[flag])
    if "torchrl_sors.plot" in args[:3] and "--out" not in args:
        written["--out"] = tmp / "out.png"
        args += ["--out", str(written["--out"])]
    if args[:3] in (["python", "-m", "torchrl_sors.plot"], ["python", "-m", "torchrl_sors.stats"]):
        module = __import__(args[2], fromlist=["main"])
        target, argv = (lambda: module.main(args[3:])), args[3:]
    elif args[:1] == ["python"] and len(args) > 1 and args[1].startswith("benchmarks/"):
        script = ROOT / args[1]
        target, argv = (lambda: runpy.run_path(str(script), run_name="__main__")), args[2:]
    else:
        raise ValueError(f"unsupported command {command!r}: expected python -m torchrl_sors.plot|stats or a benchmark")
    out = io.StringIO()
    old_argv, old_cwd = sys.argv, Path.cwd()
    sys.argv = [args[1] if args[1] != "-m" else args[2], *argv]
    try:
        os.chdir(ROOT)
        with contextlib.redirect_stdout(out), _quiet_warnings():
            try:
                target()
            except SystemExit as exit:  # a script's sys.exit(main()), an argparse error
                if exit.code not in (None, 0):
                    raise ValueError(f"`{command}` exited with {exit.code}") from None
    finally:
        sys.argv = old_argv
        os.chdir(old_cwd)
    printed = "".join(line for line in out.getvalue().splitlines(True) if not line.startswith("wrote "))
    return printed, written  # less the "wrote PATH" lines, which name the temporary files


@contextlib.contextmanager
def _quiet_warnings():
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        yield


# ---- quoted numbers -------------------------------------------------------------------------------
def _runs(pattern: str) -> list[Path]:
    dirs = sorted(Path(p) for p in glob.glob(str(ROOT / pattern)) if (Path(p) / "config.yaml").is_file())
    if not dirs:
        raise ValueError(f"no run directory matches {pattern!r}")
    return sorted(dirs, key=_seed)


def _seed(run: Path) -> int:
    from omegaconf import OmegaConf

    return int(OmegaConf.load(run / "config.yaml").seed)


def _scalar(run: Path, metric: str, step: str) -> float:
    path = run / "logs" / "scalars" / f"{metric}.csv"
    values = {}
    for line in path.read_text().splitlines():
        if line.strip():
            s, v = line.split(",")
            values[int(float(s))] = float(v)  # a step logged twice (a resumed run) keeps its last value
    if step == "last":
        return values[max(values)]
    if int(step) not in values:
        near = sorted(values, key=lambda s: abs(s - int(step)))[:2]
        raise ValueError(f"{path.relative_to(ROOT)} has no row at step {step}; nearest: {sorted(near)}")
    return values[int(step)]


def _reference(env: str, policy: str, path: str) -> np.ndarray:
    """Each seed's mean return of ``policy`` on ``env`` in a ``benchmarks/untrained.py`` CSV, in seed order."""
    import csv

    seeds: dict[int, list[float]] = {}
    with (ROOT / path).open(newline="") as f:
        for row in csv.DictReader(f):
            if (row["env"], row["policy"]) == (env, policy):
                seeds.setdefault(int(row["seed"]), []).append(float(row["return"]))
    if not seeds:
        raise ValueError(f"{path} has no rows of env={env} policy={policy}")
    return np.array([np.mean(seeds[s]) for s in sorted(seeds)])


def evaluate(query: str) -> list[float]:
    """The value(s) a ``<!--q QUERY-->`` marker names."""
    words = query.split()
    stat, rest = words[0], words[1:]
    if stat in ("ratio", "ratios", "diff"):
        a, b, *rest = rest
        metric, step = rest if len(rest) == 2 else ["eval/true_return", *rest]
        va = np.array([_scalar(r, metric, step) for r in _runs(a)])
        vb = np.array([_scalar(r, metric, step) for r in _runs(b)])
        if stat == "ratio":
            return [va.mean() / vb.mean()]
        if stat == "diff":
            return [va.mean() - vb.mean()]
        if len(va) != len(vb):
            raise ValueError(f"ratios of {len(va)} and {len(vb)} runs")
        return list(va / vb)
    if stat == "reference":  # a fixed policy's returns (benchmarks/untrained.py): per-seed means
        env, policy, stat, *path = rest
        values = _reference(env, policy, path[0] if path else "benchmarks/results/untrained_returns.csv")
    else:
        pattern, *rest = rest
        metric, step = rest if len(rest) == 2 else ["eval/true_return", *rest]
        values = np.array([_scalar(r, metric, step) for r in _runs(pattern)])
    stats = {
        "mean": lambda v: [v.mean()],
        "std": lambda v: [v.std()],
        "min": lambda v: [v.min()],
        "max": lambda v: [v.max()],
        "sum": lambda v: [v.sum()],
        "n": lambda v: [float(len(v))],
        "seeds": list,
    }
    if stat not in stats:
        known = ", ".join([*stats, "ratio", "ratios", "diff", "reference"])
        raise ValueError(f"unknown statistic {stat!r}; expected one of {known}")
    return stats[stat](values)


def _decimals(text: str) -> int:
    return len(text.split(".")[1]) if "." in text else 0


def _format(value: float, like: str) -> str:
    """``value`` written as ``like`` is: its decimals, and thousands separators where it has them."""
    text = f"{value:,.{_decimals(like)}f}" if "," in like else f"{value:.{_decimals(like)}f}"
    return text[1:] if text.startswith("-") and float(text.replace(",", "")) == 0 else text  # no "-0.0"


def check_quotes(path: Path, text: str, write: bool) -> tuple[str, list[Difference]]:
    diffs = []
    aliases = dict(pair.split("=", 1) for m in ALIASES.finditer(text) for pair in m.group(1).split())

    def replace(m: re.Match) -> str:
        line = text.count("\n", 0, m.start()) + 1
        quoted = m.group("value").split(" / ")
        try:
            values = evaluate(" ".join(aliases.get(w, w) for w in m.group("query").split()))
        except (ValueError, OSError, KeyError) as err:
            diffs.append(Difference(path, line, f"<!--q {m.group('query')}-->: {err}"))
            return m.group(0)
        if len(values) != len(quoted):
            fresh = [_format(v, quoted[0]) for v in values]
        else:
            fresh = [_format(v, q) for v, q in zip(values, quoted)]
        if fresh != quoted:
            diffs.append(Difference(path, line, f"quotes {' / '.join(quoted)}, the CSVs give {' / '.join(fresh)}"))
        return f"{' / '.join(fresh)}{m.group('x')}<!--q {m.group('query')}-->"

    new = QUOTE.sub(replace, text)
    return (new if write else text), diffs


# ---- generated files and blocks -----------------------------------------------------------------------
def check_generated(path: Path, text: str, write: bool, tmp: Path) -> tuple[str, list[Difference]]:
    diffs = []
    first = GENERATED.match(text)
    if first:  # the whole file
        try:
            out, written = run_command(first.group(1), tmp)
        except ValueError as err:
            return text, [Difference(path, 1, str(err))]
        made = written.get("--table") or written.get("--out")
        fresh = made.read_text() if made is not None and made.suffix == ".md" else out
        fresh = first.group(0) + (GENERATED.sub("", fresh, count=1) if GENERATED.match(fresh) else fresh)
        if fresh != text:
            diffs.append(Difference(path, 1, f"differs from what `{first.group(1)}` writes now"))
        return (fresh if write else text), diffs
    pieces, pos = [], 0
    for m in GENERATED.finditer(text):
        end = text.find(END, m.end())
        if end < 0:
            diffs.append(Difference(path, text.count("\n", 0, m.start()) + 1, "generated block without its end"))
            break
        try:
            out, _ = run_command(m.group(1), tmp)
        except ValueError as err:
            diffs.append(Difference(path, text.count("\n", 0, m.start()) + 1, str(err)))
            out = text[m.end() : end]
        fresh = out.strip("\n") + "\n"
        if text[m.end() : end] != fresh:
            line = text.count("\n", 0, m.start()) + 1
            diffs.append(Difference(path, line, f"block differs from what `{m.group(1)}` prints now"))
        pieces += [text[pos : m.end()], fresh]
        pos = end
    pieces.append(text[pos:])
    return ("".join(pieces) if write else text), diffs


def check(files=None, *, write: bool = False) -> list[Difference]:
    """Every difference between the committed markdown and what the committed CSVs give now."""
    diffs = []
    with tempfile.TemporaryDirectory() as tmp:
        for path in files or markdown_files():
            text = path.read_text()
            if "<!-- generated:" not in text and "<!--q " not in text:
                continue
            new, found = check_generated(path, text, write, Path(tmp))
            new, quoted = check_quotes(path, new, write)
            diffs += found + quoted
            if write and new != text:
                path.write_text(new)
    return diffs


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=(__doc__ or "").split("\n")[0])
    parser.add_argument("--write", action="store_true", help="regenerate the tables and quoted numbers in place")
    parser.add_argument("files", nargs="*", type=Path, help="markdown files (default: all)")
    args = parser.parse_args(argv)
    files = [f.resolve() for f in args.files] or None
    diffs = check(files, write=args.write)
    for diff in diffs:
        print(diff)
    if args.write:
        print(f"{len(diffs)} place(s) regenerated")
        return 0
    print(f"{len(diffs)} difference(s)" if diffs else "every generated table and quoted number matches the CSVs")
    return 1 if diffs else 0


if __name__ == "__main__":
    sys.exit(main())
