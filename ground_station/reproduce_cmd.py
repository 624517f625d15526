"""``mav-gs reproduce``: run the paper's experiments as a sweep of replications and report them.

    mav-gs reproduce [--experiments LIST|all] [--runs 10] [--budget paper|short|smoke]
                     [--backend local|ray] [--ray-address ADDR] [--out results/]
                     [--processes N] [--generations N] [--fresh-episodes 200]
                     [--no-record] [--report-only | --no-report] [--quiet]

Each replication is an ordinary evolve run directory, OUT/<budget>/<experiment>/s<seed>/, with
run seeds 0 .. runs-1 (``evolve.study.sweep``). Running the command again skips finished runs (their
files are left untouched), resumes unfinished ones from their latest checkpoint and starts the
rest; Ctrl-C lets every running run finish its generation and checkpoint. One progress bar covers
the whole sweep: episodes evaluated, runs done, agent-steps done, ETA.

Afterwards (unless --no-report) OUT/<budget>/ gets, built from every run directory there
(``evolve.study.report``): REPRODUCTION.md (each figure of the paper beside ours, mean +- 95% CI over
finished runs, n, budget, difference, and the best team on fresh placements), plots/*.png,
reproduction.rrd (the same curves for rerun) and flights/<experiment>/flight.rrd +
outcome.json (the best team of each experiment, flown), and OUT/REPRODUCTION.md indexes the
budgets' reports with their finished runs. --report-only rebuilds these without running anything.

Local backend: --processes 1 (default) runs the replications one after another in this process
with numba on every core; --processes N runs N at a time, one numba thread each. Ray backend:
a loopback-only local Ray instance with 2 CPUs (``evolve.study.sweep_ray``), or the cluster at
--ray-address. Results are identical across backends and process counts. Each run records its
evolution.rrd with ``evolution_recorder`` (the sweep is handed it: the study never imports
ground_station), unless --no-record.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from evolve.config import RUNS_MAX
from evolve.study.sweep import BUDGET_HELP, BUDGETS
from maps.files import atomic_write_bytes
from sitl.cli_help import FORMATTER, examples

DEFAULT_PROCESSES = 1
# Fresh episodes are evaluated in one batch, about 550 bytes each (evolve.config's memory bounds):
# a million is 0.55 GB, 5,000 times the default 200.
FRESH_EPISODES_MAX = 1_000_000


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "reproduce",
        help="reproduce the paper: sweep experiments x replications, report",
        description=__doc__,
        formatter_class=FORMATTER,
        epilog=examples(
            "mav-gs reproduce --budget smoke --runs 2 --experiments prelim-plain,A2",
            "mav-gs reproduce --budget short --runs 5 --processes 2",
            "mav-gs reproduce --budget paper --report-only   # rebuild results/paper/REPRODUCTION.md",
        ),
    )
    p.add_argument(
        "--experiments",
        default="all",
        metavar="LIST|all",
        help="comma-separated experiment names or .toml files (default: every shipped one)",
    )
    p.add_argument(
        "--runs",
        type=int,
        default=10,
        metavar="N",
        help="replications per experiment, run seeds 0..N-1 (default 10, the paper's)",
    )
    p.add_argument("--budget", choices=BUDGETS, default="paper", help=BUDGET_HELP + " Default: paper.")
    p.add_argument(
        "--backend", choices=("local", "ray"), default="local", help="local processes (default) or Ray tasks"
    )
    p.add_argument(
        "--ray-address",
        default=None,
        metavar="ADDR",
        help="join this Ray cluster instead of starting a local loopback-only instance",
    )
    p.add_argument(
        "--out",
        type=Path,
        default=Path("results"),
        metavar="DIR",
        help="results folder (default results/); runs go to DIR/<budget>/<experiment>/s<seed>/",
    )
    p.add_argument(
        "--processes",
        type=int,
        default=DEFAULT_PROCESSES,
        metavar="N",
        help="local backend: replications at a time (1: in this process, numba on every core; "
        f"N > 1: N processes with one numba thread each; default {DEFAULT_PROCESSES})",
    )
    p.add_argument(
        "--generations",
        type=int,
        default=None,
        metavar="N",
        help="override the budget's generations (quick checks; the runs' config records it)",
    )
    p.add_argument(
        "--fresh-episodes",
        type=int,
        default=None,
        metavar="N",
        help="episodes on fresh placements for each run's best team (default 200)",
    )
    p.add_argument("--no-record", action="store_true", help="no evolution.rrd in the run directories")
    g = p.add_mutually_exclusive_group()
    g.add_argument(
        "--report-only", action="store_true", help="only rebuild the report from the run directories"
    )
    g.add_argument("--no-report", action="store_true", help="run the sweep, write no report")
    p.add_argument("--quiet", "-q", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_reproduce)


def evolution_recorder(path: Path, map_data: Any, name: str, recording_id: str) -> Any:
    """The sweep's recorder factory (``evolve.trainer.RecorderFactory``): a run's evolution.rrd.
    Module-level, so that it pickles into the sweep's worker processes and Ray tasks."""
    from ground_station.recording import EvolutionRecorder

    return EvolutionRecorder(path, map_data, name, recording_id=recording_id)


