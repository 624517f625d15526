"""One-off migration (run once, committed with its results): the runs of B-fixed, B-evader,
C-unscaled and C-scaled made before fitness (2) took the paper's beta (the capturing MAV's energy)
used the earlier reading (the closest tagger's energy). They move to the variants that keep that
reading, ``<experiment>-beta-closest``, in every budget folder of ``results/``; their configs differ
from the variant's in name and description only, and ``evolve.run_dir.rename_experiment`` checks
that before it moves anything.

    python scripts/migrate_beta_closest.py [RESULTS_DIR]
"""

import sys
from pathlib import Path

from evolve import run_dir as rd
from evolve.config import load_experiment
from evolve.study.sweep import budget_config

BASES = ("B-fixed", "B-evader", "C-unscaled", "C-scaled")


def migrate(results: Path) -> list[Path]:
    moved = []
    for budget_dir in sorted(p for p in results.iterdir() if p.is_dir()):
        for base in BASES:
            src = budget_dir / base
            if not src.is_dir():
                continue
            cfg = budget_config(load_experiment(f"{base}-beta-closest"), budget_dir.name)
            for run in sorted(p for p in src.iterdir() if p.is_dir() and rd.is_run_dir(p)):
                if rd.read_run_config(run).fitness.beta_of != "closest_tag":
                    continue  # already a run of the paper's reading
                moved.append(rd.rename_experiment(run, budget_dir / cfg.name / run.name, cfg))
            if not any(src.iterdir()):
                src.rmdir()
    return moved


if __name__ == "__main__":
    for p in migrate(Path(sys.argv[1] if len(sys.argv) > 1 else "results")):
        print(p)
