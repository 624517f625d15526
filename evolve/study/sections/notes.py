"""The notes of "Where ours differ from the paper": which apply to a row, and their text, filled.

The templates are ``notes/notes.toml``; ``note_values`` computes every figure they hold from the
model's constants (``sitl.params``, ``evolve.fitness``), the shipped maps and the shipped
experiment files, so a note follows the code and the files it describes.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence
from typing import Any

from evolve.config import ExperimentConfig, list_experiments, load_experiment
from evolve.study.fmt import listing, span_g
from evolve.study.paper import PAPER_MAP_FIGURES
from evolve.study.sections.titles import DISTANCE_TITLE, SENSING_TITLE, WALL_TITLE
from evolve.study.templates import fill, note_id, notes
from evolve.study.variants import shipped_with_suffix

NOTE_FAMILIES = ("fitness", "success", "distance")  # by the kind of the flagged figure


def note_families(kinds: set[str], cfg: ExperimentConfig | None) -> list[str]:
    """The families of notes that may explain flagged rows of ``kinds`` ('fitness', 'success',
    'distance') of an experiment run with ``cfg``."""
    keys = [k for k in NOTE_FAMILIES if k in kinds]
    if cfg is not None:
        keys += [
            k
            for k, on in (
                ("evader", cfg.world.target == "evader"),
                ("cooperative", cfg.world.cooperative),
                ("generalization", cfg.fitness.kind == "generalization"),
                ("variant_c", cfg.ga.algorithm == "variant_c"),
            )
            if on
        ]
    return keys


def note_ids(families: Sequence[str]) -> list[str]:
    """Every note id of these families, in order."""
    return [note_id(fam, key) for fam in families for key in notes()[fam]]


def fitness_label(kind: str) -> str:
    """'fitness (1)' etc.: the paper's number of an experiment kind's formula."""
    return {"individual": "fitness (1)", "cooperative": "fitness (2)", "generalization": "fitness (3)"}[kind]


@functools.cache
def note_values() -> dict[str, Any]:
    """Every placeholder of notes.toml (cross references aside)."""
    from evolve.fitness import BETA_DIVISOR, PHI_WEIGHT
    from maps.loader import enclosure_openings_m, load_map
    from sitl import params as p

    cfgs = [load_experiment(n) for n, _ in list_experiments()]
    maps = {name: load_map(name) for name in dict.fromkeys(c.world.map for c in cfgs)}
    by_diag: dict[str, list[str]] = {}
    for name, m in maps.items():
        by_diag.setdefault(f"{m.diagonal_m:,.0f} m", []).append(name)
    diagonals = ", ".join(
        f"{d} on the {listing(names)} map{'s' if len(names) > 1 else ''}" for d, names in by_diag.items()
    )
    d = next(c for c in cfgs if c.fitness.kind == "generalization")
    b_evader = next(c for c in cfgs if c.world.cooperative and c.world.target == "evader")
    beams = shipped_with_suffix("sonar-beam")
    clears = shipped_with_suffix("evader-clearance")
    offsets = [math.degrees(o) for o in p.SONAR_OFFSETS_RAD]
    dodges = sorted({abs(a) for a in p.EVADER_DODGE_DEG if a})
    return {
        "diagonals": diagonals,
        "phi_weight": PHI_WEIGHT,
        "phi_max_individual": p.TEAM_SIZE - 1,  # the tagger's flight ends at its tag
        "phi_max_cooperative": p.TEAM_SIZE - 2,  # a capture is two tags
        "tag_radius_m": p.TAG_RADIUS_M,
        "sonar_rays": len(offsets),
        "sonar_offsets_deg": "/".join(f"{o:+g}" if o else "0" for o in offsets),
        "sonar_range_m": p.SONAR_RANGE_M,
        "turn_radius_m": p.STEP_LENGTH_M / p.MAX_TURN_RAD,  # m: a step's arc over its heading change
        "target_clearance_m": p.TARGET_CLEARANCE_M,
        "entrances_m": span_g(enclosure_openings_m(maps["downtown"])),
        "fig_downtown": PAPER_MAP_FIGURES["downtown"],
        "body_radius_m": p.BODY_RADIUS_M,
        "sensing_title": SENSING_TITLE,
        "wall_title": WALL_TITLE,
        "distance_title": DISTANCE_TITLE,
        "beam_bases": listing([c.name.removesuffix("-sonar-beam") for c in beams]),
        "beam_deg": span_g(c.world.sonar_beam_deg for c in beams),
        "clearance_bases": listing([c.name.removesuffix("-evader-clearance") for c in clears]),
        "clearance_m": span_g(c.world.evader_clearance_m for c in clears),
        "dodge_deg": ", ".join(f"±{a:g}" for a in dodges),
        "tag_window_steps": p.TAG_WINDOW_STEPS,
        "teammate_nearby_m": p.TEAMMATE_NEARBY_M,
        "fitness_individual": fitness_label("individual"),
        "fitness_cooperative": fitness_label("cooperative"),
        "b_evader_divisor": b_evader.world.evader_speed_divisor,
        "beta_divisor": BETA_DIVISOR,
        "approach_radius_m": p.APPROACH_RADIUS_M,
        "d_name": d.name,
        "d_target": d.world.target,
        "d_tests": d.budget.tests,
        "d_map": d.world.map,
        "fig_defense": PAPER_MAP_FIGURES["defense"],
    }


def note_text(ref: str) -> str:
    """The filled text of note '[family-N]'."""
    family, i = ref.strip("[]").rsplit("-", 1)
    return fill(list(notes()[family].values())[int(i) - 1], note_values())


def notes_lines(used: Sequence[str]) -> list[str]:
    """The "Notes:" list of the notes referred to, in the order first referred to."""
    if not used:
        return []
    return ["Notes:", "", *(f"- {ref} {note_text(ref)}" for ref in used), ""]
