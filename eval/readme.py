"""The README's tables come from the results files: ``python -m eval.readme`` rewrites every generated block.

A block is the text between ``<!-- generated:NAME -->`` and ``<!-- /generated:NAME -->`` in README.md; NAME is one
of :data:`BLOCKS`, each a function of the results files (``results/``). ``python -m eval.readme --check`` exits with
status 1 (and says which block) when the README and the results disagree; the test suite runs that check.
"""

from __future__ import annotations

import argparse
import re
import sys
from collections.abc import Callable
from pathlib import Path

from eval.solve_ocp import MESH_SECTION
from eval.training_report import STAGES_HEADING
from uturn_env.files import write_atomic

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
RESULTS = ROOT / "results"


def _missing(path: Path) -> str:
    return f"(no results yet: `results/{path.name}` is made by the command above)"


def _section(path: Path, heading: str | None = None, tables: int = 1) -> str:
    """From the first table of ``path`` (after the line ``heading`` if given): ``tables`` tables and the text
    between and after them, up to the next table or heading; a placeholder when the file is missing."""
    if not path.exists():
        return _missing(path)
    lines = path.read_text().splitlines()
    if heading is not None:
        lines = lines[lines.index(heading) + 1:]
    start = next(i for i, line in enumerate(lines) if line.startswith("|"))
    out: list[str] = []
    count, previous = 0, False
    for line in lines[start:]:
        if line.startswith("#"):
            break
        row = line.startswith("|")
        if row and not previous:
            count += 1
            if count > tables:
                break
        out.append(line)
        previous = row
    return "\n".join(out).strip()


#: Each generated block: the results file it comes from and the line after which its first table starts (None: the
#: file's first table).
SOURCES: dict[str, tuple[str, str | None]] = {
    "leaderboard": ("leaderboard.md", "## Summary"), "seeds": ("seeds.md", None), "training": ("training.md", None),
    "shipped": ("shipped.md", None), "shipped_stages": ("shipped.md", STAGES_HEADING),
    "bench_ocp": ("bench_ocp.md", None), "tracker": ("tracker.md", None),
    "time_loss": ("time_loss.md", None), "videos": ("videos/videos.md", None), "table4": ("table4.md", None),
    "reproduction": ("reproduction.md", None), "tradeoff": ("tradeoff.md", None),
    "adaptation": ("adaptation.md", None),
}


def _block(name: str) -> Callable[[Path], str]:
    file, heading = SOURCES[name]

    def block(results: Path = RESULTS) -> str:
        return _section(results / file, heading)
    return block


def _paragraph(path: Path, heading: str) -> str:
    """The text between the line ``heading`` of ``path`` and the first table or heading after it (a placeholder when
    the file is missing)."""
    if not path.exists():
        return _missing(path)
    lines = path.read_text().splitlines()
    out: list[str] = []
    for line in lines[lines.index(heading) + 1:]:
        if line.startswith(("|", "#")):
            break
        out.append(line)
    return "\n".join(out).strip()


BLOCKS: dict[str, Callable[[Path], str]] = {name: _block(name) for name in SOURCES}


def _text_report(name: str) -> Callable[[Path], str]:
    """A benchmark's plain-text report (results/<name>.txt) as it is."""

    def block(results: Path = RESULTS) -> str:
        path = results / f"{name}.txt"
        return f"```\n{path.read_text().strip()}\n```" if path.exists() else _missing(path)

    return block


BLOCKS["bench_env"] = _text_report("bench_env")  # python -m eval.bench_env
BLOCKS["bench_trig"] = _text_report("bench_trig")  # python -m eval.bench_env --trig


def _mesh(results: Path = RESULTS) -> str:
    """The mesh-convergence result of results/table4.md (``python -m eval.solve_ocp --mesh-check``): its sentences
    only."""
    return _paragraph(results / "table4.md", MESH_SECTION)


BLOCKS["mesh"] = _mesh


def _pattern(name: str) -> re.Pattern[str]:
    return re.compile(rf"(<!-- generated:{name} -->\n)(.*?)(<!-- /generated:{name} -->)", re.S)


def render(text: str, results: Path = RESULTS) -> str:
    """``text`` (the README) with every generated block rewritten from ``results``."""
    for name, make in BLOCKS.items():
        pattern = _pattern(name)
        if not pattern.search(text):
            raise ValueError(f"README has no generated block {name!r} (<!-- generated:{name} --> ... "
                             f"<!-- /generated:{name} -->)")
        body = make(results) + "\n"

        def replace(match: re.Match[str], body: str = body) -> str:
            return match.group(1) + body + match.group(3)

        text = pattern.sub(replace, text)
    return text


def stale_blocks(text: str, results: Path = RESULTS) -> list[str]:
    """Names of the blocks whose README text differs from what the results give."""
    fresh = render(text, results)

    def body(source: str, name: str) -> str:
        match = _pattern(name).search(source)
        return match.group(2) if match else ""

    return [name for name in BLOCKS if body(text, name) != body(fresh, name)]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m eval.readme", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--check", action="store_true", help="only check; exit 1 when a block is out of date")
    args = parser.parse_args(argv)
    text = README.read_text()
    if args.check:
        stale = stale_blocks(text)
        if stale:
            print(f"README blocks out of date with results/: {', '.join(stale)}; run python -m eval.readme",
                  file=sys.stderr)
            return 1
        print("README blocks match results/")
        return 0
    write_atomic(README, render(text))
    print(f"rewrote {', '.join(BLOCKS)} in {README}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
