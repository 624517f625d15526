"""Readings of Table I's distance columns: each reading of ``measures.DISTANCE_READINGS`` beside the paper.

The paper does not define its "Av." and "Min. dist from target"; every reading is measured on the
best teams' fresh placements (summary.json ``fresh.distance_readings``), and the section says which
lies nearest the paper's column on average, with the paper's own figures beside ours.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from evolve.study.fmt import span, span_g
from evolve.study.measures import DISTANCE_READINGS
from evolve.study.paper import PAPER_FIGURES, TABLE_I
from evolve.study.runs import RunRecord
from evolve.study.sections.notes import note_values
from evolve.study.sections.titles import DISTANCE_TITLE
from evolve.study.stats import CONFIDENCE_PCT, Estimate, num
from evolve.study.templates import say


def _paper_span(column: str) -> str:
    return span_g(f.paper for f in PAPER_FIGURES if f.group == TABLE_I and f.column == column)


def _hint(column: str, ours: dict[str, list[float]]) -> str:
    """What the paper's own figures and ours say of the column's reading."""
    if column == "tag_distance_mean_m":
        keys = [k for k, _ in DISTANCE_READINGS[column]]
        return say(
            "distance.hint_mean",
            paper_mean=_paper_span("tag_distance_mean_m"),
            paper_min=_paper_span("tag_distance_min_m"),
            paper_success=_paper_span("success_pct"),
            alpha_reading=keys.index("alpha_all_tests_m") + 1,
            **note_values(),
        )
    keys = [k for k, _ in DISTANCE_READINGS[column]]
    return say(
        "distance.hint_min",
        paper_min=_paper_span(column),
        single=span(ours["closest_tag_min_m"]) if ours["closest_tag_min_m"] else "–",
        single_reading=keys.index("closest_tag_min_m") + 1,
        team=span(ours["team_min_closest_tag_m"]) if ours["team_min_closest_tag_m"] else "–",
        team_reading=keys.index("team_min_closest_tag_m") + 1,
        **note_values(),
    )


def distance_lines(runs: Mapping[str, list[RunRecord]]) -> list[str]:
    """Table I's distance columns under each reading, from the best teams on fresh placements,
    beside the paper's value; which reading lies nearest."""
    out: list[str] = []
    for column, readings in DISTANCE_READINGS.items():
        figs = [f for f in PAPER_FIGURES if f.column == column and f.paper is not None]
        rows, gaps = [], {k: [] for k, _ in readings}
        ours: dict[str, list[float]] = {k: [] for k, _ in readings}  # per experiment, the mean over runs
        for fig in figs:
            done = [r for r in runs.get(fig.experiment, []) if r.finished and r.summary]
            if not done:
                continue
            cells = []
            for key, _ in readings:
                est = Estimate.of(
                    [num(r.summary["fresh"].get("distance_readings", {}).get(key)) for r in done]
                )
                cells.append(est.text())
                if est.n:
                    gaps[key].append(abs(est.mean - fig.paper))
                    ours[key].append(est.mean)
            rows.append(f"| {fig.experiment} | {fig.paper_text} | " + " | ".join(cells) + f" | {len(done)} |")
        if not rows:
            continue
        metric = figs[0].metric.removesuffix(" (m)")
        out += [
            f'### "{metric}"',
            "",
            *(f"{i + 1}. {label}" for i, (_, label) in enumerate(readings)),
            "",
            "| Sim | paper | " + " | ".join(str(i + 1) for i in range(len(readings))) + " | n |",
            "|---|---|" + "---|" * len(readings) + "---|",
            *rows,
            "",
        ]
        mean_gap = {k: float(np.mean(v)) for k, v in gaps.items() if v}
        if mean_gap:
            keys = [k for k, _ in readings]
            near = min(mean_gap, key=mean_gap.get)
            others = ", ".join(f"{keys.index(k) + 1}: {g:.2f} m" for k, g in mean_gap.items() if k != near)
            out += [
                say("distance.nearest", reading=keys.index(near) + 1, gap=mean_gap[near], others=others)
                + " "
                + _hint(column, ours),
                "",
            ]
    if not out:
        return []
    return [f"## {DISTANCE_TITLE}", "", say("distance.intro", confidence=CONFIDENCE_PCT), "", *out]
