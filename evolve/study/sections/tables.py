"""The comparison tables: one per group of the paper's figures, each figure beside both readings of ours.

Columns: the paper's value; ours as the last generation (n, diff, whether the paper's value lies
in our interval); ours read the other way the paper allows (``comparison.OTHER_READINGS``: best so
far for Max, the mean of the last generations for a population mean), with its diff and interval
test; the best team on fresh placements; the budget. A row is *flagged* for the discussion when
the paper gives a value and ours (last generation) exists but does not hold it in its interval.
"""

from __future__ import annotations

from collections.abc import Sequence

from evolve.study.comparison import ComparisonRow
from evolve.study.fmt import number
from evolve.study.readings import LAST_GENERATIONS

TOO_FEW = "n<2"  # the in-CI cell of a reading with fewer than two runs
HEADER = (
    "| Sim | figure | paper | ours, last gen. | n | diff | in CI | "
    f"ours, best so far (Max) or last {LAST_GENERATIONS} gen. | diff | in CI | best team, fresh | budget |"
)


def _within_text(within: bool | None, has_paper: bool, n: int) -> str:
    if not has_paper or n == 0:
        return "–"
    if within is None:
        return TOO_FEW
    return "yes" if within else "**no**"


def _row(r: ComparisonRow) -> str:
    fig = r.figure
    has = fig.paper is not None
    n_text = str(r.ours.n) + (f" (+{r.unfinished} unfinished)" if r.unfinished else "")
    return (
        f"| {fig.experiment} | {fig.metric} | {fig.paper_text} | {r.ours.text()} | {n_text} | "
        f"{number(r.diff, sign=True)} | {_within_text(r.within, has, r.ours.n)} | {r.other.text()} | "
        f"{number(r.other_diff, sign=True)} | {_within_text(r.other_within, has, r.other.n)} | "
        f"{r.fresh.text()} | {r.budget} |"
    )


def flagged(rows: Sequence[ComparisonRow]) -> list[ComparisonRow]:
    """Rows with a paper value that ours (last generation) does not hold in its interval, or
    cannot be judged on (a single run)."""
    return [r for r in rows if r.figure.paper is not None and r.ours.n > 0 and r.within is not True]


def table_lines(rows: Sequence[ComparisonRow]) -> list[str]:
    """Every group's table, in the order of ``PAPER_FIGURES``."""
    groups: dict[str, list[ComparisonRow]] = {}
    for r in rows:
        groups.setdefault(r.figure.group, []).append(r)
    lines: list[str] = []
    for g, grows in groups.items():
        lines += [f"## {g}", "", HEADER, "|" + "---|" * HEADER.count(" | ") + "---|"]
        lines += [_row(r) for r in grows]
        lines.append("")
    return lines
