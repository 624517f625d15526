"""A sweep's progress bar: episodes evaluated, runs done, agent-steps done, and an ETA.

One bar for the whole sweep, fed by polling every run's history.csv (so it is the same for every
backend that shares the file system): episodes in units of population x tests per generation, and
an ETA from this session's episode rate (it assumes later episodes as long as the ones so far).
"""

from __future__ import annotations

import sys
from collections.abc import Sequence
from pathlib import Path

from evolve import run_dir as rd
from evolve.study.fmt import format_steps
from evolve.study.sweep import RunSpec, run_state


class _HistoryTail:
    """Incremental reader of one history.csv: rows and agent-steps so far (copes with truncation)."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.offset = 0
        self.rows = 0
        self.agent_steps = 0
        self._col: int | None = None

    def poll(self) -> None:
        try:
            size = self.path.stat().st_size
        except OSError:
            return
        if size < self.offset:  # a resume truncated it
            self.offset, self.rows, self.agent_steps, self._col = 0, 0, 0, None
        if size == self.offset:
            return
        with open(self.path, "rb") as fh:
            fh.seek(self.offset)
            data = fh.read(size - self.offset)
        end = data.rfind(b"\n")
        if end < 0:
            return
        for line in data[: end + 1].decode("utf-8", "replace").splitlines():
            cells = line.split(",")
            if self._col is None:
                self._col = cells.index("agent_steps") if "agent_steps" in cells else -1
                continue
            if self._col >= 0 and len(cells) > self._col:
                try:
                    self.agent_steps += int(cells[self._col])
                except ValueError:
                    continue
                self.rows += 1
        self.offset += end + 1


class SweepProgress:
    """One progress bar for the sweep (stderr, tqdm); ``poll()`` refreshes it from the files."""

    def __init__(self, specs: Sequence[RunSpec], *, quiet: bool = False) -> None:
        from tqdm import tqdm

        self.specs = list(specs)
        self.tails = {s.label: _HistoryTail(s.run_dir / rd.HISTORY_FILE) for s in self.specs}
        self.unit = {s.label: s.cfg.ga.population * s.cfg.budget.tests for s in self.specs}
        self.total = sum(s.episodes for s in self.specs)
        self.runs_done = 0
        self._poll_tails()
        self.initial = self._episodes()
        self.bar = tqdm(
            total=self.total,
            initial=self.initial,
            unit="ep",
            unit_scale=True,
            desc="sweep",
            file=sys.stderr,
            disable=quiet,
            dynamic_ncols=True,
            smoothing=0.05,
        )
        self._shown = self.initial
        self.refresh_done()

    def _poll_tails(self) -> None:
        for t in self.tails.values():
            t.poll()

    def _episodes(self) -> int:
        return sum(
            min(t.rows, s.cfg.budget.generations) * self.unit[s.label]
            for s, t in zip(self.specs, self.tails.values())
        )

    @property
    def agent_steps(self) -> int:
        return sum(t.agent_steps for t in self.tails.values())

    def refresh_done(self) -> None:
        self.runs_done = sum(1 for s in self.specs if run_state(s) == "finished")

    def poll(self) -> None:
        self._poll_tails()
        now = self._episodes()
        if now > self._shown:
            self.bar.update(now - self._shown)
            self._shown = now
        self.bar.set_postfix_str(
            f"runs {self.runs_done}/{len(self.specs)} done, {format_steps(self.agent_steps)} agent-steps",
            refresh=True,
        )

    def run_finished(self) -> None:
        self.refresh_done()
        self.poll()

    def close(self) -> None:
        self.poll()
        self.bar.close()
