"""What the best teams sense at the tag, and what an evader costs them (individual experiments).

From summary.json (``fresh.success_pct_by_target``, ``fresh.hit_sensing_pct``): the best teams'
success on the same fresh placements against a fixed target and each evader of
``measures.OTHER_TARGETS``, and what their sonars read of the target when a counted tag fired;
then what that says, in sentences computed from those figures: what an evader costs teams evolved
for a fixed target (beside the paper's slow-evader run and its preliminary run), how often the
front sonar reads the target at a tag, and what a sonar beam changes (best teams and populations).
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from evolve.study.measures import HIT_SENSING, OTHER_TARGETS, SLOW_EVADER
from evolve.study.paper import FIXED_TARGET_EXPERIMENT, PLAIN_EXPERIMENT, paper_evader_cost
from evolve.study.readings import last_value
from evolve.study.runs import RunRecord, finished, fresh_with
from evolve.study.sections.titles import SENSING_TITLE
from evolve.study.sections.wall import wall_lines
from evolve.study.stats import CONFIDENCE_PCT, Estimate
from evolve.study.templates import say
from evolve.study.variants import trained_against, variant_base

FIXED_BASE, PLAIN_BASE, SLOW = FIXED_TARGET_EXPERIMENT, PLAIN_EXPERIMENT, SLOW_EVADER
SLOWER, SLOWEST, MID = "evader /12", "evader /24", "evader /3"  # other evaders the fixed-teams line reads


def _fixed_teams_line(by_exp: dict) -> str:
    from sitl.params import STEP_LENGTH_M

    by, sense = by_exp[FIXED_BASE]
    name, slow, fixed, gap = paper_evader_cost(OTHER_TARGETS[SLOW])
    text = say(
        "sensing.fixed_teams",
        base=FIXED_BASE,
        fixed=by["fixed"],
        slow=by[SLOW],
        slow_div=OTHER_TARGETS[SLOW],
        slow_cost=by[SLOW] - by["fixed"],
        mid=by[MID],
        mid_div=OTHER_TARGETS[MID],
        slower_div=OTHER_TARGETS[SLOWER],
        slower_step_m=STEP_LENGTH_M / OTHER_TARGETS[SLOWER],
        slower_cost=by["fixed"] - by[SLOWER],
        slowest_div=OTHER_TARGETS[SLOWEST],
        slowest_cost=by["fixed"] - by[SLOWEST],
    )
    if PLAIN_BASE in by_exp:
        plain, here = by_exp[PLAIN_BASE][0]["fixed"] - by_exp[PLAIN_BASE][0][SLOW], by["fixed"] - by[SLOW]
        text += " " + say(
            "sensing.fixed_teams_plain",
            plain=PLAIN_BASE,
            slow_div=OTHER_TARGETS[SLOW],
            cost=plain,
            compared="less" if plain < here else "more" if plain > here else "as much",
            base=FIXED_BASE,
        )
    text += " " + say(
        "sensing.fixed_teams_paper", paper_exp=name, paper_slow=slow, paper_fixed=fixed, paper_gap=gap
    )
    if sense:
        text += " " + say("sensing.fixed_teams_front", front=sense["front"])
    return text


def _front_line(by_exp: dict, cfgs: dict) -> str | None:
    """The range over experiments (rays only) of the share of counted tags fired on the front sonar."""
    front = {e: s["front"] for e, (_, s) in by_exp.items() if s and not cfgs[e].world.sonar_beam_deg}
    if len(front) < 2:
        return None
    lo, hi = min(front, key=front.get), max(front, key=front.get)
    return say("sensing.front_range", low=front[lo], high=front[hi], low_exp=lo, high_exp=hi, n=len(front))


def _beam_lines(runs: Mapping[str, list[RunRecord]], by_exp: dict, cfgs: dict) -> list[str]:
    lines = []
    for v in sorted(by_exp):
        b = variant_base(v, list(by_exp))
        if b is None or not v.endswith("-sonar-beam"):
            continue
        (bb, _), (vb, _) = by_exp[b], by_exp[v]
        cmp = ", ".join(f"vs {k} {bb[k]:.1f} → {vb[k]:.1f}% ({vb[k] - bb[k]:+.1f})" for k in OTHER_TARGETS)
        lines.append(say("sensing.beam_best", variant=v, base=b, comparison=cmp))
        be, ve = (Estimate.of([last_value(r, "success_pct") for r in finished(runs[e])]) for e in (b, v))
        overlap = be.overlaps(ve)
        lines.append(
            say(
                "sensing.beam_population",
                variant=v,
                base=b,
                ours=be.mean,
                theirs=ve.mean,
                confidence=CONFIDENCE_PCT,
                overlap="overlap"
                if overlap
                else "do not overlap"
                if overlap is False
                else "cannot be compared (fewer than two runs)",
            )
        )
        if cfgs[b].world.target == "fixed":
            lines.append(
                say(
                    "sensing.beam_cost",
                    slow_div=OTHER_TARGETS[SLOW],
                    base=b,
                    variant=v,
                    rays=bb["fixed"] - bb[SLOW],
                    beam=vb["fixed"] - vb[SLOW],
                )
            )
    return lines


def sensing_lines(runs: Mapping[str, list[RunRecord]]) -> list[str]:
    """The section (and its sub-section "The evader at the wall"), for individual experiments."""
    from sitl.params import TAG_RADIUS_M

    rows, by_exp, cfgs = [], {}, {}
    for exp, cfg, fr in fresh_with(runs, "success_pct_by_target"):
        by = {k: float(np.mean([f["success_pct_by_target"][k] for f in fr])) for k in OTHER_TARGETS}
        sens = [f["hit_sensing_pct"] for f in fr if f.get("hit_sensing_pct")]
        sense = {k: float(np.mean([x[k] for x in sens])) for k in HIT_SENSING} if sens else None
        by_exp[exp], cfgs[exp] = (by, sense), cfg
        rows.append(
            f"| {exp} | {trained_against(cfg)} | {len(fr)} | "
            + " | ".join(f"{by[k]:.1f}" for k in OTHER_TARGETS)
            + " | "
            + (" | ".join(f"{sense[k]:.1f}" for k in HIT_SENSING) if sense else "– | – | –")
            + " |"
        )
    if not rows:
        return []
    evaders = [k for k, v in OTHER_TARGETS.items() if v is not None]
    lines = [
        f"## {SENSING_TITLE}",
        "",
        say("sensing.intro", speeds=len(evaders), tag_radius_m=TAG_RADIUS_M),
        "",
        "| experiment | trained against | n | "
        + " | ".join(f"vs {k} %" for k in OTHER_TARGETS)
        + " | tags: front sonar on target % | side only % | none % |",
        "|---|---|---|" + "---|" * (len(OTHER_TARGETS) + 3),
        *rows,
        "",
    ]
    if FIXED_BASE in by_exp:
        lines.append(_fixed_teams_line(by_exp))
    front = _front_line(by_exp, cfgs)
    if front is not None:
        lines.append(front)
    lines += _beam_lines(runs, by_exp, cfgs)
    lines += [say("sensing.reading"), ""]
    return lines + wall_lines(runs)
