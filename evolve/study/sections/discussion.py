""" "Where ours differ from the paper": each experiment with flagged rows, what its runs show, and the notes.

Per experiment: the budget against the paper's (and whether the figures still rose), the last and
first generations (history.csv), the best teams on fresh placements (summary.json), its variants,
and the notes that may explain the difference (``sections.notes``).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

import numpy as np

from evolve.study.comparison import ComparisonRow, metric_kind
from evolve.study.paper import paper_generations
from evolve.study.readings import TAG_AT_ONCE_STEPS, left_tag_at_once, trend
from evolve.study.runs import RunRecord, budget_text, finished
from evolve.study.sections.notes import note_families, note_ids, note_values, notes_lines
from evolve.study.sections.titles import DISCUSSION_TITLE
from evolve.study.stats import CONFIDENCE_PCT, num
from evolve.study.templates import say
from evolve.study.variants import variant_base


def _budget_line(recs: Sequence[RunRecord], frs: Sequence[ComparisonRow], budget: str, pg: int) -> str:
    cfg = recs[0].cfg
    rising = []
    for col in dict.fromkeys(r.figure.column for r in frs):
        t = trend(recs, col)
        if t is not None:
            rising.append(f"{col} {t:+.2f}")
    return say(
        "discussion.budget",
        generations=cfg.budget.generations,
        paper_generations=pg,
        share=100 * cfg.budget.generations / pg,
        population=cfg.ga.population,
        tests=cfg.budget.tests,
        budget=budget,
    ) + (" " + say("discussion.rising", changes=", ".join(rising)) if rising else "")


def _last_generation_line(recs: Sequence[RunRecord]) -> str:
    cfg = recs[0].cfg
    steps = float(np.mean([r.last["steps_mean"] for r in recs]))
    per_run = ", ".join(f"{r.last['steps_mean']:.0f}" for r in recs)
    coop = ""
    if cfg.world.cooperative:
        coop = say(
            "discussion.last_generation_cooperative",
            approached=np.mean([r.last.get("approach_pct", math.nan) for r in recs]),
            hit=np.mean([r.last.get("hit_pct", math.nan) for r in recs]),
            out=sum(left_tag_at_once(r) for r in recs),
            runs=len(recs),
            threshold=TAG_AT_ONCE_STEPS,
        )
        if steps < TAG_AT_ONCE_STEPS:
            coop += say(
                "discussion.tags_at_once_closest"
                if cfg.fitness.beta_of == "closest_tag"
                else "discussion.tags_at_once_capturer",
                **note_values(),
            )
    return say("discussion.last_generation", steps=steps, per_run=per_run, cooperative=coop)


def _first_generation_line(recs: Sequence[RunRecord]) -> str:
    from sitl.params import STEP_LENGTH_M

    g0 = [r.rows[0] for r in recs]
    s0 = float(np.mean([g["steps_mean"] for g in g0]))
    at_once = (
        say("discussion.closest_tag_at_once", **note_values())
        if recs[0].cfg.fitness.beta_of == "closest_tag"
        else ""
    )
    return say(
        "discussion.first_generation",
        steps=s0,
        reach_m=s0 * STEP_LENGTH_M,
        step_m=STEP_LENGTH_M,
        approached=float(np.mean([g.get("approach_pct", math.nan) for g in g0])),
        best=float(np.mean([g["fitness_max"] for g in g0])),
        at_once=at_once,
        **note_values(),
    )


def _fresh_lines(recs: Sequence[RunRecord]) -> list[str]:
    from sitl.params import TAG_WINDOW_STEPS

    ends = [r.summary["fresh"].get("end_pct") for r in recs if r.summary]
    if not (ends and all(ends)):
        return []
    mean_end = {k: float(np.mean([e.get(k, 0.0) for e in ends])) for k in ends[0]}
    parts = ", ".join(f"{k} {v:.0f}%" for k, v in sorted(mean_end.items(), key=lambda kv: -kv[1]) if v >= 0.5)
    lines = [
        say(
            "discussion.fresh_ends",
            steps=float(np.mean([r.summary["fresh"]["steps_mean"] for r in recs])),
            ends=parts,
        )
    ]
    fr = [
        r.summary["fresh"]
        for r in recs
        if r.summary and left_tag_at_once(r) and "two_hits_pct" in r.summary["fresh"]
    ]
    if recs[0].cfg.world.cooperative and fr:
        hit, two, cap = (
            float(np.mean([f[k] for f in fr])) for k in ("hit_pct", "two_hits_pct", "success_pct")
        )
        lines.append(
            say(
                "discussion.two_hits",
                runs=len(fr),
                hit=hit,
                two=two,
                captured=cap,
                gap=two - cap,
                window=TAG_WINDOW_STEPS,
            )
        )
    return lines


def _variant_lines(runs: Mapping[str, list[RunRecord]], exp: str) -> list[str]:
    lines = []
    for v in sorted(n for n in runs if variant_base(n, [exp]) == exp):
        vrecs = finished(runs[v])
        if not vrecs:
            continue
        vals = {
            c: float(np.mean([num(r.last.get(c)) or 0.0 for r in vrecs]))
            for c in ("success_pct", "hit_pct", "approach_pct", "steps_mean")
        }
        coop = (
            say("discussion.variant_cooperative", hit=vals["hit_pct"], approached=vals["approach_pct"])
            if vrecs[0].cfg.world.cooperative
            else ""
        )
        fresh = [num(r.summary["fresh"].get("success_pct")) for r in vrecs if r.summary]
        fresh_part = (
            say("discussion.variant_fresh", captured=np.mean(fresh)) if fresh and None not in fresh else ""
        )
        lines.append(
            say(
                "discussion.variant",
                variant=v,
                runs=len(vrecs),
                budget=budget_text(vrecs[0].cfg),
                captured=vals["success_pct"],
                cooperative=coop,
                steps=vals["steps_mean"],
                fresh=fresh_part,
            )
        )
    return lines


def discussion_lines(
    runs: Mapping[str, list[RunRecord]], flagged: Sequence[ComparisonRow], budget: str
) -> list[str]:
    """The section: one block per experiment with flagged rows, then the notes they refer to."""
    lines = [f"## {DISCUSSION_TITLE}", ""]
    if not flagged:
        return lines + [say("discussion.none"), ""]
    lines += [say("discussion.intro", confidence=CONFIDENCE_PCT), ""]
    by_exp: dict[str, list[ComparisonRow]] = {}
    for r in flagged:
        by_exp.setdefault(r.figure.experiment, []).append(r)
    used: list[str] = []
    for exp, frs in by_exp.items():
        recs = finished(runs.get(exp, []))
        cfg = recs[0].cfg if recs else None
        pg = paper_generations(exp)
        items = "; ".join(f"{r.figure.metric} {r.ours.mean:.2f} vs {r.figure.paper:g}" for r in frs)
        lines.append(f"**{exp}** ({items}):")
        if cfg is not None and pg is not None and cfg.budget.generations < pg:
            lines.append(_budget_line(recs, frs, budget, pg))
        if recs:
            lines.append(_last_generation_line(recs))
            if cfg.world.cooperative and all(r.rows for r in recs):
                lines.append(_first_generation_line(recs))
            lines += _fresh_lines(recs)
        lines += _variant_lines(runs, exp)
        if any(r.ours.n == 1 for r in frs):
            lines.append(say("discussion.single_run"))
        refs = note_ids(note_families({metric_kind(r.figure) for r in frs}, cfg))
        used += [ref for ref in refs if ref not in used]
        if refs:
            lines.append(say("discussion.choices", refs=", ".join(refs)))
        lines.append("")
    return lines + notes_lines(used)
