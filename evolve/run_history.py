"""history.csv's format: its columns (``history_columns``), a row as a line, reading its complete
rows (all columns, or a few of many runs' files at once) and the digest of a prefix of it, which
checkpoints record. Appending to it while a run writes it is ``evolve.history_file``'s.
"""

from __future__ import annotations

import csv
import hashlib
from collections.abc import Mapping
from pathlib import Path

import numpy as np

from evolve.run_files import RunDirError


def history_columns(cooperative: bool) -> tuple[str, ...]:
    """history.csv columns. Fitness is higher-is-better. ``_pct`` columns and distances are
    population means of ``evolve.fitness.team_summary`` (per team over its tests), except
    ``tag_distance_min_m`` (the population's minimum) and the ``best_team_`` columns:

    generation           0-based
    fitness_max          best team's fitness this generation
    fitness_mean         population mean fitness
    fitness_best_so_far  highest fitness of any team in generations 0..g (optimizer bookkeeping)
    success_pct          population mean of the % of tests that captured the target
    hit_pct, approach_pct  (cooperative only) % of tests hit / approached
    tag_distance_mean_m  mean over teams (that tagged at all) of their mean closest-tag distance
    tag_distance_min_m   smallest closest-tag distance in the population; nan if nobody tagged
    best_team            index of the best team in the generation (first of ties)
    best_team_success_pct  its success %
    steps_mean           mean episode length, steps
    agent_steps          MAV-steps flown in the generation (sum of every MAV's end_step)
    """
    cols = ["generation", "fitness_max", "fitness_mean", "fitness_best_so_far", "success_pct"]
    if cooperative:
        cols += ["hit_pct", "approach_pct"]
    cols += [
        "tag_distance_mean_m",
        "tag_distance_min_m",
        "best_team",
        "best_team_success_pct",
        "steps_mean",
        "agent_steps",
    ]
    return tuple(cols)


def format_value(value: float | int) -> str:
    """A history.csv cell: integers as is, floats in Python's shortest round-tripping form."""
    if isinstance(value, (int, np.integer)):
        return str(int(value))
    return repr(float(value))


def history_line(columns: tuple[str, ...], row: Mapping[str, float | int]) -> str:
    return ",".join(format_value(row[c]) for c in columns) + "\n"


def history_header(columns: tuple[str, ...]) -> str:
    return ",".join(columns) + "\n"


def read_history(path: Path) -> list[dict[str, float]]:
    """The complete rows of a history.csv (a torn last line is dropped), values as floats
    (``generation``, ``best_team`` and ``agent_steps`` as ints)."""
    text = Path(path).read_text(encoding="utf-8")
    lines = text.split("\n")
    complete = lines[:-1]  # the part after the last newline is torn or empty
    rows: list[dict[str, float]] = []
    if not complete:
        return rows
    reader = csv.reader(complete)
    header = next(reader)
    for values in reader:
        if len(values) != len(header):
            break
        row: dict[str, float] = {}
        for name, v in zip(header, values):
            try:
                row[name] = int(v) if name in ("generation", "best_team", "agent_steps") else float(v)
            except ValueError:
                raise RunDirError(
                    f"{path}: row {len(rows) + 1}, column '{name}': not a number ({v!r})"
                ) from None
        rows.append(row)
    return rows


def sha256_prefix(path: Path, n_bytes: int) -> str | None:
    """SHA-256 hex of the first ``n_bytes`` of the file, or None if it is shorter or missing."""
    try:
        with open(path, "rb") as fh:
            data = fh.read(n_bytes)
    except OSError:
        return None
    if len(data) != n_bytes:
        return None
    return hashlib.sha256(data).hexdigest()


def read_history_columns(path: Path, columns: tuple[str, ...]) -> dict[str, np.ndarray]:
    """Only ``columns`` of a history.csv's complete rows (as ``read_history`` reads them: a torn
    last line is dropped), as float64 arrays; a column the file lacks is left out. Parses a few
    numbers a row, for listing hundreds of runs at once."""
    lines = Path(path).read_text(encoding="utf-8").split("\n")[:-1]
    if not lines:
        return {}
    header = lines[0].split(",")
    wanted = [(c, header.index(c)) for c in columns if c in header]
    values: dict[str, list[float]] = {c: [] for c, _ in wanted}
    for n, line in enumerate(lines[1:], start=1):
        cells = line.split(",")
        if len(cells) != len(header):
            break
        for c, i in wanted:
            try:
                values[c].append(float(cells[i]))
            except ValueError:
                raise RunDirError(f"{path}: row {n}, column '{c}': not a number ({cells[i]!r})") from None
    return {c: np.asarray(v, dtype=np.float64) for c, v in values.items()}
