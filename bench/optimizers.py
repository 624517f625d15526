"""Which search should I use here? Every optimizer on the same experiments at equal episode budgets.

For each experiment (default: prelim-downtown, A2, B-fixed, B-evader) and each optimizer (the
paper's GA as the baseline, then every ``[optimizer]`` of ``evolve/experiments/optimizers/``
with its hyper-parameters as frozen there), ``--runs`` runs (seeds 0 .. runs-1) each get the same
budget in episodes (teams x tests): by default the study's short budget of the experiment (the
paper's population and tests, 10 % of its generations), so an optimizer with a population P gets
episodes / (P x tests) generations. An optimizer's run is the experiment's world, network,
fitness and tests with the optimizer file's ``[optimizer]`` and ``ga.population``.

After each run its best-ever team (``best_ever.npz``, ``OptState.best_genome``: the best single
score of the run) is re-scored on one held-out seed range shared by every run (``HELD_OUT_RUN_SEED``, which no
training run uses). The report (``OUT/optimizers.md``), per experiment, one row per optimizer:

- runs that reached the paper's figure (the population-mean success %, as the paper's tables
  give it, in some generation): k of n, and the median episodes they needed; else the best
  population-mean success % reached (mean over runs);
- the best-ever team's held-out success %: mean over runs with a 95 % t-interval, and the
  pooled Wilson 95 % interval over all held-out episodes of all runs;
- runs of fitness (2) that ended at the tag-at-once optimum (docs/MODEL.md, "Readings of a run":
  the last generation's mean episode shorter than ``TAG_AT_ONCE_STEPS``): k of n; such a run is
  fast, its episodes end within the first steps;
- wall time per run (median).

Runs resume where they stopped (``--resume`` of each run directory); finished runs are read,
not flown again. Do not run the full comparison on a busy machine: it is a sweep (4 experiments
x 5 optimizers x 5 runs). ``--episodes`` and ``--held-out`` shrink it to a smoke test::

    python bench/optimizers.py --out runs/optimizers                  # the comparison
    python bench/optimizers.py --out /tmp/cmp --experiments prelim-plain --runs 2 --episodes 400 --held-out 20
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from autopilot.genome_file import load_genome
from evolve import run_dir as rd
from evolve.config import (
    ExperimentConfig,
    experiment_from_dict,
    list_optimizer_experiments,
    load_experiment,
    to_dict,
    with_overrides,
)
from evolve.fitness import team_summary
from evolve.seeds import episode_seeds
from evolve.study.paper import PAPER_FIGURES
from evolve.study.readings import TAG_AT_ONCE_STEPS
from evolve.study.stats import Estimate, wilson
from evolve.trainer import Trainer, build_parts
from maps.files import atomic_write_text

EXPERIMENTS = ("prelim-downtown", "A2", "B-fixed", "B-evader")
HELD_OUT_RUN_SEED = 1_000_000_007  # the held-out placements' seed range: no training run uses it
HELD_OUT_EPISODES = 1_000
SHORT_FRACTION = 10  # the study's short budget: 1/10 of the paper's generations
GA = "ga"


def optimizer_files() -> dict[str, ExperimentConfig]:
    """``[optimizer]`` name -> its shipped prelim-plain file (the frozen hyper-parameters)."""
    out = {}
    for stem, _ in list_optimizer_experiments():
        cfg = load_experiment(stem)
        assert cfg.optimizer is not None
        out[cfg.optimizer.name] = cfg
    return out


def short_episodes(base: ExperimentConfig) -> int:
    """The short budget of an experiment of the paper, in episodes."""
    return base.budget.generations // SHORT_FRACTION * base.ga.population * base.budget.tests


def compose(
    base: ExperimentConfig, optimizer: str, episodes: int, files: dict[str, ExperimentConfig]
) -> ExperimentConfig:
    """``base`` flown by ``optimizer`` ("ga": the paper's GA of ``base``) for ``episodes`` episodes."""
    tests = base.budget.tests
    if optimizer == GA:
        cfg = base
    else:
        opt = files[optimizer]
        data = to_dict(base)
        data["name"] = f"{base.name}-{optimizer.replace('_', '-')}"
        data["description"] = (
            f"{base.name} flown by {optimizer} (bench/optimizers.py; hyper-parameters of {opt.name})"
        )
        data["ga"] = {"population": opt.ga.population}
        data["optimizer"] = to_dict(opt)["optimizer"]
        cfg = experiment_from_dict(data, source=f"{base.name} x {opt.name}")
    generations = episodes // (cfg.ga.population * tests)
    if generations < 1:
        raise SystemExit(
            f"--episodes {episodes} is less than one generation of {optimizer} ({cfg.ga.population} x {tests})"
        )
    return with_overrides(
        cfg, generations=generations, checkpoint_every=max(1, generations // 10), flights_every=0
    )


def paper_success(experiment: str) -> float | None:
    """The paper's population-mean success % of an experiment (None if it gives none)."""
    for f in PAPER_FIGURES:
        if f.experiment == experiment and f.column == "success_pct":
            return f.paper
    return None


@dataclass
class RunOutcome:
    episodes_to_paper: int | None  # episodes until the population-mean success first met the paper
    best_success_pct: float  # the best population-mean success % of any generation
    held_out_successes: int
    held_out_episodes: int
    wall_s: float
    last_steps_mean: float  # the last generation's mean episode length, steps (history.csv steps_mean)


def fly_run(cfg: ExperimentConfig, seed: int, out: Path, held_out: int, target: float | None) -> RunOutcome:
    t0 = time.perf_counter()
    if not rd.is_finished(out):  # a finished run is read, not flown again (it needs no checkpoint)
        Trainer(cfg, seed, out, resume=rd.is_run_dir(out), handle_sigint=False).run()
    wall = time.perf_counter() - t0
    meta = rd.read_run_json(out) or {}
    wall = sum(s.get("wall_s", 0.0) for s in meta.get("sessions", [])) or wall
    history = rd.read_history(out / rd.HISTORY_FILE)
    per_gen = cfg.ga.population * cfg.budget.tests
    reach = next(
        (i for i, r in enumerate(history) if target is not None and r["success_pct"] >= target), None
    )
    best_ever = load_genome(out / rd.BEST_EVER_FILE).genome  # the optimizer's best-ever team
    parts = build_parts(cfg, seed)
    seeds = episode_seeds(HELD_OUT_RUN_SEED, 0, held_out)
    stats, _ = parts.evaluator.evaluate(np.asarray(best_ever, np.float64)[None, :], seeds)
    success = float(team_summary(stats, held_out)["success_pct"][0])
    return RunOutcome(
        None if reach is None else (reach + 1) * per_gen,
        max(r["success_pct"] for r in history),
        round(success * held_out / 100),
        held_out,
        wall,
        float(history[-1]["steps_mean"]),
    )


def report(
    results: dict[str, dict[str, list[RunOutcome]]], episodes: dict[str, int], cooperative: dict[str, bool]
) -> str:
    lines = [
        "## Optimizers at equal episode budgets",
        "",
        "Generated by `bench/optimizers.py`. Per run: the episodes (teams x tests) until the population-mean "
        "success % first met the paper's figure; the best-ever team re-scored on held-out placements "
        f"(run seed {HELD_OUT_RUN_SEED}, shared by every run). Success: mean over runs with a 95 % t-interval, "
        "and the pooled Wilson 95 % interval over every held-out episode. Tag at once: runs of fitness (2) "
        f"whose last generation's mean episode was shorter than {TAG_AT_ONCE_STEPS} steps (docs/MODEL.md).",
    ]
    for exp, by_opt in results.items():
        target = paper_success(exp)
        lines += [
            "",
            f"### {exp}: {episodes[exp]:,} episodes per run, paper's figure {target if target is not None else 'none'} %",
            "",
            "| optimizer | runs reaching the paper | median episodes to reach (else best pop. success %) "
            "| held-out success % (mean ± t95) | pooled Wilson 95 % | ended at tag at once | wall s per run (median) |",
            "| --- | --- | --- | --- | --- | --- | --- |",
        ]
        for opt, runs in by_opt.items():
            reached = [r.episodes_to_paper for r in runs if r.episodes_to_paper is not None]
            if reached:
                speed = f"{statistics.median(reached):,.0f}"
            else:
                speed = f"({np.mean([r.best_success_pct for r in runs]):.1f} %)"
            est = Estimate.of([100 * r.held_out_successes / r.held_out_episodes for r in runs])
            k, n = sum(r.held_out_successes for r in runs), sum(r.held_out_episodes for r in runs)
            lo, hi = wilson(k, n)
            label = "paper GA (baseline)" if opt == GA else opt
            stuck = sum(r.last_steps_mean < TAG_AT_ONCE_STEPS for r in runs)
            at_once = f"{stuck} of {len(runs)}" if cooperative[exp] else "–"
            lines.append(
                f"| {label} | {len(reached)} of {len(runs)} | {speed} | {est.text(1)} | {lo:.1f}–{hi:.1f} | {at_once} "
                f"| {statistics.median(r.wall_s for r in runs):.1f} |"
            )
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> str:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", required=True, type=Path, help="folder of the runs and of optimizers.md")
    ap.add_argument("--experiments", default=",".join(EXPERIMENTS), help="comma-separated experiments")
    ap.add_argument(
        "--optimizers", default=None, help=f"comma-separated: {GA} and [optimizer] names (default all)"
    )
    ap.add_argument("--runs", type=int, default=5, help="runs per optimizer and experiment (seeds 0..runs-1)")
    ap.add_argument("--episodes", type=int, default=None, help="episodes per run (default: the short budget)")
    ap.add_argument(
        "--held-out", type=int, default=HELD_OUT_EPISODES, help="held-out placements per best team"
    )
    args = ap.parse_args(argv)
    files = optimizer_files()
    names = [GA, *files] if args.optimizers is None else args.optimizers.split(",")
    unknown = [n for n in names if n != GA and n not in files]
    if unknown or args.runs < 1 or args.held_out < 1:
        raise SystemExit(
            f"bench/optimizers.py: unknown optimizer {unknown} (known: {GA}, {', '.join(files)})"
            if unknown
            else "bench/optimizers.py: --runs and --held-out must be >= 1"
        )
    results: dict[str, dict[str, list[RunOutcome]]] = {}
    episodes: dict[str, int] = {}
    cooperative: dict[str, bool] = {}  # fitness (2): the tag-at-once reading applies
    for exp in args.experiments.split(","):
        base = load_experiment(exp)
        cooperative[exp] = base.fitness.kind == "cooperative"
        episodes[exp] = args.episodes or short_episodes(base)
        results[exp] = {}
        for opt in names:
            cfg = compose(base, opt, episodes[exp], files)
            results[exp][opt] = [
                fly_run(cfg, seed, args.out / exp / opt / f"s{seed}", args.held_out, paper_success(exp))
                for seed in range(args.runs)
            ]
            print(f"{exp} {opt}: {args.runs} runs done", file=sys.stderr, flush=True)
    text = report(results, episodes, cooperative)
    args.out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(args.out / "optimizers.md", text)
    return text


if __name__ == "__main__":
    print(main())
