"""Readings of runs' history rows: a figure's value in one run, and how runs changed over time.

A run gives one value per figure; the paper's tables are ambiguous about which, so a figure can be
read more than one way (``evolve.study.comparison``):
  * ``last_value``: the last generation's row (the paper's "Av." are means over the last
    generation's population, its "Max" that generation's best);
  * ``last_mean``: the mean of the last ``LAST_GENERATIONS`` rows, a steadier estimate (the last
    generation alone is each team on 4 or 12 placements);
  * ``best_so_far``: ``fitness_best_so_far`` of the last row, the best of any generation.
``TAG_AT_ONCE_STEPS`` is docs/MODEL.md's criterion ("Readings of a run") for a run of fitness (2)
that has left the tag-at-once optimum; ``trend`` and ``curves`` read the whole history.
"""

from __future__ import annotations

import warnings
from collections.abc import Sequence

import numpy as np

from evolve.study.runs import RunRecord
from evolve.study.stats import num

TAG_AT_ONCE_STEPS = 50  # a last generation with shorter mean episodes still tags (almost) at once
LAST_GENERATIONS = 50  # the window of last_mean


def series(rec: RunRecord, column: str) -> np.ndarray:
    """[generations] float64 values of a history column, NaN where a row has none."""
    vals = [num(row.get(column)) for row in rec.rows]
    return np.array([np.nan if v is None else v for v in vals], dtype=np.float64)


def last_value(rec: RunRecord, column: str) -> float | None:
    """The last history row's value of ``column`` (None if missing or not finite)."""
    return num(rec.last.get(column))


def last_mean(rec: RunRecord, column: str, generations: int = LAST_GENERATIONS) -> float | None:
    """The mean of ``column`` over the last ``generations`` rows (all rows of a shorter run),
    rows without a finite value left out; None if no row has one."""
    y = series(rec, column)[-generations:]
    y = y[np.isfinite(y)]
    return float(y.mean()) if y.size else None


def best_so_far(rec: RunRecord) -> float | None:
    """The best fitness of any generation of the run (``fitness_best_so_far`` of the last row)."""
    return last_value(rec, "fitness_best_so_far")


def left_tag_at_once(rec: RunRecord) -> bool:
    """Whether the run's last generation flew episodes of at least TAG_AT_ONCE_STEPS on average."""
    return (last_value(rec, "steps_mean") or 0.0) >= TAG_AT_ONCE_STEPS


def first_left_generation(rec: RunRecord) -> int | None:
    """The first generation whose mean episode length reached TAG_AT_ONCE_STEPS (None if none did)."""
    hits = np.nonzero(series(rec, "steps_mean") >= TAG_AT_ONCE_STEPS)[0]
    return int(hits[0]) if hits.size else None


def trend(recs: Sequence[RunRecord], column: str) -> float | None:
    """Mean over runs of (mean of the last 10% of generations - mean of the 10% before): > 0
    means the metric was still rising when the run ended."""
    vals = []
    for r in recs:
        y = series(r, column)
        k = max(1, len(y) // 10)
        if len(y) < 2 * k or len(y) < 4:
            continue
        a, b = y[-k:], y[-2 * k : -k]
        if np.isfinite(a).any() and np.isfinite(b).any():
            vals.append(float(np.nanmean(a) - np.nanmean(b)))
    return float(np.mean(vals)) if vals else None


def curves(recs: Sequence[RunRecord], column: str) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(generations, mean, min, max) over finished runs of a history column (runs of one config
    have the same length)."""
    done = [r for r in recs if r.finished and r.rows]
    if not done:
        e = np.zeros(0)
        return e, e, e, e
    n = min(len(r.rows) for r in done)
    y = np.array([series(r, column)[:n] for r in done])
    x = np.arange(n, dtype=np.float64)
    with np.errstate(all="ignore"):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            return x, np.nanmean(y, axis=0), np.nanmin(y, axis=0), np.nanmax(y, axis=0)
