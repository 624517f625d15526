"""The report's markdown: the sections in their order, joined into REPRODUCTION.md's text."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

from evolve.study.comparison import ComparisonRow
from evolve.study.runs import RunRecord
from evolve.study.sections.artifacts import flights_lines, plots_lines
from evolve.study.sections.cost import cost_lines
from evolve.study.sections.discussion import discussion_lines
from evolve.study.sections.distance import distance_lines
from evolve.study.sections.header import header_lines
from evolve.study.sections.sensing import sensing_lines
from evolve.study.sections.tables import flagged, table_lines
from evolve.study.sections.variants import variants_lines
from evolve.study.summary import DEFAULT_FRESH_EPISODES


def render_markdown(
    root: Path,
    budget: str,
    runs: Mapping[str, list[RunRecord]],
    rows: Sequence[ComparisonRow],
    plots: Sequence[Path],
    flights: Mapping[str, Path] | None = None,
    fresh_episodes: int = DEFAULT_FRESH_EPISODES,
) -> str:
    """REPRODUCTION.md of the runs under ``root`` (= results/<budget>)."""
    lines = [
        *header_lines(root, budget, runs, fresh_episodes),
        *table_lines(rows),
        *discussion_lines(runs, flagged(rows), budget),
        *distance_lines(runs),
        *sensing_lines(runs),
        *variants_lines(runs),
        *cost_lines(root, runs),
        *plots_lines(root, plots),
        *flights_lines(root, flights),
    ]
    return "\n".join(lines) + "\n"
