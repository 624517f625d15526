"""Benchmark of evolution runs: wall time per generation, the GA's share, checkpoint cost, and the
projected time of one paper-budget run of every shipped experiment.

For A5 and B-fixed at the paper's population (100), the real trainer (``evolve.trainer.Trainer``,
with the rerun recorder) runs the first generations of a run, checkpointing after every
generation so that one checkpoint's cost is measured; the GA's share is (ask + tell) / generation.
Early generations are random teams that crash within tens of steps, so the same experiments are
also timed on "evolved-looking" populations (bench/genomes, teams that fly long; see
bench/make_genomes.py), evaluated and told exactly as the trainer does.

Projections (one run = the experiment's budget.generations at its population and tests):
  early     measured seconds per generation of the first generations, times the budget;
  evolved   seconds per agent-step measured on the evolved-looking population, times its
            agent-steps per generation, times the budget;
  ceiling   every MAV of every episode flies its whole energy (2,336 steps), at the evolved
            seconds per agent-step: no run can take longer on this machine.
They are projections from a few generations: late generations' episodes are longer than the
first ones (teams survive) or shorter (teams capture quickly); the truth lies between early and
ceiling and is probably near "evolved".

    python bench/evolution.py            # ~1-3 minutes on 2 cores
    python bench/evolution.py --quick    # fewer generations
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

import numba  # noqa: E402

from bench.baseline.evaluator import BatchEvaluator as BaselineEvaluator  # noqa: E402
from bench.world import same_stats  # noqa: E402
from evolve import run_dir as rd  # noqa: E402
from evolve.config import list_experiments, load_experiment, with_overrides  # noqa: E402
from evolve.opt_state import OptState  # noqa: E402
from evolve.trainer import Trainer, build_parts, evaluate_generation, history_row  # noqa: E402
from sitl.params import ENERGY_PER_STEP, ENERGY_START  # noqa: E402

GENOMES = ROOT / "bench" / "genomes"
FULL_FLIGHT_STEPS = int((ENERGY_START - ENERGY_PER_STEP) // ENERGY_PER_STEP) + 1  # 2336


def _recorder_factory():
    from ground_station.recording import EvolutionRecorder

    def make(path, map_data, name, recording_id):
        return EvolutionRecorder(path, map_data, name, recording_id=recording_id)

    return make


def trainer_generations(name: str, generations: int) -> dict:
    """Run the first ``generations`` of experiment ``name`` with the real trainer, a checkpoint
    after every generation. Returns per-generation means (s) of each part."""
    cfg = with_overrides(load_experiment(name), generations=generations, checkpoint_every=1)
    with tempfile.TemporaryDirectory() as tmp:
        res = Trainer(
            cfg, 0, Path(tmp) / "run", recorder_factory=_recorder_factory(), handle_sigint=False
        ).run()
        ckpt_bytes = rd.checkpoint_path(Path(tmp) / "run", generations).stat().st_size
    t = res.timings
    n = t.generations
    return {
        "gen_s": (t.total_s - t.checkpoint_s) / n,
        "ga_s": t.ga_s / n,
        "eval_s": t.evaluate_s / n,
        "history_s": t.history_s / n,
        "record_s": t.record_s / n,
        "checkpoint_s": t.checkpoint_s / n,
        "agent_steps": t.agent_steps / n,
        "ckpt_bytes": ckpt_bytes,
    }


def evolved_population(cooperative: bool, hidden: int) -> np.ndarray | None:
    name = "downtown-9-18-2.npz" if cooperative else "downtown-7-15-2.npz"
    path = GENOMES / name
    if not path.is_file():
        return None
    pop = np.load(path)["population"]
    want = hidden * ((9 if cooperative else 7) + 1) + 2 * (hidden + 1)
    return pop if pop.shape[1] == want else None


def loop_generations(
    name: str, generations: int, population: np.ndarray | None, baseline: bool = False
) -> dict | None:
    """The trainer's per-generation work (evaluate, fitness, tell, history row) on ``population``
    (None: the run's own first generations), without files. Per-generation means. ``baseline``:
    each generation is also flown by ``bench/baseline`` (the kernel before issue 18; one map),
    timed right after, and its outcomes compared ("base_eval_s", "equal")."""
    cfg = load_experiment(name)
    parts = build_parts(cfg, 0)
    ev = parts.evaluator
    base = (
        BaselineEvaluator(ev.world, n_hidden=cfg.network.hidden, controller=ev.controller)
        if baseline
        else None
    )
    state = parts.optimizer.init()
    if population is not None:
        if population.shape != state.population.shape:
            return None
        state = OptState(
            population=population.copy(),
            fitness=state.fitness,
            generation=0,
            best_genome=state.best_genome,
            best_fitness=state.best_fitness,
            nan_count=0,
        )
    evaluate_generation(parts, state)  # numba's cache load and first-call costs stay out
    tot = {"gen_s": 0.0, "ga_s": 0.0, "eval_s": 0.0, "agent_steps": 0.0, "base_eval_s": 0.0}
    equal = True
    if base is not None:
        base.evaluate(population[:1], np.arange(1, dtype=np.uint64))  # its first-call costs stay out
    for _ in range(generations):
        t0 = time.perf_counter()
        res = evaluate_generation(parts, state)
        t1 = time.perf_counter()
        b_s = 0.0  # the baseline's time is no part of the generation's
        if base is not None:
            b0 = time.perf_counter()
            base_stats, _ = base.evaluate(res.genomes, res.seeds)
            b_s = time.perf_counter() - b0
            tot["base_eval_s"] += b_s
            equal = equal and same_stats(res.stats, base_stats)
            t1 += b_s

        state = parts.optimizer.tell(state, res.fitness)
        t2 = time.perf_counter()
        row = history_row(parts, res, state.best_fitness)
        t3 = time.perf_counter()
        tot["gen_s"] += t3 - t0 - b_s
        tot["ga_s"] += res.ask_s + (t2 - t1)
        tot["eval_s"] += res.evaluate_s
        tot["agent_steps"] += row["agent_steps"]
    return {**{k: v / generations for k, v in tot.items()}, "equal": equal}


def fmt_h(seconds: float) -> str:
    return f"{seconds / 3600:8.2f} h"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="fewer generations per measurement")
    args = ap.parse_args(argv)
    n_trainer = 4 if args.quick else 8
    n_loop = 2 if args.quick else 3
    print(f"host: {os.cpu_count()} CPUs; numba threads: {numba.get_num_threads()}")

    print("\n== Trainer, first generations (population 100, rerun recorder on, checkpoint every generation;")
    print("   'rec ms' includes re-flying and logging the best team at generation 0 and at the last one)")
    print(
        f"{'experiment':<10} {'s/gen':>8} {'GA %':>6} {'eval %':>7} {'hist ms':>8} {'rec ms':>7} {'ckpt ms':>8} "
        f"{'ckpt KiB':>8} {'ckpt % at K':>12} {'agent-steps/gen':>16}"
    )
    detail = {}
    for name in ("A5", "B-fixed"):
        trainer_generations(name, 1)  # warm-up (JIT cache, map, recorder)
        m = trainer_generations(name, n_trainer)
        k = load_experiment(name).record.checkpoint_every
        ckpt_pct = 100.0 * m["checkpoint_s"] / (k * m["gen_s"]) if k else 0.0
        detail[name] = m
        print(
            f"{name:<10} {m['gen_s']:8.4f} {100 * m['ga_s'] / m['gen_s']:6.2f} {100 * m['eval_s'] / m['gen_s']:7.1f} "
            f"{1000 * m['history_s']:8.2f} {1000 * m['record_s']:7.2f} {1000 * m['checkpoint_s']:8.2f} {m['ckpt_bytes'] / 1024:8.1f} {ckpt_pct:9.3f} K={k:<2} "
            f"{m['agent_steps']:16,.0f}"
        )

    print("\n== Per-generation loop on evolved-looking populations (bench/genomes: teams that fly long)")
    print(
        f"{'experiment':<10} {'s/gen':>8} {'GA %':>6} {'agent-steps/gen':>16} {'agent-steps/s':>14} "
        f"{'ckpt % at K':>12} {'baseline eval':>14} {'outcomes':>9}"
    )
    unequal = []
    for name in ("A5", "B-fixed"):
        cfg = load_experiment(name)
        m = loop_generations(
            name, n_loop, evolved_population(cfg.world.cooperative, cfg.network.hidden), baseline=True
        )
        if m is None:
            print(f"{name:<10} (no bench/genomes population of this layout; run bench/make_genomes.py)")
            continue
        k = cfg.record.checkpoint_every
        ckpt_pct = 100.0 * detail[name]["checkpoint_s"] / (k * m["gen_s"]) if k else 0.0
        print(
            f"{name:<10} {m['gen_s']:8.4f} {100 * m['ga_s'] / m['gen_s']:6.3f} {m['agent_steps']:16,.0f} "
            f"{m['agent_steps'] / m['eval_s']:14,.0f} {ckpt_pct:9.3f} K={k} "
            f"{m['base_eval_s'] / m['eval_s']:12.2f}x {'equal' if m['equal'] else 'DIFFER':>9}"
        )
        if not m["equal"]:
            unequal.append(name)

    print(
        "\n== Projected wall time of ONE paper-budget run (projection from early generations; see docstring)"
    )
    print(
        f"{'experiment':<16} {'gens':>5} {'pop x tests':>11} {'early s/gen':>11} {'early':>11} "
        f"{'evolved':>11} {'ceiling':>11}   (x runs for the whole experiment)"
    )
    for name, _ in list_experiments():
        cfg = load_experiment(name)
        gens, pop, tests = cfg.budget.generations, cfg.ga.population, cfg.budget.tests
        early = loop_generations(name, n_loop, None)
        evolved = loop_generations(
            name, n_loop, evolved_population(cfg.world.cooperative, cfg.network.hidden)
        )
        s_per_step = (evolved or early)["eval_s"] / max((evolved or early)["agent_steps"], 1.0)
        overhead = (evolved or early)["gen_s"] - (evolved or early)["eval_s"]
        ceiling_steps = pop * tests * 4 * FULL_FLIGHT_STEPS
        evolved_s = gens * evolved["gen_s"] if evolved else float("nan")
        ceiling_s = gens * (ceiling_steps * s_per_step + overhead)
        print(
            f"{name:<16} {gens:5d} {pop:5d} x {tests:<3d} {early['gen_s']:11.4f} {fmt_h(gens * early['gen_s']):>11} "
            f"{fmt_h(evolved_s):>11} {fmt_h(ceiling_s):>11}   runs={cfg.budget.runs}"
        )
    if unequal:
        print(f"MISMATCH against the baseline kernel in: {unequal}")
    return 1 if unequal else 0


if __name__ == "__main__":
    sys.exit(main())
