"""The best team of each experiment, flown: which run's team, and its flight on a fresh placement.

``best_run`` picks the finished run whose best team did best on fresh placements; ``best_flight``
flies it on its first fresh placement and returns the trace and outcome that ``mav-gs reproduce``
writes as ``flights/<experiment>/flight.rrd`` and ``outcome.json``.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from evolve import run_dir as rd
from evolve.study.runs import RunRecord
from evolve.study.summary import fresh_seeds


def best_run(recs: Sequence[RunRecord]) -> RunRecord | None:
    """The finished run whose best team did best on fresh placements (fitness; lowest seed on ties)."""
    done = [r for r in recs if r.finished and r.summary]
    if not done:
        return None
    return max(done, key=lambda r: (r.summary["fresh"]["fitness_mean"], -r.seed))


def best_flight(rec: RunRecord) -> tuple[Any, Any, dict[str, Any]]:
    """(map_data, trace, outcome) of the run's best team on its first fresh placement."""
    from autopilot.genome_file import load_genome
    from evolve.trainer import build_parts
    from sitl.outcome import outcome_from_stats

    parts = build_parts(rec.cfg, rec.seed)
    seed = int(fresh_seeds(rec.seed, rec.cfg.budget.tests, 1)[0, 0])
    genome = load_genome(rec.run_dir / rd.BEST_FILE).genome
    stats, trace = parts.evaluator.evaluate(
        genome[None, :], np.array([seed], dtype=np.uint64), trace_episodes=[0]
    )
    outcome = outcome_from_stats(
        stats, 0, map_name=parts.map_data.name, seed=seed, cooperative=rec.cfg.world.cooperative
    )
    outcome["experiment"] = rec.experiment
    outcome["run_seed"] = rec.seed
    outcome["source"] = str(rec.run_dir / rd.BEST_FILE)
    return parts.map_data, trace, outcome
