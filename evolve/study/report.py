"""The reproduction report: every figure of the paper beside ours, built from run directories.

``build_report(root)`` reads every run directory under ``root`` (= ``results/<budget>``, laid out
``<experiment>/s<seed>/`` by ``evolve.study.sweep``; ``runs.collect_runs``), compares them with the
paper (``comparison``), draws the plots (``figures``) and writes ``root/REPRODUCTION.md``
(``render``) and PNGs under ``root/plots/``. Nothing in the report is typed in except the paper's
own values (``paper.PAPER_FIGURES``) and the prose templates (``notes/*.toml``), whose figures are
all filled from the runs or the model's constants; every number of ours is computed from the
files, by the same code for a smoke sweep in the tests and for the real one. ``write_index``
writes ``OUT/REPRODUCTION.md``, one line per budget.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

from evolve import run_dir as rd
from evolve.study.comparison import ComparisonRow, comparison_rows
from evolve.study.figures import make_plots
from evolve.study.paper import paper_budget
from evolve.study.render import render_markdown
from evolve.study.runs import RunRecord, collect_runs
from evolve.study.summary import DEFAULT_FRESH_EPISODES
from evolve.study.templates import say
from maps.files import atomic_write_text

REPORT_FILE = "REPRODUCTION.md"


@dataclass
class Report:
    """What ``build_report`` wrote, and what it was built from."""

    root: Path
    path: Path
    runs: dict[str, list[RunRecord]]
    rows: list[ComparisonRow]
    plots: list[Path]
    markdown: str


def build_report(
    root: str | Path,
    *,
    budget: str | None = None,
    fresh_episodes: int = DEFAULT_FRESH_EPISODES,
    flights: Mapping[str, Path] | None = None,
    plots: bool = True,
    experiments: Sequence[str] | None = None,
) -> Report:
    """Collect the runs under ``root`` (= results/<budget>), write the PNG plots and
    ``root/REPRODUCTION.md``; returns what it wrote."""
    root = Path(root)
    budget = budget or root.name
    runs = collect_runs(root, fresh_episodes=fresh_episodes, experiments=experiments)
    rows = comparison_rows(runs)
    pngs = make_plots(root, runs) if plots else []
    md = render_markdown(root, budget, runs, rows, pngs, flights, fresh_episodes)
    path = root / REPORT_FILE
    root.mkdir(parents=True, exist_ok=True)
    atomic_write_text(path, md)
    return Report(root, path, runs, rows, pngs, md)


def write_index(out: str | Path) -> Path:
    """``OUT/REPRODUCTION.md``: one line per budget directory under ``out`` that has a report
    (``OUT/<budget>/REPRODUCTION.md``), with its finished runs per experiment. Generated like
    the reports; the ``paper`` budget is the reproduction, the others are reduced budgets."""
    out = Path(out)
    pops, _, runs = paper_budget()
    lines = [
        "# Reproduction of the paper — index",
        "",
        say("index.intro", populations=" or ".join(map(str, pops)), runs=" or ".join(map(str, runs))),
        "",
        "| budget | report | finished runs per experiment |",
        "|---|---|---|",
    ]
    order = {b: i for i, b in enumerate(("paper", "short", "smoke"))}
    budgets = (
        sorted(
            (d for d in out.iterdir() if (d / REPORT_FILE).is_file()),
            key=lambda d: (order.get(d.name, len(order)), d.name),
        )
        if out.is_dir()
        else []
    )
    for d in budgets:
        counts = []
        for exp_dir in sorted(p for p in d.iterdir() if p.is_dir()):
            n = sum(1 for r in exp_dir.glob("s*") if rd.is_finished(r) and (r / rd.BEST_FILE).is_file())
            if n:
                counts.append(f"{exp_dir.name} {n}")
        lines.append(
            f"| {d.name} | [{d.name}/{REPORT_FILE}]({d.name}/{REPORT_FILE}) | "
            f"{', '.join(counts) or 'none yet'} |"
        )
    path = out / REPORT_FILE
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(path, "\n".join(lines) + "\n")
    return path
