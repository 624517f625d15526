"""How the study writes numbers into text: fixed digits, agent-step counts, ranges and lists."""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence


def number(v: float | None, digits: int = 2, sign: bool = False) -> str:
    """``v`` with ``digits`` decimals (a sign when ``sign``); '–' for None or a non-finite value."""
    if v is None or not math.isfinite(v):
        return "–"
    return f"{v:+.{digits}f}" if sign else f"{v:.{digits}f}"


def format_steps(n: int) -> str:
    """1234567 -> '1.23 M'."""
    for div, unit in ((1e12, "T"), (1e9, "G"), (1e6, "M"), (1e3, "k")):
        if n >= div:
            return f"{n / div:.3g} {unit}"
    return str(int(n))


def span(values: Iterable[float], digits: int = 2) -> str:
    """'lo–hi' of the values ('v' when they are all the same at these digits)."""
    vals = sorted(values)
    lo, hi = f"{vals[0]:.{digits}f}", f"{vals[-1]:.{digits}f}"
    return lo if lo == hi else f"{lo}–{hi}"


def span_g(values: Iterable[float]) -> str:
    """'lo–hi' in the shortest form of each ('%g')."""
    vals = sorted(values)
    return f"{vals[0]:g}" if vals[0] == vals[-1] else f"{vals[0]:g}–{vals[-1]:g}"


def listing(items: Sequence[str]) -> str:
    """'a', 'a and b', 'a, b and c'."""
    items = list(items)
    if len(items) <= 1:
        return "".join(items)
    return ", ".join(items[:-1]) + " and " + items[-1]
