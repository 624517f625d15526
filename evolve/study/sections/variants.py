"""The Variants section: each variant with runs beside the experiment it changes, same budget.

Per variant (``variants.variant_base``): what differs in the configs, the last generation's
population means (``VARIANT_FIGURES``) of both, the best teams' fresh success, and for fitness (2)
the runs out of the tag-at-once optimum; then, from every cooperative run's history, how many left
that optimum and when, and how far apart the runs that left it and those that stayed lie.
"""

from __future__ import annotations

import re
from collections.abc import Mapping

import numpy as np

from evolve import run_dir as rd
from evolve.study.fmt import span
from evolve.study.readings import TAG_AT_ONCE_STEPS, first_left_generation, last_value, left_tag_at_once
from evolve.study.runs import RunRecord, finished
from evolve.study.sections.notes import note_values
from evolve.study.sections.titles import VARIANTS_TITLE
from evolve.study.stats import CONFIDENCE_PCT, Estimate, num
from evolve.study.templates import say
from evolve.study.variants import paper_experiments, variant_base

COOPERATIVE_ONLY = ("hit_pct", "approach_pct")  # history columns of cooperative runs only
VARIANT_FIGURES = (
    ("success_pct", "success (captured) %"),
    ("hit_pct", "hit %"),
    ("approach_pct", "approached %"),
    ("fitness_mean", "Av. fitness"),
    ("steps_mean", "episode length, steps"),
)


def _tag_at_once_lines(runs: Mapping[str, list[RunRecord]]) -> list[str]:
    """How the cooperative runs of this budget split on the tag-at-once optimum (history.csv)."""
    coop = [r for recs in runs.values() for r in finished(recs) if r.cfg.world.cooperative]
    if not coop:
        return []
    left = [r for r in coop if left_tag_at_once(r)]
    stayed = [r for r in coop if not left_tag_at_once(r)]
    text = say(
        "variants.tag_at_once_count",
        left=len(left),
        total=len(coop),
        threshold=TAG_AT_ONCE_STEPS,
        **note_values(),
    )
    if left and stayed:
        text += " " + say(
            "variants.tag_at_once_lengths",
            stayed=len(stayed),
            left=len(left),
            stayed_span=span([last_value(r, "steps_mean") for r in stayed], 0),
            left_span=span([last_value(r, "steps_mean") for r in left], 0),
        )
    gens = [g for g in (first_left_generation(r) for r in left) if g is not None]
    if gens:
        text += " " + say(
            "variants.tag_at_once_when",
            threshold=TAG_AT_ONCE_STEPS,
            generations=span(gens, 0),
            median=float(np.median(gens)),
        )
    return [text, ""]


def variants_lines(runs: Mapping[str, list[RunRecord]]) -> list[str]:
    """Variants (shipped in evolve/experiments/variants/) beside the experiment they change, same
    budget, last generation's population means over finished runs."""
    paper = paper_experiments()
    pairs = [(v, b) for v in runs if (b := variant_base(v, paper, list(runs))) is not None]
    if not pairs:
        return []
    lines = [
        f"## {VARIANTS_TITLE}",
        "",
        say("variants.intro", confidence=CONFIDENCE_PCT),
        "",
        "| variant | of | what differs | figure | the experiment | n | the variant | n |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for v, b in sorted(pairs):
        vdone, bdone = finished(runs[v]), finished(runs.get(b, []))
        diff = "(needs finished runs of both)"
        if vdone and bdone:
            diffs = [
                re.sub(r" \(run: (.*), given: (.*)\)$", r": \1 → \2", d)
                for d in rd.config_differences(bdone[0].cfg, vdone[0].cfg)
                if not d.startswith(("name ", "description "))
            ]
            diff = "; ".join(diffs) or "nothing"
        coop = bool((vdone or bdone) and (vdone or bdone)[0].cfg.world.cooperative)
        for col, label in VARIANT_FIGURES:
            if not coop and col in COOPERATIVE_ONLY:
                continue  # fitness (1) and (3) runs record no approach or hit
            be = Estimate.of([last_value(r, col) for r in bdone])
            ve = Estimate.of([last_value(r, col) for r in vdone])
            lines.append(f"| {v} | {b} | {diff} | {label} | {be.text()} | {be.n} | {ve.text()} | {ve.n} |")
        be, ve = (
            Estimate.of([num(r.summary["fresh"].get("success_pct")) for r in recs if r.summary])
            for recs in (bdone, vdone)
        )
        lines.append(
            f"| {v} | {b} | {diff} | best team, fresh: success % | {be.text()} | {be.n} | {ve.text()} | "
            f"{ve.n} |"
        )
        if not coop:
            continue
        out_b, out_v = (sum(left_tag_at_once(r) for r in recs) for recs in (bdone, vdone))
        lines.append(
            f"| {v} | {b} | {diff} | runs out of the tag-at-once optimum (episodes >= "
            f"{TAG_AT_ONCE_STEPS} steps) | {out_b} of {len(bdone)} | {len(bdone)} | {out_v} of {len(vdone)} | "
            f"{len(vdone)} |"
        )
    lines.append("")
    return lines + _tag_at_once_lines(runs)
