"""Table I's distance readings (``evolve.study.measures.DISTANCE_READINGS``) of the last generation's
*population*, the paper's own basis, where a sweep's checkpoints are still on disk (they are not
committed, so the report shows the best teams' readings instead).

For every finished run of the A experiments under ``ROOT`` (e.g. ``results/paper``) it evaluates
the population of the run's last checkpoint on ``--blocks`` fresh blocks of the experiment's tests
(seeds evolution never used, ``evolve.study.summary.fresh_seeds``) and prints, per experiment, the mean
over runs of each reading beside the paper's value.

    python scripts/population_readings.py results/paper [--blocks 10]
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from evolve import run_dir as rd
from evolve.study.measures import DISTANCE_READINGS, distance_readings
from evolve.study.paper import PAPER_FIGURES
from evolve.study.summary import fresh_seeds
from evolve.trainer import build_parts


def run_readings(run: Path, blocks: int) -> dict[str, float | None] | None:
    gens = rd.checkpoint_generations(run)
    if not gens:
        return None
    cfg = rd.read_run_config(run)
    seed = rd.run_seed_of(run)
    pop = rd.read_checkpoint(rd.checkpoint_path(run, gens[-1])).state.population
    parts = build_parts(cfg, seed)
    seeds = fresh_seeds(seed, cfg.budget.tests, blocks * cfg.budget.tests).ravel()
    stats, _ = parts.evaluator.evaluate(pop, seeds)  # team-major: each team's blocks are contiguous
    return distance_readings(stats, cfg.budget.tests)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("root", type=Path, help="a budget's results folder, e.g. results/paper")
    p.add_argument(
        "--blocks", type=int, default=10, help="fresh blocks of tests per team (default %(default)s)"
    )
    args = p.parse_args(argv)
    papers = {(f.experiment, f.column): f.paper for f in PAPER_FIGURES}
    for exp in ("A1", "A2", "A3", "A4", "A5"):
        got = []
        for run in sorted((args.root / exp).glob("s*")):
            meta = rd.read_run_json(run)
            if meta and meta.get("status") == "finished":
                r = run_readings(run, args.blocks)
                if r is not None:
                    got.append(r)
        if not got:
            print(f"{exp}: no finished run with checkpoints")
            continue
        parts = []
        for column, readings in DISTANCE_READINGS.items():
            for i, (key, _) in enumerate(readings):
                vals = [g[key] for g in got if g[key] is not None]
                parts.append(
                    f"{column.removeprefix('tag_distance_').removesuffix('_m')}-{i + 1} {np.mean(vals):.2f}"
                    if vals
                    else "-"
                )
            parts[-len(readings)] = f"[paper {papers[(exp, column)]:g}] " + parts[-len(readings)]
        print(f"{exp} (n = {len(got)}): " + ", ".join(parts))
    for column, readings in DISTANCE_READINGS.items():
        for i, (_, label) in enumerate(readings):
            print(f"  {column.removeprefix('tag_distance_').removesuffix('_m')}-{i + 1}: {label}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
