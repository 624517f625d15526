"""Make the benchmark's "evolved-looking" genome populations (bench/genomes/*.npz).

A benchmark of random genomes measures crashes: most random teams leave the map or hit a
building within a hundred steps. This script evolves, with the paper's GA, two populations
(7-15-2 individual and 9-18-2 cooperative) on the downtown map for a survival score (mean steps
flown per MAV, plus a bonus for tags within the approach radius), so the bench times teams that
fly long, sense buildings and teammates and sometimes tag. Deterministic: same files every run.

    python bench/make_genomes.py            # ~1-2 minutes on 2 cores
"""

import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from autopilot.network import layout_for  # noqa: E402
from evolve.evaluator import BatchEvaluator  # noqa: E402
from evolve.optimizers import PaperGA, PaperGAParams  # noqa: E402
from maps.loader import load_map  # noqa: E402
from sitl.params import APPROACH_RADIUS_M  # noqa: E402

OUT = Path(__file__).resolve().parent / "genomes"


def survival_score(stats, tests: int) -> np.ndarray:
    steps = stats.end_step.mean(axis=1)
    near = np.nan_to_num(stats.tag_distance_m <= APPROACH_RADIUS_M).sum(axis=1) * 200.0
    return (steps + near).reshape(-1, tests).mean(axis=1)


def evolve_survivors(cooperative: bool, generations: int, run_seed: int) -> np.ndarray:
    m = load_map("downtown")
    ev = BatchEvaluator(m, cooperative=cooperative, evader_divisor=None)
    layout = layout_for(cooperative)
    opt = PaperGA(PaperGAParams(), layout.genome_length, layout.neuron_slices(), run_seed)
    state = opt.init()
    seeds = np.arange(4, dtype=np.uint64)
    for g in range(generations):
        pop = opt.ask(state)
        stats, _ = ev.evaluate(pop, seeds)
        f = survival_score(stats, len(seeds))
        state = opt.tell(state, f)
        print(
            f"  {layout.describe()} generation {g}: best {f.max():.0f} mean {f.mean():.0f} steps", flush=True
        )
    return opt.ask(state)


def main() -> None:
    OUT.mkdir(exist_ok=True)
    t0 = time.time()
    for cooperative, name in ((False, "downtown-7-15-2.npz"), (True, "downtown-9-18-2.npz")):
        pop = evolve_survivors(cooperative, generations=40, run_seed=2009)
        np.savez(OUT / name, population=pop)
        print(f"wrote {OUT / name} ({pop.shape[0]} genomes) after {time.time() - t0:.0f} s")


if __name__ == "__main__":
    main()
