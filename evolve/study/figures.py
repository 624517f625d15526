"""The report's PNG plots: our reading of the paper's figures, and one plot per experiment.

The spec gives the paper's figures' subjects, not their axes: ``fig3-A.png`` average and maximum
fitness per generation of A1-A5, ``fig5-B.png`` approach / hit / capture % per generation of B
fixed and evader, ``fig6-table2.png`` average fitness and capture % of B fixed and the two C
variants, and one ``<experiment>.png`` each (average and max fitness, success %, the paper's values
as dashed lines), all as means over finished runs with a band from the smallest to the largest run
(``readings.curves``), drawn by ``evolve.study.plots``.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

import numpy as np

from evolve.study.paper import PAPER_FIGURES
from evolve.study.plots import PALETTE, Panel, Series, save_figure
from evolve.study.readings import curves
from evolve.study.runs import RunRecord

PLOTS_DIR = "plots"


def make_plots(root: Path, runs: Mapping[str, list[RunRecord]]) -> list[Path]:
    """Write every plot under ``root/plots/``; returns their paths in the report's order."""
    out: list[Path] = []
    pdir = root / PLOTS_DIR

    def series(exp: str, col: str, label: str, color: tuple[int, int, int] | None = None,
               band: bool = True) -> Series | None:
        x, m, lo, hi = curves(runs.get(exp, []), col)
        if x.size == 0:
            return None
        return Series(label, x, m, color, lo if band else None, hi if band else None)

    def ref(value: float, x_end: float, label: str, color: tuple[int, int, int]) -> Series:
        return Series(label, np.array([0.0, max(1.0, x_end)]), np.array([value, value]), color, dashed=True)

    for exp, recs in runs.items():
        if not any(r.finished for r in recs):
            continue
        n = sum(r.finished for r in recs)
        fp = Panel(f"{exp}: fitness per generation (mean over {n} runs, band: min-max run)", "generation", "fitness")
        sp = Panel(f"{exp}: % of tests (population mean)", "generation", "%")
        for col, label, c in (("fitness_mean", "average", PALETTE[0]), ("fitness_max", "max", PALETTE[1])):
            s = series(exp, col, label, c)
            if s is not None:
                fp.series.append(s)
        cols = [("success_pct", "captured" if recs[0].cfg.world.cooperative else "success", PALETTE[2])]
        if recs[0].cfg.world.cooperative:
            cols += [("hit_pct", "hit", PALETTE[3]), ("approach_pct", "approached", PALETTE[4])]
        for col, label, c in cols:
            s = series(exp, col, label, c)
            if s is not None:
                sp.series.append(s)
        x_end = float(fp.series[0].x[-1]) if fp.series else 1.0
        for fig in PAPER_FIGURES:
            if fig.experiment == exp and fig.paper is not None:
                if fig.column == "fitness_mean":
                    fp.series.append(ref(fig.paper, x_end, "paper average", PALETTE[0]))
                elif fig.column == "fitness_max":
                    fp.series.append(ref(fig.paper, x_end, "paper max", PALETTE[1]))
                elif fig.column == "success_pct":
                    sp.series.append(ref(fig.paper, x_end, "paper success", PALETTE[2]))
        out.append(save_figure(pdir / f"{exp}.png", [fp, sp]))

    def group(name: str, title: str, panels_spec: list[tuple[str, str, str, list[tuple[str, str]]]]) -> None:
        panels = []
        for ptitle, ylabel, col, members in panels_spec:
            p = Panel(ptitle, "generation", ylabel)
            for i, (exp, label) in enumerate(members):
                s = series(exp, col, label, PALETTE[i % len(PALETTE)], band=False)
                if s is not None:
                    p.series.append(s)
            if p.series:
                panels.append(p)
        if panels:
            out.append(save_figure(pdir / name, panels, title=title))

    a = [(f"A{i}", f"A{i} (/{i + 1})") for i in range(1, 6)]
    group("fig3-A.png", "Analogue of Fig. 3: experiment A (evader speed = MAV speed / k), mean over runs",
          [("average fitness", "fitness", "fitness_mean", a), ("max fitness", "fitness", "fitness_max", a),
           ("success % (population mean)", "%", "success_pct", a)])
    bm = [("B-fixed", "fixed"), ("B-evader", "evader")]
    group("fig5-B.png", "Analogue of Fig. 5: experiment B, cooperative capture, mean over runs",
          [("approached %", "%", "approach_pct", bm), ("hit %", "%", "hit_pct", bm),
           ("captured %", "%", "success_pct", bm)])
    c = [("B-fixed", "B fixed"), ("C-unscaled", "C unscaled"), ("C-scaled", "C sigma-scaled")]
    group("fig6-table2.png", "Analogue of Fig. 6: B fixed vs the operators of C, mean over runs",
          [("average fitness", "fitness", "fitness_mean", c), ("max fitness", "fitness", "fitness_max", c),
           ("captured %", "%", "success_pct", c)])
    return out
