"""The rows of the comparison: each figure of the paper beside ours, read the ways the paper allows.

Per ``PaperFigure``, over the finished runs of its experiment (one value per run, then
``Estimate``): ``ours`` is the last generation's value (``readings.last_value``: the paper's
words, "Av." the last generation's population mean, "Max" its best team); ``other`` the second
reading where the paper is ambiguous (``OTHER_READINGS``): for "Max fitness" the best of any
generation (``fitness_best_so_far``), for a population mean the mean of the last
``LAST_GENERATIONS`` generations; ``fresh`` the best team on fresh placements (summary.json).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass

from evolve.study.paper import PAPER_FIGURES, PaperFigure
from evolve.study.readings import LAST_GENERATIONS, best_so_far, last_mean, last_value
from evolve.study.runs import RunRecord, budget_text, finished
from evolve.study.stats import Estimate, num

# history column -> (what the second reading is, how a run gives it); a column not here has none
# (the Min. dist column is the last generation's smallest tag: no mean of it is the paper's).
OTHER_READINGS: dict[str, tuple[str, Callable[[RunRecord, str], float | None]]] = {
    "fitness_max": ("best so far", lambda r, _c: best_so_far(r)),
    **{
        c: (f"mean of last {LAST_GENERATIONS} gen.", last_mean)
        for c in ("fitness_mean", "success_pct", "hit_pct", "approach_pct", "tag_distance_mean_m")
    },
}


@dataclass
class ComparisonRow:
    figure: PaperFigure
    ours: Estimate
    other: Estimate
    fresh: Estimate
    budget: str
    unfinished: int

    @staticmethod
    def _diff(est: Estimate, paper: float | None) -> float | None:
        return None if paper is None or est.n == 0 else est.mean - paper

    @property
    def diff(self) -> float | None:
        return self._diff(self.ours, self.figure.paper)

    @property
    def other_diff(self) -> float | None:
        return self._diff(self.other, self.figure.paper)

    @property
    def within(self) -> bool | None:
        if self.figure.paper is None:
            return None
        return self.ours.contains(self.figure.paper)

    @property
    def other_within(self) -> bool | None:
        if self.figure.paper is None:
            return None
        return self.other.contains(self.figure.paper)


def comparison_rows(runs: Mapping[str, list[RunRecord]]) -> list[ComparisonRow]:
    """One row per ``PAPER_FIGURES`` entry, in its order (n = 0 where its experiment has no runs)."""
    out = []
    for fig in PAPER_FIGURES:
        recs = runs.get(fig.experiment, [])
        done = finished(recs)
        ours = Estimate.of([last_value(r, fig.column) for r in done])
        reading = OTHER_READINGS.get(fig.column)
        other = Estimate.of([reading[1](r, fig.column) for r in done] if reading else [])
        fresh = Estimate.of([num((r.summary or {}).get("fresh", {}).get(fig.fresh)) for r in done])
        budget = budget_text(done[0].cfg) if done else (budget_text(recs[0].cfg) if recs else "–")
        out.append(ComparisonRow(fig, ours, other, fresh, budget, len(recs) - len(done)))
    return out


def metric_kind(fig: PaperFigure) -> str:
    """'fitness', 'distance' or 'success': which family of notes may explain the figure."""
    if "fitness" in fig.column:
        return "fitness"
    if "distance" in fig.column:
        return "distance"
    return "success"
