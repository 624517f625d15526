"""The report's plots as data (``evolve.study.figures.plot_specs``), not pixels: every curve the
paper gives a value for has its dashed paper line, with one legend entry each, and generations
are ticked at whole numbers."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from evolve.config import load_experiment
from evolve.study import figures
from evolve.study.paper import PAPER_FIGURES, paper_value
from evolve.study.plots import Panel, Series, axis_ticks, nice_ticks
from evolve.study.runs import RunRecord

EXPERIMENTS = ("prelim-plain", "A1", "A2", "A3", "A4", "A5", "B-fixed", "B-evader", "C-unscaled", "C-scaled")
COLUMNS = ("fitness_mean", "fitness_max", "success_pct", "hit_pct", "approach_pct")
GENERATIONS = 3  # a smoke budget's


def _runs() -> dict[str, list[RunRecord]]:
    """Two finished runs of GENERATIONS rows each per experiment, with made-up rising curves."""
    out = {}
    for exp in EXPERIMENTS:
        cfg = load_experiment(exp)
        recs = []
        for seed in range(2):
            rows = [{c: float(10 * g + seed + k) for k, c in enumerate(COLUMNS)} for g in range(GENERATIONS)]
            recs.append(RunRecord(exp, seed, Path(f"/nonexistent/{exp}/s{seed}"), cfg, rows, True))
        out[exp] = recs
    return out


@pytest.fixture(scope="module")
def specs() -> dict[str, tuple[list[Panel], str | None]]:
    return {name: (panels, title) for name, panels, title in figures.plot_specs(_runs())}


def _paper_lines(panel: Panel) -> dict[str, float]:
    lines = {}
    for s in panel.series:
        if s.dashed:
            assert np.all(np.asarray(s.y) == s.y[0]), s.label
            lines[s.label] = float(s.y[0])
    return lines


def test_one_legend_entry_per_line(specs) -> None:
    for name, (panels, _) in specs.items():
        for p in panels:
            labels = [s.label for s in p.series]
            assert len(labels) == len(set(labels)), (name, p.title, labels)


def test_b_fixed_has_its_papers_success_hit_and_fitness(specs) -> None:
    fitness, pct = specs["B-fixed.png"][0]
    assert _paper_lines(fitness) == {
        "paper average": paper_value("B-fixed", "fitness_mean"),
        "paper max": paper_value("B-fixed", "fitness_max"),
    }
    assert _paper_lines(pct) == {"paper captured": 71.82, "paper hit": 90.0}  # the paper states no approach %
    colours = {s.label: s.color for s in pct.series}
    assert colours["paper hit"] == colours["hit"] and colours["paper captured"] == colours["captured"]


def test_every_experiment_plot_draws_the_papers_values(specs) -> None:
    for exp in EXPERIMENTS:
        panels = specs[f"{exp}.png"][0]
        drawn = {label: v for p in panels for label, v in _paper_lines(p).items()}
        for f in PAPER_FIGURES:
            if f.experiment != exp or f.paper is None or f.column not in COLUMNS:
                continue
            assert paper_value(exp, f.column) in drawn.values(), (exp, f.metric)


@pytest.mark.parametrize(
    "name, members",
    [
        ("fig3-A.png", {"A1 (/2)": "A1", "A2 (/3)": "A2", "A3 (/4)": "A3", "A4 (/5)": "A4", "A5 (/6)": "A5"}),
        ("fig5-B.png", {"fixed": "B-fixed", "evader": "B-evader"}),
        ("fig6-table2.png", {"B fixed": "B-fixed", "C unscaled": "C-unscaled", "C sigma-scaled": "C-scaled"}),
    ],
)
def test_the_group_figures_draw_the_papers_values(specs, name: str, members: dict[str, str]) -> None:
    columns = {
        "average fitness": "fitness_mean",
        "max fitness": "fitness_max",
        "success % (population mean)": "success_pct",
        "captured %": "success_pct",
        "hit %": "hit_pct",
        "approached %": "approach_pct",
    }
    panels, _ = specs[name]
    n_lines = 0
    for p in panels:
        col = columns[p.title]
        want = {
            f"{label} paper": paper_value(exp, col)
            for label, exp in members.items()
            if paper_value(exp, col) is not None
        }
        assert _paper_lines(p) == want, (name, p.title)
        n_lines += len(want)
    assert n_lines >= len(members)


def test_generations_are_ticked_at_whole_numbers(specs) -> None:
    for name, (panels, _) in specs.items():
        for p in panels:
            assert p.integer_x, (name, p.title)
            xt, _ = axis_ticks(p)
            assert xt == [float(int(t)) for t in xt] and len(set(xt)) == len(xt), (name, p.title, xt)
            assert xt[0] <= 0 and xt[-1] >= GENERATIONS - 1


def test_nice_ticks() -> None:
    assert nice_ticks(0, 2) == [0.0, 0.5, 1.0, 1.5, 2.0]  # a quantity: halves are fine
    assert nice_ticks(0, 2, integer=True) == [0.0, 1.0, 2.0]
    assert nice_ticks(0, 0, integer=True) == [0.0, 1.0]
    assert nice_ticks(0, 12, integer=True) == [0.0, 2.0, 4.0, 6.0, 8.0, 10.0, 12.0]
    assert nice_ticks(0, 150, integer=True) == [0.0, 25.0, 50.0, 75.0, 100.0, 125.0, 150.0]
    panel = Panel("t", "generation", "y", [Series("s", np.arange(3.0), np.arange(3.0))], integer_x=True)
    assert axis_ticks(panel)[0] == [0.0, 1.0, 2.0]


def test_make_plots_writes_every_spec(tmp_path: Path) -> None:
    runs = {exp: recs for exp, recs in _runs().items() if exp in ("A1", "B-fixed")}
    paths = figures.make_plots(tmp_path, runs)
    assert [p.name for p in paths] == [name for name, _, _ in figures.plot_specs(runs)]
    assert all(p.stat().st_size > 1000 for p in paths)