def cmd_reproduce(args: argparse.Namespace) -> int:
    from evolve.study import sweep
    from evolve.study.fmt import format_steps
    from evolve.study.progress import SweepProgress
    from ground_station.errors import UserError

    if args.processes < 1:
        raise UserError(f"--processes must be >= 1, got {args.processes}")
    if args.ray_address is not None and args.backend != "ray":
        raise UserError("--ray-address needs --backend ray")
    if args.fresh_episodes is not None and not 1 <= args.fresh_episodes <= FRESH_EPISODES_MAX:
        raise UserError(f"--fresh-episodes must be in 1..{FRESH_EPISODES_MAX}, got {args.fresh_episodes}")
    if not 1 <= args.runs <= RUNS_MAX:
        raise UserError(f"--runs must be in 1..{RUNS_MAX} (the bound of budget.runs), got {args.runs}")
    root = sweep.budget_root(args.out, args.budget)
    status = 0
    if not args.report_only:
        names = sweep.experiment_names(args.experiments)
        specs = sweep.plan_sweep(names, args.runs, args.budget, args.out, generations=args.generations)
        todo = [s for s in specs if sweep.run_state(s) != "finished"]
        print(
            f"mav-gs reproduce: budget {args.budget}, {len(names)} experiments x {args.runs} runs = {len(specs)} "
            f"runs ({len(specs) - len(todo)} already finished) into {root}/",
            file=sys.stderr,
        )
        if todo:
            sweep.log_sweep(
                root,
                {
                    "backend": args.backend,
                    "processes": args.processes,
                    "runs": args.runs,
                    "experiments": names,
                    "to_run": [s.label for s in todo],
                    "argv": sys.argv[1:],
                },
            )
        progress = SweepProgress(specs, quiet=args.quiet)
        recorder = None if args.no_record else evolution_recorder
        try:
            if args.backend == "ray":
                from evolve.study.sweep_ray import run_ray

                result = run_ray(
                    specs,
                    address=args.ray_address,
                    recorder_factory=recorder,
                    fresh_episodes=args.fresh_episodes,
                    progress=progress,
                )
            else:
                result = sweep.run_local(
                    specs,
                    processes=args.processes,
                    recorder_factory=recorder,
                    fresh_episodes=args.fresh_episodes,
                    progress=progress,
                )
        finally:
            progress.close()
        for r in result.failed:
            print(f"mav-gs reproduce: {r['label']} failed: {r.get('error')}", file=sys.stderr)
        done = sum(1 for s in specs if sweep.run_state(s) == "finished")
        print(
            f"mav-gs reproduce: {done}/{len(specs)} runs finished ({result.wall_s:.1f} s this session, "
            f"{format_steps(progress.agent_steps)} agent-steps in the run directories)",
            file=sys.stderr,
        )
        if result.interrupted:
            print("mav-gs reproduce: stopped; run the same command again to continue", file=sys.stderr)
            status = 130
        elif result.failed:
            status = 1
    if not args.no_report and status != 130:
        report_path = write_report(root, args.budget, fresh_episodes=args.fresh_episodes)
        from evolve.study.report import write_index

        print(f"report: {report_path} (index of every budget: {write_index(args.out)})")
    return status


def write_report(root: Path, budget: str, *, fresh_episodes: int | None = None) -> Path:
    """REPRODUCTION.md, plots, reproduction.rrd and the best flights of ``root`` = OUT/<budget>."""
    from evolve.study import report
    from evolve.study.runs import collect_runs
    from evolve.study.summary import DEFAULT_FRESH_EPISODES

    n_fresh = DEFAULT_FRESH_EPISODES if fresh_episodes is None else fresh_episodes
    runs = collect_runs(root, fresh_episodes=n_fresh)
    flights = write_flights(root, runs)
    if runs:
        from ground_station.errors import recording_write

        with recording_write(root / "reproduction.rrd"):
            write_reproduction_rrd(root / "reproduction.rrd", runs)
    rep = report.build_report(root, budget=budget, fresh_episodes=n_fresh, flights=flights)
    return rep.path


