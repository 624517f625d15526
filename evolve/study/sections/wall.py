""" "The evader at the wall": the best teams against evaders free to reach walls and kept clear of them.

From summary.json (``fresh.success_pct_by_target``, ``success_pct_by_target_clear``,
``failed_at_wall_pct_by_target``): each individual experiment's best teams against each evader of
``measures.EVADER_TARGETS`` as its world moves it and kept TARGET_CLEARANCE_M off walls, and where
the evader is in the tests they fail; then, computed from those figures and the runs' history,
what that costs the fixed-target teams, what the '-evader-clearance' variants gained (best teams
and populations, beside the paper), and which kind of variant moved experiment A's success most.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from evolve.study.fmt import listing
from evolve.study.measures import AT_WALL_M, EVADER_TARGETS, OTHER_TARGETS, SLOW_EVADER
from evolve.study.paper import (
    FIXED_TARGET_EXPERIMENT,
    PAPER_FIGURES,
    PLAIN_EXPERIMENT,
    TABLE_I,
    paper_evader_cost,
    paper_value,
)
from evolve.study.readings import last_value
from evolve.study.runs import RunRecord, finished, fresh_with
from evolve.study.sections.titles import WALL_TITLE
from evolve.study.templates import say
from evolve.study.variants import trained_against, variant_base

FIXED_BASE, PLAIN_BASE, SLOW = FIXED_TARGET_EXPERIMENT, PLAIN_EXPERIMENT, SLOW_EVADER
CLEARANCE = "-evader-clearance"


def _fixed_teams_line(by_exp: dict) -> str:
    from sitl.params import TARGET_CLEARANCE_M

    m = by_exp[FIXED_BASE]
    free, kept = m["success_pct_by_target"][SLOW], m["success_pct_by_target_clear"][SLOW]
    name, _, _, gap = paper_evader_cost(OTHER_TARGETS[SLOW])
    text = say(
        "wall.fixed_teams",
        base=FIXED_BASE,
        fail=100 - free,
        slow_div=OTHER_TARGETS[SLOW],
        at_wall=m["failed_at_wall_pct_by_target"][SLOW],
        at_wall_m=AT_WALL_M,
        clear_m=TARGET_CLEARANCE_M,
        kept_cost=m["fixed"] - kept,
        free_cost=m["fixed"] - free,
        paper_exp=name,
        paper_gap=gap,
    )
    if PLAIN_BASE in by_exp:
        p = by_exp[PLAIN_BASE]
        text += " " + say(
            "wall.fixed_teams_plain",
            plain=PLAIN_BASE,
            slow_div=OTHER_TARGETS[SLOW],
            cost=p["fixed"] - p["success_pct_by_target"][SLOW],
        )
    return text


def _pop_success(runs: Mapping[str, list[RunRecord]], exp: str) -> float | None:
    """Mean over finished runs of the last generation's success % (None without runs or values)."""
    vals = [last_value(r, "success_pct") for r in finished(runs.get(exp, []))]
    return float(np.mean(vals)) if vals and None not in vals else None


def _largest_shift_line(runs: Mapping[str, list[RunRecord]]) -> str | None:
    """Which kind of variant of experiment A ('-<suffix>') moved its populations' success most."""
    a = list(dict.fromkeys(f.experiment for f in PAPER_FIGURES if f.group == TABLE_I))
    shifts: dict[str, list[float]] = {}
    for v in sorted(runs):
        b = variant_base(v, a)
        if b is None:
            continue
        bs, vs = _pop_success(runs, b), _pop_success(runs, v)
        if bs is not None and vs is not None:
            shifts.setdefault(v.removeprefix(b), []).append(vs - bs)
    if len(shifts) < 2:
        return None
    # Compared at the digits the line prints: a difference that does not show is no difference.
    mean = {k: round(float(np.mean(v)), 1) for k, v in shifts.items()}
    top = max(mean, key=lambda k: abs(mean[k]))
    if sum(abs(m) == abs(mean[top]) for m in mean.values()) > 1:
        return say(
            "wall.shifts_alike",
            experiments=listing(a),
            shifts=", ".join(say("wall.shift", kind=k, shift=mean[k], n=len(shifts[k])) for k in mean),
        )
    others = ", ".join(say("wall.shift", kind=k, shift=mean[k], n=len(shifts[k])) for k in mean if k != top)
    return say(
        "wall.largest_shift",
        kind=top,
        shift=mean[top],
        n=len(shifts[top]),
        others=others,
        experiments=listing(a),
    )


def wall_lines(runs: Mapping[str, list[RunRecord]]) -> list[str]:
    """The sub-section's table and lines."""
    from sitl.params import TARGET_CLEARANCE_M

    rows, by_exp = [], {}
    for exp, cfg, fr in fresh_with(runs, "success_pct_by_target_clear"):
        mean = {}
        for key in ("success_pct_by_target", "success_pct_by_target_clear", "failed_at_wall_pct_by_target"):
            mean[key] = {}
            for k in EVADER_TARGETS:
                vals = [f[key][k] for f in fr if f[key].get(k) is not None]
                mean[key][k] = float(np.mean(vals)) if vals else None
        mean["fixed"] = float(np.mean([f["success_pct_by_target"]["fixed"] for f in fr]))
        by_exp[exp] = mean
        cells = []
        for k in EVADER_TARGETS:
            w = mean["failed_at_wall_pct_by_target"][k]
            cells.append(
                f"{mean['success_pct_by_target'][k]:.1f} → {mean['success_pct_by_target_clear'][k]:.1f} "
                f"({'–' if w is None else f'{w:.0f}'})"
            )
        rows.append(f"| {exp} | {trained_against(cfg)} | {len(fr)} | " + " | ".join(cells) + " |")
    if not rows:
        return []
    clear = f"{TARGET_CLEARANCE_M:g} m"
    lines = [
        f"### {WALL_TITLE}",
        "",
        say("wall.intro", clear_m=TARGET_CLEARANCE_M, at_wall_m=AT_WALL_M),
        "",
        "| experiment | trained against | n | "
        + " | ".join(f"vs {k} % ({clear} clear; failed at a wall %)" for k in EVADER_TARGETS)
        + " |",
        "|---|---|---|" + "---|" * len(EVADER_TARGETS),
        *rows,
        "",
    ]
    if FIXED_BASE in by_exp:
        lines.append(_fixed_teams_line(by_exp))
    for v in sorted(by_exp):
        b = variant_base(v, list(by_exp))
        if b is None or not v.endswith(CLEARANCE):
            continue
        bv = [r.summary["fresh"]["success_pct"] for r in runs[b] if r.finished and r.summary]
        vv = [r.summary["fresh"]["success_pct"] for r in runs[v] if r.finished and r.summary]
        lines.append(
            say(
                "wall.clearance_best",
                variant=v,
                base=b,
                ours=np.mean(bv),
                theirs=np.mean(vv),
                n_ours=len(bv),
                n_theirs=len(vv),
            )
        )
    pop = []
    for v in sorted(runs):
        b = variant_base(v, list(runs))
        paper = paper_value(b, "success_pct") if b is not None else None
        if b is None or not v.endswith(CLEARANCE) or paper is None:
            continue
        bs, vs = _pop_success(runs, b), _pop_success(runs, v)
        if bs is not None and vs is not None:
            pop.append(say("wall.clearance_pair", base=b, ours=bs, theirs=vs, paper=paper))
    if pop:
        lines.append(say("wall.clearance_population", pairs="; ".join(pop)))
    shift = _largest_shift_line(runs)
    if shift is not None:
        lines.append(shift)
    lines += [say("wall.reading"), ""]
    return lines
