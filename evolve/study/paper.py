"""The paper's own figures: every number of the 2009 study that the report sets ours beside.

These are the only numbers typed into the study (``docs/paper.md``, Tables I and II and the
text); everything of ours is computed from run directories. A ``PaperFigure`` names the
history.csv column (last generation) that is its like-for-like counterpart and the summary.json
key of the best team on fresh placements. ``PAPER_MAP_FIGURES`` are the paper's figure numbers of
the maps ours are drawn after; ``paper_generations`` and ``paper_budget`` read the paper's budget
from the shipped experiment files (``evolve/experiments/``), which carry it.
"""

from __future__ import annotations

from dataclasses import dataclass

from evolve.config import ExperimentConfig, list_experiments, load_experiment


@dataclass(frozen=True)
class PaperFigure:
    """One number of the paper: ``column`` is the history.csv column (last generation) that is
    its like-for-like counterpart, ``fresh`` the summary key of the best team on fresh placements."""

    group: str
    experiment: str
    metric: str
    column: str
    fresh: str
    paper: float | None
    paper_text: str
    unit: str = ""


TABLE_I = "Table I (experiment A: evader)"
TABLE_II = "Table II (B fixed and C)"


def _table1() -> list[PaperFigure]:
    rows = {
        "A1": (138.93, 395.18, 54.48, 92.94, 1.34),
        "A2": (198.08, 409.67, 78.28, 107.0, 1.09),
        "A3": (250.68, 411.74, 81.89, 72.47, 0.95),
        "A4": (258.72, 409.9, 83.3, 70.03, 0.98),
        "A5": (242.42, 413.05, 84.06, 95.53, 0.81),
    }
    cols = (
        ("Av. fitness", "fitness_mean", "fitness_mean", ""),
        ("Max fitness", "fitness_max", "fitness_mean", ""),
        ("Av. success %", "success_pct", "success_pct", "%"),
        ("Av. dist from target (m)", "tag_distance_mean_m", "tag_distance_mean_m", "m"),
        ("Min. dist from target (m)", "tag_distance_min_m", "tag_distance_min_m", "m"),
    )
    out = []
    for exp, vals in rows.items():
        for (metric, col, fresh, unit), v in zip(cols, vals):
            out.append(PaperFigure(TABLE_I, exp, metric, col, fresh, v, f"{v:g}", unit))
    return out


def _table2() -> list[PaperFigure]:
    rows = {
        "B-fixed": (1023.8, 1285.8, 71.82),
        "C-unscaled": (771.3, 1133.7, 47.47),
        "C-scaled": (856.59, 1253.9, 56.69),
    }
    out = []
    for exp, (av, mx, succ) in rows.items():
        out += [
            PaperFigure(TABLE_II, exp, "Av. fitness", "fitness_mean", "fitness_mean", av, f"{av:g}"),
            PaperFigure(TABLE_II, exp, "Max fitness", "fitness_max", "fitness_mean", mx, f"{mx:g}"),
            PaperFigure(TABLE_II, exp, "Av. succ. %", "success_pct", "success_pct", succ, f"{succ:g}", "%"),
        ]
    return out


PAPER_FIGURES: tuple[PaperFigure, ...] = (
    PaperFigure(
        "Preliminary (fixed target)",
        "prelim-plain",
        "tests succeeded %",
        "success_pct",
        "success_pct",
        93.46,
        "93.46",
        "%",
    ),
    PaperFigure(
        "Preliminary (fixed target)",
        "prelim-downtown",
        "tests succeeded %",
        "success_pct",
        "success_pct",
        87.18,
        "87.18",
        "%",
    ),
    *_table1(),
    PaperFigure(
        "B (cooperative capture)",
        "B-fixed",
        "approached %",
        "approach_pct",
        "approach_pct",
        None,
        "not stated",
        "%",
    ),
    PaperFigure(
        "B (cooperative capture)", "B-fixed", "hit %", "hit_pct", "hit_pct", 90.0, "about 90 (text)", "%"
    ),
    PaperFigure(
        "B (cooperative capture)",
        "B-fixed",
        "captured %",
        "success_pct",
        "success_pct",
        71.82,
        '71.82 ("more than 70%")',
        "%",
    ),
    PaperFigure(
        "B (cooperative capture)",
        "B-evader",
        "approached %",
        "approach_pct",
        "approach_pct",
        None,
        'not stated ("comparable to the fixed target")',
        "%",
    ),
    PaperFigure(
        "B (cooperative capture)",
        "B-evader",
        "hit %",
        "hit_pct",
        "hit_pct",
        90.0,
        "comparable to fixed (about 90)",
        "%",
    ),
    PaperFigure(
        "B (cooperative capture)",
        "B-evader",
        "captured %",
        "success_pct",
        "success_pct",
        50.0,
        "about 50 (text)",
        "%",
    ),
    *_table2(),
    PaperFigure(
        "D (generalization, map 2)",
        "D-defense",
        "tests succeeded %",
        "success_pct",
        "success_pct",
        85.0,
        "85 (text, after 2,000 generations)",
        "%",
    ),
)

# The paper's figure numbers of the maps ours are drawn after (maps/make_maps.py).
PAPER_MAP_FIGURES: dict[str, int] = {"downtown": 2, "defense": 8}


def paper_value(experiment: str, column: str) -> float | None:
    """The paper's value of ``experiment``'s figure read from history column ``column`` (None if
    the paper gives none)."""
    return next((f.paper for f in PAPER_FIGURES if f.experiment == experiment and f.column == column), None)


def paper_generations(experiment: str) -> int | None:
    """The paper's generations of a shipped experiment (None for one that is not shipped)."""
    try:
        return load_experiment(experiment).budget.generations
    except ValueError:
        return None


def paper_budget() -> tuple[list[int], dict[int, list[str]], list[int]]:
    """The paper's budget as the shipped experiments of the paper hold it: (the populations,
    {generations: experiments}, the runs), each sorted; generations by descending count of
    experiments."""
    cfgs: list[ExperimentConfig] = [load_experiment(name) for name, _ in list_experiments()]
    by_gen: dict[int, list[str]] = {}
    for c in cfgs:
        by_gen.setdefault(c.budget.generations, []).append(c.name)
    by_gen = dict(sorted(by_gen.items(), key=lambda kv: -len(kv[1])))
    return (sorted({c.ga.population for c in cfgs}), by_gen, sorted({c.budget.runs for c in cfgs}))


# The paper's preliminary runs, against which the report sets what an evader costs.
FIXED_TARGET_EXPERIMENT = "prelim-downtown"  # a fixed target on the downtown map
PLAIN_EXPERIMENT = "prelim-plain"  # the same without buildings


def paper_evader_cost(divisor: float) -> tuple[str, float, float, float]:
    """(the experiment of Table I whose evader flies at MAV speed / ``divisor``, its success %,
    the preliminary downtown run's success %, the difference in points), as the paper gives them."""
    names = dict.fromkeys(f.experiment for f in PAPER_FIGURES if f.group == TABLE_I)
    name = next(n for n in names if load_experiment(n).world.evader_speed_divisor == divisor)
    slow, fixed = paper_value(name, "success_pct"), paper_value(FIXED_TARGET_EXPERIMENT, "success_pct")
    return name, slow, fixed, fixed - slow
