"""The runs a report is built from: every run directory under a budget's results folder.

``collect_runs(root)`` reads ``root/<experiment>/s<seed>/`` (the layout of ``evolve.study.sweep``)
into ``RunRecord``s: the resolved config, every history row, run.json, and for a finished run
(status finished, best.npz, every generation of its budget) its summary.json, made when missing or
stale (``evolve.study.summary.ensure_summary``). Only finished runs count in the report's figures;
unfinished ones are listed with their progress.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from evolve import run_dir as rd
from evolve.config import ExperimentConfig
from evolve.study.summary import DEFAULT_FRESH_EPISODES, ensure_summary


@dataclass
class RunRecord:
    """One run directory: its config, history rows (one dict per generation), run.json (``meta``)
    and, when finished, its summary.json."""

    experiment: str
    seed: int
    run_dir: Path
    cfg: ExperimentConfig
    rows: list[dict[str, float]]
    finished: bool
    summary: dict[str, Any] | None = None
    meta: dict[str, Any] = field(default_factory=dict)

    @property
    def last(self) -> dict[str, float]:
        return self.rows[-1] if self.rows else {}

    @property
    def wall_s(self) -> float:
        return float(sum(s.get("wall_s", 0.0) or 0.0 for s in self.meta.get("sessions", [])))

    @property
    def agent_steps(self) -> int:
        return int(sum(int(r["agent_steps"]) for r in self.rows))


def collect_runs(
    root: str | Path,
    *,
    fresh_episodes: int = DEFAULT_FRESH_EPISODES,
    experiments: Sequence[str] | None = None,
) -> dict[str, list[RunRecord]]:
    """Every run directory ``root/<experiment>/s<seed>/`` (summaries made for finished runs),
    by experiment, seeds ascending."""
    root = Path(root)
    out: dict[str, list[RunRecord]] = {}
    if not root.is_dir():
        return out
    for exp_dir in sorted(p for p in root.iterdir() if p.is_dir()):
        if experiments is not None and exp_dir.name not in experiments:
            continue
        recs = []
        for d in sorted(
            (p for p in exp_dir.iterdir() if p.is_dir() and p.name[:1] == "s" and p.name[1:].isdigit()),
            key=lambda p: int(p.name[1:]),
        ):
            if not (d / rd.CONFIG_FILE).is_file() or not (d / rd.HISTORY_FILE).is_file():
                continue
            meta = rd.read_run_json(d) or {}
            cfg = rd.read_run_config(d)
            rows = rd.read_history(d / rd.HISTORY_FILE)
            finished = (
                meta.get("status") == rd.STATUS_FINISHED
                and (d / rd.BEST_FILE).is_file()
                and len(rows) == cfg.budget.generations
            )
            rec = RunRecord(
                cfg.name, int(meta.get("run_seed", d.name[1:])), d, cfg, rows, finished, meta=meta
            )
            if finished:
                rec.summary = ensure_summary(d, fresh_episodes)
            recs.append(rec)
        if recs:
            out[exp_dir.name] = recs
    return out


def finished(recs: Sequence[RunRecord]) -> list[RunRecord]:
    """The finished runs of ``recs``, in their order."""
    return [r for r in recs if r.finished]


def budget_text(cfg: ExperimentConfig) -> str:
    """'pop P, G gen, T tests': a run's budget as the tables show it."""
    return f"pop {cfg.ga.population}, {cfg.budget.generations} gen, {cfg.budget.tests} tests"


def fresh_with(
    runs: Mapping[str, list[RunRecord]], key: str
) -> list[tuple[str, ExperimentConfig, list[dict]]]:
    """(experiment, config, the finished runs' summary.json "fresh" dicts) of every experiment
    whose summaries carry ``key`` (individual experiments, recent summary versions)."""
    out = []
    for exp, recs in runs.items():
        fr = [
            r.summary["fresh"] for r in recs if r.finished and r.summary and key in r.summary.get("fresh", {})
        ]
        if fr:
            out.append((exp, next(r.cfg for r in recs if r.finished), fr))
    return out
