"""Estimates over runs: the mean of per-run values and its 95% Student-t interval.

Each run of an experiment gives one value of a figure (its last history row, or a summary key);
the report states the mean over finished runs +- the half-width of the 95% t-interval. Student's t
quantile is tabulated here rather than taken from scipy, which is no dependency of the project
for this one number.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

CONFIDENCE_PCT = 95  # the intervals' level, as the report states it

_T975 = (
    12.706,
    4.303,
    3.182,
    2.776,
    2.571,
    2.447,
    2.365,
    2.306,
    2.262,
    2.228,
    2.201,
    2.179,
    2.160,
    2.145,
    2.131,
    2.120,
    2.110,
    2.101,
    2.093,
    2.086,
    2.080,
    2.074,
    2.069,
    2.064,
    2.060,
    2.056,
    2.052,
    2.048,
    2.045,
    2.042,
)


def t975(df: int) -> float:
    """The 97.5% quantile of Student's t with ``df`` degrees of freedom (table to 30, then the
    Cornish-Fisher expansion, within 0.001)."""
    if df < 1:
        raise ValueError("df must be >= 1")
    if df <= len(_T975):
        return _T975[df - 1]
    z = 1.959964
    return z + (z**3 + z) / (4 * df) + (5 * z**5 + 16 * z**3 + 3 * z) / (96 * df**2)


def num(v: Any) -> float | None:
    """``v`` as a finite float, or None (missing, empty, NaN or infinite)."""
    try:
        f = float(v)
    except (TypeError, ValueError):
        return None
    return f if math.isfinite(f) else None


@dataclass(frozen=True)
class Estimate:
    """Mean of ``n`` per-run values and the half-width of its 95% t-interval (nan when n < 2)."""

    mean: float
    half: float
    n: int
    values: tuple[float, ...] = ()

    @classmethod
    def of(cls, values: Sequence[float | None]) -> Estimate:
        v = np.array([x for x in values if x is not None and math.isfinite(x)], dtype=np.float64)
        n = int(v.size)
        if n == 0:
            return cls(math.nan, math.nan, 0)
        mean = float(v.mean())
        half = float(t975(n - 1) * v.std(ddof=1) / math.sqrt(n)) if n >= 2 else math.nan
        return cls(mean, half, n, tuple(float(x) for x in v))

    def contains(self, x: float) -> bool | None:
        if self.n < 2 or not math.isfinite(self.half):
            return None
        return self.mean - self.half <= x <= self.mean + self.half

    def overlaps(self, other: Estimate) -> bool | None:
        """Whether the two 95% intervals share a point (None when either has none)."""
        if self.n < 2 or other.n < 2 or not (math.isfinite(self.half) and math.isfinite(other.half)):
            return None
        return (
            self.mean - self.half <= other.mean + other.half
            and other.mean - other.half <= self.mean + self.half
        )

    def text(self, digits: int = 2) -> str:
        if self.n == 0:
            return "–"
        if self.n == 1:
            return f"{self.mean:.{digits}f} (n=1, no CI)"
        return f"{self.mean:.{digits}f} ± {self.half:.{digits}f}"


def wilson(k: int, n: int, z: float = 1.959964) -> tuple[float, float]:
    """The Wilson score 95 % interval of the proportion k / n, in % ((0, 100) when n is 0)."""
    if n <= 0:
        return 0.0, 100.0
    p = k / n
    den = 1.0 + z * z / n
    mid = (p + z * z / (2 * n)) / den
    half = z * math.sqrt(p * (1.0 - p) / n + z * z / (4 * n * n)) / den
    return 100.0 * max(0.0, mid - half), 100.0 * min(1.0, mid + half)
