"""Runs and projected paper-budget cost: finished and unfinished runs, wall time, agent-steps, and
what a paper-budget run of each experiment would take on this machine.

Wall seconds come from each run's run.json sessions, agent-steps from history.csv, how many runs
the sweep sessions ran at a time from ``sweeps.jsonl``.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from evolve.study.fmt import format_steps, number
from evolve.study.paper import paper_generations
from evolve.study.runs import RunRecord, budget_text, finished
from evolve.study.sections.titles import COST_TITLE
from evolve.study.templates import say


def full_flight_steps() -> int:
    """Steps a MAV flies on its whole energy."""
    from sitl.params import ENERGY_PER_STEP, ENERGY_START

    return int((ENERGY_START - ENERGY_PER_STEP) // ENERGY_PER_STEP) + 1


def projection(
    done: Sequence[RunRecord], exp: str, overall_per_step: float
) -> tuple[float, float, float, int]:
    """(projected hours, ceiling hours, projected agent-steps, runs) of the paper-budget runs of
    ``exp`` at this budget's measured wall seconds per agent-step, per run: projected = the
    agent-steps per generation of this budget's last 10% of generations (scaled to the paper's
    population x tests) for every paper generation; ceiling = every MAV of every episode flying
    its whole energy, at the sweep's overall seconds per agent-step (a run of tiny episodes has a
    poor rate); runs = the shipped experiment's budget.runs."""
    from evolve.config import load_experiment
    from sitl.params import TEAM_SIZE

    nan = (math.nan, math.nan, math.nan, 0)
    pg = paper_generations(exp)
    if not done or pg is None:
        return nan
    paper_cfg = load_experiment(exp)
    episodes_per_gen = paper_cfg.ga.population * paper_cfg.budget.tests
    proj, ceil, steps = [], [], []
    for r in done:
        if r.wall_s <= 0 or r.agent_steps <= 0:
            continue
        per_step = r.wall_s / r.agent_steps
        k = max(1, len(r.rows) // 10)
        late = float(np.mean([row["agent_steps"] for row in r.rows[-k:]]))
        late *= episodes_per_gen / (r.cfg.ga.population * r.cfg.budget.tests)
        steps.append(late * pg)
        proj.append(per_step * late * pg / 3600.0)
        ceil.append(overall_per_step * episodes_per_gen * TEAM_SIZE * full_flight_steps() * pg / 3600.0)
    if not proj:
        return nan
    return float(np.mean(proj)), float(np.mean(ceil)), float(np.mean(steps)), paper_cfg.budget.runs


def _processes(root: Path) -> str:
    """How many replications the sweep sessions ran at a time ('1 or 2'), from sweeps.jsonl."""
    path = root / "sweeps.jsonl"
    procs: set[int] = set()
    if path.is_file():
        for line in path.read_text(encoding="utf-8").splitlines():
            try:
                procs.add(int(json.loads(line)["processes"]))
            except (ValueError, KeyError, TypeError):
                continue
    return " or ".join(map(str, sorted(procs))) or "–"


def cost_lines(root: Path, runs: Mapping[str, list[RunRecord]]) -> list[str]:
    """The runs table and the projection of the whole paper-budget sweep."""
    lines = [
        f"## {COST_TITLE}",
        "",
        "| experiment | finished | unfinished (generations done) | budget | wall s per run (mean) | "
        "agent-steps per run (mean) | M agent-steps/s | paper-budget run: projected h (agent-steps) | "
        "paper-budget run: ceiling h |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    tot_p = tot_c = tot_s = 0.0
    runs_each: set[int] = set()
    all_done = [r for recs in runs.values() for r in recs if r.finished and r.wall_s > 0]
    overall = (
        (sum(r.wall_s for r in all_done) / max(1, sum(r.agent_steps for r in all_done)))
        if all_done
        else math.nan
    )
    for exp, recs in runs.items():
        done = finished(recs)
        unf = [f"s{r.seed} ({len(r.rows)}/{r.cfg.budget.generations})" for r in recs if not r.finished]
        wall = float(np.mean([r.wall_s for r in done])) if done else math.nan
        steps = float(np.mean([r.agent_steps for r in done])) if done else math.nan
        wall_sum = sum(r.wall_s for r in done)
        rate = sum(r.agent_steps for r in done) / wall_sum / 1e6 if wall_sum > 0 else math.nan
        proj, ceil, psteps, n_paper = projection(done, exp, overall)
        if math.isfinite(proj):
            tot_p += n_paper * proj
            tot_c += n_paper * ceil
            tot_s += n_paper * psteps
            runs_each.add(n_paper)
        lines.append(
            f"| {exp} | {len(done)} | {', '.join(unf) or '–'} | {budget_text(recs[0].cfg)} | "
            f"{number(wall, 1)} | {format_steps(int(steps)) if math.isfinite(steps) else '–'} | "
            f"{number(rate, 2)} | {number(proj, 2)} "
            f"({format_steps(int(psteps)) if math.isfinite(psteps) else '–'}) | {number(ceil, 1)} |"
        )
    lines += [
        "",
        say(
            "cost.total",
            runs=" or ".join(map(str, sorted(runs_each))) or "–",
            projected_h=tot_p,
            steps=format_steps(int(tot_s)),
            ceiling_h=tot_c,
        ),
        "",
        say(
            "cost.method",
            processes=_processes(root),
            full_flight=full_flight_steps(),
            rate=1 / overall / 1e6 if all_done else math.nan,
        ),
        "",
    ]
    return lines