def write_flights(root: Path, runs: Mapping[str, Sequence]) -> dict[str, Path]:
    """flights/<experiment>/flight.rrd and outcome.json for the best run of each experiment."""
    from evolve.study.flights import best_flight, best_run
    from ground_station.errors import recording_write
    from ground_station.recording import write_flight_rrd
    from ground_station.replay_cmd import outcome_text
    from maps.files import atomic_write_text

    out: dict[str, Path] = {}
    for exp, recs in runs.items():
        best = best_run(recs)
        if best is None:
            continue
        map_data, trace, outcome = best_flight(best)
        d = root / "flights" / exp
        d.mkdir(parents=True, exist_ok=True)
        atomic_write_text(d / "outcome.json", outcome_text(outcome), durable=False)
        with recording_write(d / "flight.rrd"):
            out[exp] = write_flight_rrd(
                d / "flight.rrd",
                map_data,
                trace,
                0,
                outcome,
                recording_name=f"{exp}: best team (run s{best.seed}), fresh placement",
                recording_id=f"mavswarm-reproduce-flight-{exp}",
            )
    return out


def write_reproduction_rrd(path: Path, runs: Mapping[str, Sequence]) -> Path:
    """Rerun recording of the sweep's curves on a ``generation`` timeline:
    ``reproduction/<exp>/mean/<column>`` (mean over finished runs), ``reproduction/<exp>/runs/s<seed>/<column>``
    and ``reproduction/<exp>/paper/<column>`` (the paper's value, flat). File only; nothing served."""

    import numpy as np
    import rerun as rr
    import rerun.blueprint as rrb

    from evolve.study.paper import PAPER_FIGURES
    from evolve.study.readings import curves

    columns = ("fitness_mean", "fitness_max", "success_pct", "hit_pct", "approach_pct")
    rec = rr.RecordingStream(
        "mavswarm", recording_id=f"mavswarm-reproduce-{path.parent.name}", send_properties=False
    )
    rec.set_log_time_enabled(False)
    rec.set_log_tick_enabled(False)
    views = []
    try:
        # In memory, then written by maps.files: the SDK's file sink can hang on a full disk
        # (ground_station.recording._memory_sink says more).
        mem = rec.memory_recording()
        rec.send_recording_name(f"reproduction ({path.parent.name})")

        sent: list[str] = []  # the entities logged: a view lists its own (rerun allows `**` only at the end)

        def send(entity: str, x: np.ndarray, y: np.ndarray, name: str) -> None:
            ok = np.isfinite(y)
            if not ok.any():
                return
            sent.append(entity)
            rec.log(entity, rr.SeriesLines(names=name), static=True)
            rec.send_columns(
                entity,
                indexes=[rr.TimeColumn("generation", sequence=x[ok].astype(np.int64))],
                columns=rr.Scalars.columns(scalars=y[ok]),
            )

        for exp, recs in runs.items():
            done = [r for r in recs if r.finished]
            if not done:
                continue
            for col in columns:
                if col not in done[0].rows[0]:
                    continue
                x, m, _, _ = curves(done, col)
                send(f"reproduction/{exp}/mean/{col}", x, m, f"{col} (mean of {len(done)})")
                for r in done:
                    y = np.array([row[col] for row in r.rows], dtype=np.float64)
                    send(f"reproduction/{exp}/runs/s{r.seed}/{col}", np.arange(y.size), y, f"{col} s{r.seed}")
                for fig in PAPER_FIGURES:
                    if fig.experiment == exp and fig.column == col and fig.paper is not None and x.size:
                        send(
                            f"reproduction/{exp}/paper/{col}",
                            np.array([0, x[-1]]),
                            np.array([fig.paper, fig.paper], dtype=np.float64),
                            f"paper {col}",
                        )
            views.append(
                rrb.Vertical(
                    rrb.TimeSeriesView(
                        origin=f"reproduction/{exp}",
                        name=f"{exp}: fitness",
                        contents=_entities(sent, exp, ("fitness_mean", "fitness_max")),
                    ),
                    rrb.TimeSeriesView(
                        origin=f"reproduction/{exp}",
                        name=f"{exp}: % of tests",
                        contents=_entities(sent, exp, ("success_pct", "hit_pct", "approach_pct")),
                    ),
                    name=exp,
                )
            )
        if views:
            rec.send_blueprint(rrb.Blueprint(rrb.Tabs(*views), collapse_panels=False))
        rec.flush()
        data = mem.drain_as_bytes()
    finally:
        rec.disconnect()
    atomic_write_bytes(path, data, durable=False)
    return path


def _entities(sent: list[str], exp: str, columns: tuple[str, ...]) -> list[str]:
    """The view contents that show ``columns`` of experiment ``exp``: each logged entity by path."""
    prefix = f"reproduction/{exp}/"
    return [f"+ {e}" for e in sent if e.startswith(prefix) and e.rsplit("/", 1)[1] in columns]
