"""Variants: an experiment of the paper with one choice changed, named ``<experiment>-<what changed>``.

``variant_base`` finds the experiment a variant is set beside in the report (for a variant of a
variant, the nearer one among those with runs); ``trained_against`` names the target a run's
teams were evolved against; ``shipped_with_suffix`` lists the shipped variants of one kind
(``evolve/experiments/variants/``), so that the report's notes name the experiments they cover
from the files rather than from a typed list.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from evolve.config import (
    ConfigError,
    ExperimentConfig,
    list_experiments,
    list_variants,
    load_experiment,
    to_dict,
)


def paper_experiments() -> list[str]:
    """The names of the paper's shipped experiments (not the variants)."""
    return [n for n, _ in list_experiments()]


def variant_base(name: str, known: Sequence[str], runs_of: Sequence[str] | None = None) -> str | None:
    """The experiment a variant ``<experiment>-<what changed>`` was made from: the longest name in
    ``known`` followed by '-' that starts ``name``; None for an experiment of the paper. With
    ``runs_of`` (the names that have runs), a variant of a variant is set beside the nearer one:
    among that experiment and its other shipped variants in ``runs_of``, the one whose shipped
    world, network and fitness settings differ from the variant's in the fewest keys (the
    experiment itself on a tie)."""
    bases = [k for k in known if k != name and name.startswith(k + "-")]
    if not bases:
        return None
    base = max(bases, key=len)
    if runs_of is None:
        return base

    def model(n: str) -> dict[str, Any]:
        d = to_dict(load_experiment(n))
        return {f"{sec}.{k}": v for sec in ("world", "network", "fitness") for k, v in d[sec].items()}

    try:
        mine = model(name)
        cands = {
            c: model(c)
            for c in [base, *sorted(r for r in runs_of if r not in (name, base) and r.startswith(base + "-"))]
        }
    except ConfigError:  # not shipped: by name only
        return base

    def distance(c: str) -> int:
        return sum(1 for k in set(mine) | set(cands[c]) if mine.get(k) != cands[c].get(k))

    return min(cands, key=lambda c: (distance(c), c != base))


def trained_against(cfg: ExperimentConfig) -> str:
    """The target a run's teams were evolved against, with the world keys that change it."""
    w = cfg.world
    text = "fixed" if w.target == "fixed" else f"evader /{w.evader_speed_divisor:g}"
    if w.evader_clearance_m:
        text += f", {w.evader_clearance_m:g} m clear"
    if w.sonar_beam_deg:
        text += f", beam {w.sonar_beam_deg:g}°"
    return text


def shipped_with_suffix(suffix: str) -> list[ExperimentConfig]:
    """The shipped variants whose name is ``<experiment of the paper>-<suffix>``, by name."""
    paper = set(paper_experiments())
    return [load_experiment(n) for n, _ in list_variants() if n.removesuffix("-" + suffix) in paper - {n}]
