"""The report's PNG plots: our reading of the paper's figures, and one plot per experiment.

The spec gives the paper's figures' subjects, not their axes: ``fig3-A.png`` average and maximum
fitness per generation of A1-A5, ``fig5-B.png`` approach / hit / capture % per generation of B
fixed and evader, ``fig6-table2.png`` average fitness and capture % of B fixed and the two C
variants, and one ``<experiment>.png`` each (average and max fitness, success %), all as means over
finished runs with a band from the smallest to the largest run (``readings.curves``), drawn by
``evolve.study.plots``. Wherever the paper gives a value for a curve (``paper.paper_value``: the
column's figure of that experiment) it is drawn as a dashed line in the curve's colour, with one
legend entry of its own; generations are ticked at whole numbers.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

import numpy as np

from evolve.study.paper import paper_value
from evolve.study.plots import PALETTE, Panel, Series, save_figure
from evolve.study.readings import curves
from evolve.study.runs import RunRecord

PLOTS_DIR = "plots"


def make_plots(root: Path, runs: Mapping[str, list[RunRecord]]) -> list[Path]:
    """Write every plot under ``root/plots/``; returns their paths in the report's order."""
    pdir = root / PLOTS_DIR
    return [save_figure(pdir / name, panels, title=title) for name, panels, title in plot_specs(runs)]


def plot_specs(runs: Mapping[str, list[RunRecord]]) -> list[tuple[str, list[Panel], str | None]]:
    """(file name, panels, title) of every plot, in the report's order: what ``make_plots`` draws."""
    out: list[tuple[str, list[Panel], str | None]] = []

    def series(
        exp: str, col: str, label: str, color: tuple[int, int, int] | None = None, band: bool = True
    ) -> Series | None:
        x, m, lo, hi = curves(runs.get(exp, []), col)
        if x.size == 0:
            return None
        return Series(label, x, m, color, lo if band else None, hi if band else None)

    def with_paper(panel: Panel, drawn: list[tuple[str, str, Series]], label: str) -> None:
        """Add, after the panel's curves, one dashed line per curve the paper gives a value for:
        ``drawn`` holds (experiment, column, its curve); the line is labelled ``label`` formatted
        with the curve's label."""
        x_end = max((float(s.x[-1]) for _, _, s in drawn), default=1.0)
        for exp, col, s in drawn:
            value = paper_value(exp, col)
            if value is not None:
                panel.series.append(
                    Series(
                        label.format(s.label),
                        np.array([0.0, max(1.0, x_end)]),
                        np.array([value, value]),
                        s.color,
                        dashed=True,
                    )
                )

    for exp, recs in runs.items():
        if not any(r.finished for r in recs):
            continue
        n = sum(r.finished for r in recs)
        fp = Panel(
            f"{exp}: fitness per generation (mean over {n} runs, band: min-max run)",
            "generation",
            "fitness",
            integer_x=True,
        )
        sp = Panel(f"{exp}: % of tests (population mean)", "generation", "%", integer_x=True)
        for panel, cols in (
            (fp, [("fitness_mean", "average", PALETTE[0]), ("fitness_max", "max", PALETTE[1])]),
            (
                sp,
                [("success_pct", "captured" if recs[0].cfg.world.cooperative else "success", PALETTE[2])]
                + (
                    [("hit_pct", "hit", PALETTE[3]), ("approach_pct", "approached", PALETTE[4])]
                    if recs[0].cfg.world.cooperative
                    else []
                ),
            ),
        ):
            drawn = []
            for col, label, c in cols:
                s = series(exp, col, label, c)
                if s is not None:
                    panel.series.append(s)
                    drawn.append((exp, col, s))
            with_paper(panel, drawn, "paper {}")
        out.append((f"{exp}.png", [fp, sp], None))

    def group(name: str, title: str, panels_spec: list[tuple[str, str, str, list[tuple[str, str]]]]) -> None:
        panels = []
        for ptitle, ylabel, col, members in panels_spec:
            p = Panel(ptitle, "generation", ylabel, integer_x=True)
            drawn = []
            for i, (exp, label) in enumerate(members):
                s = series(exp, col, label, PALETTE[i % len(PALETTE)], band=False)
                if s is not None:
                    p.series.append(s)
                    drawn.append((exp, col, s))
            with_paper(p, drawn, "{} paper")
            if p.series:
                panels.append(p)
        if panels:
            out.append((name, panels, title))

    a = [(f"A{i}", f"A{i} (/{i + 1})") for i in range(1, 6)]
    group(
        "fig3-A.png",
        "Analogue of Fig. 3: experiment A (evader speed = MAV speed / k), mean over runs; dashed: the paper",
        [
            ("average fitness", "fitness", "fitness_mean", a),
            ("max fitness", "fitness", "fitness_max", a),
            ("success % (population mean)", "%", "success_pct", a),
        ],
    )
    bm = [("B-fixed", "fixed"), ("B-evader", "evader")]
    group(
        "fig5-B.png",
        "Analogue of Fig. 5: experiment B, cooperative capture, mean over runs; dashed: the paper",
        [
            ("approached %", "%", "approach_pct", bm),
            ("hit %", "%", "hit_pct", bm),
            ("captured %", "%", "success_pct", bm),
        ],
    )
    c = [("B-fixed", "B fixed"), ("C-unscaled", "C unscaled"), ("C-scaled", "C sigma-scaled")]
    group(
        "fig6-table2.png",
        "Analogue of Fig. 6: B fixed vs the operators of C, mean over runs; dashed: the paper",
        [
            ("average fitness", "fitness", "fitness_mean", c),
            ("max fitness", "fitness", "fitness_max", c),
            ("captured %", "%", "success_pct", c),
        ],
    )
    return out
