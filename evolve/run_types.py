"""What a run reports and what it logs to: the recorder protocol (``Recorder``, injected as a
``RecorderFactory``: ``evolve`` never imports ``ground_station``), the wall time of each part of
a session's generations (``Timings``), the progress callback's type and the ``RunResult`` that
``evolve.trainer.Trainer.run`` returns.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Protocol

from evolve.evaluator import Trace
from maps.mapdata import MapData


class Recorder(Protocol):
    """What the trainer logs to (``ground_station.recording.EvolutionRecorder``)."""

    def log_generation(self, generation: int, row: dict[str, float]) -> None: ...

    def log_flight(self, generation: int, trace: Trace, slot: int, outcome: dict) -> None: ...

    def close(self) -> None: ...


RecorderFactory = Callable[[Path, MapData, str, str], Recorder]
"""(path, map_data, experiment_name, recording_id) -> Recorder."""


@dataclass
class Timings:
    """Wall seconds spent in each part of this session's generations."""

    ask_s: float = 0.0
    evaluate_s: float = 0.0
    tell_s: float = 0.0
    history_s: float = 0.0
    record_s: float = 0.0
    checkpoint_s: float = 0.0
    generations: int = 0
    agent_steps: int = 0

    @property
    def ga_s(self) -> float:
        """The optimizer's own time: ask + tell."""
        return self.ask_s + self.tell_s

    @property
    def total_s(self) -> float:
        return self.ask_s + self.evaluate_s + self.tell_s + self.history_s + self.record_s + self.checkpoint_s


@dataclass
class RunResult:
    run_dir: Path
    generations_done: int
    generations: int
    finished: bool
    interrupted: bool
    already_finished: bool = False
    resumed_from: int | None = None
    best_fitness: float = math.nan
    best_generation: int = -1
    last_row: dict[str, float | int] | None = None
    timings: Timings = field(default_factory=Timings)
    wall_s: float = 0.0


ProgressFn = Callable[[dict[str, float | int], Timings], None]
