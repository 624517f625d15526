"""Sweeps: every replication of a set of experiments at one budget, run as ordinary evolve runs.

A sweep is a list of ``RunSpec`` (experiment, budget, run seed, run directory). Each replication
is a normal ``evolve.trainer.Trainer`` run directory at ``OUT/<budget>/<experiment>/s<seed>/``
with run seeds 0 .. runs - 1, so ``mav-gs evolve --resume --out DIR`` and ``mav-gs replay DIR``
work on it as on any run. Running a sweep again skips finished runs (their files are not
touched), resumes unfinished ones from their latest checkpoint and starts the missing ones.
A run directory made with another config (another budget, an edited experiment file) is refused
before anything starts, naming the differing key.

Budgets (``budget_config``):

    paper   the experiment file as shipped (population 100; 2,500 / 5,000 / 2,000 generations;
            4 or 12 tests)
    short   population and tests as the paper's; generations = 10% of the paper's
            (prelim and A: 250, B and C: 500, D: 200)
    smoke   population 20 (paper GA: 4 parents x 5 copies; variant C: 1 elite + 18 pairs +
            1 immigrant), 3 generations, 2 tests (one inside the enclosure, one outside)

Order: seed-major (seed 0 of every experiment, then seed 1, ...), so a sweep stopped part-way
covers every experiment before it adds replications.

Backends: ``run_local`` (this module: in this process when ``processes == 1``, with numba using
every thread; else a pool of ``processes`` spawned processes with one numba thread each) and
``evolve.study.sweep_ray.run_ray``. Results never depend on the backend or the thread count: an
episode's result does not depend on its batch or thread, and a run is a pure function of
(config, run seed). After each run finishes, the worker writes the run's ``summary.json``
(``evolve.study.summary.ensure_summary``: the last generation and the best team re-flown on fresh
placements).

Recording: a run records evolution.rrd only when the caller hands the sweep a
``recorder_factory`` (``evolve.trainer.RecorderFactory``; ``mav-gs reproduce`` hands it
``ground_station``'s recorder): the study never imports ``ground_station`` or rerun. The factory
travels to spawned workers and Ray tasks by pickling, so it must be a module-level callable.
Progress is reported to any ``Progress`` (``evolve.study.progress.SweepProgress``).
"""

from __future__ import annotations

import ctypes
import multiprocessing as mp
import os
import signal
import sys
import time
import traceback
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from datetime import UTC
from pathlib import Path
from typing import TYPE_CHECKING, Any, Protocol

from evolve import run_dir as rd
from evolve.config import ExperimentConfig, list_experiments, load_experiment, with_overrides
from evolve.study.summary import DEFAULT_FRESH_EPISODES, ensure_summary

if TYPE_CHECKING:  # the trainer (numba kernels) is imported only where a run starts
    from evolve.trainer import RecorderFactory

BUDGETS = ("paper", "short", "smoke")
SHORT_FRACTION = 0.10
SMOKE_POPULATION = 20
SMOKE_GENERATIONS = 3
SMOKE_TESTS = 2

BUDGET_HELP = (
    "paper: the experiment files as shipped (population 100; 2,500 generations for prelim and A, "
    "5,000 for B and C, 2,000 for D; 4 tests, 12 for B and C). "
    "short: population and tests as the paper's, 10%% of its generations (250 / 500 / 200). "
    "smoke: population 20 (4 parents x 5 copies; C: 1 elite + 18 pairs + 1 immigrant), "
    "3 generations, 2 tests."
)


class SweepError(ValueError):
    """A sweep that cannot run as asked; the CLI prints it as one line (exit 2)."""

    user_facing = True


# ----------------------------------------------------------------------------------------------
# Budgets and the plan
# ----------------------------------------------------------------------------------------------
def budget_config(cfg: ExperimentConfig, budget: str, *, generations: int | None = None) -> ExperimentConfig:
    """``cfg`` at ``budget`` (module docstring); ``generations`` overrides the budget's count.
    The description says which budget it is, so every run's config.toml carries it."""
    if budget not in BUDGETS:
        raise SweepError(f"unknown budget {budget!r}; known: {', '.join(BUDGETS)}")
    paper_gens, paper_tests, paper_pop = cfg.budget.generations, cfg.budget.tests, cfg.ga.population
    over: dict[str, Any] = {}
    if budget == "short":
        over["generations"] = max(1, round(paper_gens * SHORT_FRACTION))
    elif budget == "smoke":
        over.update(generations=SMOKE_GENERATIONS, tests=SMOKE_TESTS, population=SMOKE_POPULATION)
        if cfg.optimizer is not None:
            pass  # an [optimizer] reads ga.population alone (docs/optimizers.md)
        elif cfg.ga.algorithm == "paper":
            over.update(parents=SMOKE_POPULATION // cfg.ga.copies)
        else:
            immigrants = max(1, round(cfg.ga.immigrants * SMOKE_POPULATION / cfg.ga.population))
            over.update(immigrants=immigrants, pairs=SMOKE_POPULATION - 1 - immigrants)
    if generations is not None:
        if generations < 1:
            raise SweepError(f"--generations must be >= 1, got {generations}")
        over["generations"] = int(generations)
    if budget != "paper" or generations is not None:
        out = with_overrides(cfg, **over)
        note = (
            f" [mav-gs reproduce budget '{budget}': population {out.ga.population}, "
            f"{out.budget.generations} generations, {out.budget.tests} tests; the paper's: "
            f"population {paper_pop}, {paper_gens} generations, {paper_tests} tests]"
        )
        return with_overrides(out, description=cfg.description + note)
    return cfg


@dataclass(frozen=True)
class RunSpec:
    """One replication: experiment ``cfg`` (already at its budget) with ``seed`` into ``run_dir``."""

    experiment: str
    budget: str
    seed: int
    run_dir: Path
    cfg: ExperimentConfig

    @property
    def label(self) -> str:
        return f"{self.experiment}/s{self.seed}"

    @property
    def episodes(self) -> int:
        """Episodes in the whole run: generations x population x tests."""
        return self.cfg.budget.generations * self.cfg.ga.population * self.cfg.budget.tests


def experiment_names(spec: str | Sequence[str] | None) -> list[str]:
    """'all' / None -> every shipped experiment; else a comma-separated list (or a sequence) of
    shipped names or .toml paths, checked (an unknown name is a clear error)."""
    if spec is None or spec == "all" or (not isinstance(spec, str) and list(spec) == ["all"]):
        return [name for name, _ in list_experiments()]
    items = spec.split(",") if isinstance(spec, str) else list(spec)
    names = [s.strip() for s in items if s.strip()]
    if not names:
        raise SweepError("--experiments is empty; give names separated by commas, or 'all'")
    for n in names:
        load_experiment(n)  # ConfigError names the unknown one
    return list(dict.fromkeys(names))


def budget_root(out: str | Path, budget: str) -> Path:
    return Path(out) / budget


def plan_sweep(
    experiments: Sequence[str], runs: int, budget: str, out: str | Path, *, generations: int | None = None
) -> list[RunSpec]:
    """The sweep's runs, seed-major, and a check that no existing run directory disagrees."""
    if runs < 1:
        raise SweepError(f"--runs must be >= 1, got {runs}")
    root = budget_root(out, budget)
    cfgs = {}
    for name in experiments:
        cfg = budget_config(load_experiment(name), budget, generations=generations)
        cfgs[cfg.name] = cfg
    specs = [
        RunSpec(name, budget, seed, root / name / f"s{seed}", cfg)
        for seed in range(runs)
        for name, cfg in cfgs.items()
    ]
    for s in specs:
        check_existing(s)
    return specs


def check_existing(spec: RunSpec) -> None:
    """Refuse a run directory that holds a run of another config or seed."""
    d = spec.run_dir
    if not rd.is_run_dir(d) or not (d / rd.CONFIG_FILE).is_file():
        return
    try:
        saved = rd.read_run_config(d)
    except rd.RunDirError as exc:
        raise SweepError(f"{d}: cannot read its config ({exc}); move it away or use another --out") from None
    diffs = rd.config_differences(saved, spec.cfg)
    if diffs:
        raise SweepError(
            f"{d} was made with a different config than budget '{spec.budget}' gives "
            f"({'; '.join(diffs[:3])}); move it away or use another --out"
        )
    meta = rd.read_run_json(d)
    if meta is not None and meta.get("run_seed") not in (None, spec.seed):
        raise SweepError(f"{d} holds run seed {meta.get('run_seed')}, not {spec.seed}")


SWEEP_LOG = "sweeps.jsonl"


# What decides a run's numbers: the packages and the project file. Results (committed run
# directories, sweeps.jsonl itself) change while a sweep runs and must not mark the code as changed.
CODE_PATHS = ("autopilot", "evolve", "sitl", "ground_station", "maps", "pyproject.toml")


def code_version(root: str | Path | None = None) -> dict[str, Any]:
    """The git commit of this code (or of the checkout at ``root``) and whether tracked files of
    ``CODE_PATHS`` differ from it (None outside git)."""
    import subprocess

    root = (
        Path(__file__).resolve().parents[2] if root is None else Path(root)
    )  # the checkout: evolve/study/..
    try:
        commit = subprocess.run(
            ["git", "rev-parse", "HEAD"], cwd=root, capture_output=True, text=True, timeout=10, check=True
        ).stdout.strip()
        dirty = subprocess.run(
            ["git", "status", "--porcelain", "--untracked-files=no", "--", *CODE_PATHS],
            cwd=root,
            capture_output=True,
            text=True,
            timeout=10,
            check=True,
        ).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return {"git_commit": None, "tracked_changes": None, "changes_scope": "code"}
    return {"git_commit": commit, "tracked_changes": bool(dirty), "changes_scope": "code"}


def log_sweep(root: Path, entry: dict[str, Any]) -> None:
    """Append one line to ``root/sweeps.jsonl``: which code ran which part of the sweep, when."""
    import json
    from datetime import datetime

    root.mkdir(parents=True, exist_ok=True)
    line = {"started_utc": datetime.now(UTC).isoformat(timespec="seconds"), **code_version(), **entry}
    with open(root / SWEEP_LOG, "a", encoding="utf-8") as fh:
        fh.write(json.dumps(line, sort_keys=True) + "\n")


def run_state(spec: RunSpec) -> str:
    """'finished', 'unfinished' (a run directory to resume) or 'new'."""
    d = spec.run_dir
    if rd.is_finished(d) and (d / rd.BEST_FILE).is_file():
        return "finished"
    return "unfinished" if rd.is_run_dir(d) else "new"


class Progress(Protocol):
    """What a backend tells a progress display (``evolve.study.progress.SweepProgress``)."""

    def poll(self) -> None: ...

    def run_finished(self) -> None: ...


# ----------------------------------------------------------------------------------------------
# One run (what every backend executes)
# ----------------------------------------------------------------------------------------------
def execute_run(
    spec: RunSpec,
    *,
    threads: int | None = None,
    recorder_factory: RecorderFactory | None = None,
    handle_sigint: bool = True,
    fresh_episodes: int | None = None,
) -> dict[str, Any]:
    """Run (or resume, or skip) one replication and write its summary.json; returns
    {label, status: finished|interrupted|skipped, generations_done, wall_s}. ``recorder_factory``
    None: no evolution.rrd."""
    if threads is not None:
        import numba

        numba.set_num_threads(max(1, min(int(threads), numba.config.NUMBA_NUM_THREADS)))
    from evolve.trainer import Trainer

    n_fresh = DEFAULT_FRESH_EPISODES if fresh_episodes is None else fresh_episodes
    t0 = time.perf_counter()
    state = run_state(spec)
    if state == "finished":
        ensure_summary(spec.run_dir, n_fresh)  # writes only if missing or stale
        return {
            "label": spec.label,
            "status": "skipped",
            "generations_done": spec.cfg.budget.generations,
            "wall_s": 0.0,
        }
    spec.run_dir.mkdir(parents=True, exist_ok=True)
    trainer = Trainer(
        spec.cfg,
        spec.seed,
        spec.run_dir,
        resume=state == "unfinished",
        recorder_factory=recorder_factory,
        handle_sigint=handle_sigint,
    )
    result = trainer.run()
    status = "finished" if result.finished else "interrupted"
    if result.finished:
        ensure_summary(spec.run_dir, n_fresh)
    return {
        "label": spec.label,
        "status": status,
        "generations_done": result.generations_done,
        "wall_s": time.perf_counter() - t0,
    }


# ----------------------------------------------------------------------------------------------
# The local backend
# ----------------------------------------------------------------------------------------------
@dataclass
class SweepResult:
    results: list[dict[str, Any]]
    interrupted: bool
    wall_s: float

    @property
    def failed(self) -> list[dict[str, Any]]:
        return [r for r in self.results if r["status"] == "failed"]


def _die_with_parent() -> None:
    """Linux: this process gets SIGKILL when the sweep process dies (kill -9 included), so no
    orphan keeps a run directory locked or writes to it after its sweep is gone."""
    try:
        libc = ctypes.CDLL("libc.so.6", use_errno=True)
        libc.prctl(1, signal.SIGKILL, 0, 0, 0)  # PR_SET_PDEATHSIG
    except OSError:
        pass


def _worker(
    spec: RunSpec,
    recorder_factory: RecorderFactory | None,
    fresh_episodes: int | None,
    queue: Any,
    parent: int,
) -> None:
    _die_with_parent()
    if os.getppid() != parent:  # the parent died before prctl
        os._exit(1)
    try:
        res = execute_run(
            spec,
            threads=1,
            recorder_factory=recorder_factory,
            handle_sigint=True,
            fresh_episodes=fresh_episodes,
        )
    except BaseException as exc:  # noqa: BLE001 - reported to the parent
        res = {
            "label": spec.label,
            "status": "failed",
            "error": "".join(traceback.format_exception_only(type(exc), exc)).strip(),
            "traceback": traceback.format_exc(),
        }
    queue.put(res)


def run_local(
    specs: Sequence[RunSpec],
    *,
    processes: int = 1,
    recorder_factory: RecorderFactory | None = None,
    fresh_episodes: int | None = None,
    progress: Progress | None = None,
    poll_s: float = 0.5,
) -> SweepResult:
    """Run ``specs`` here: in this process one after another (``processes == 1``; numba uses
    every thread), or ``processes`` at a time in spawned processes with one numba thread each.
    Ctrl-C: every running run finishes its generation and checkpoints; no new run starts."""
    t0 = time.perf_counter()
    results: list[dict[str, Any]] = []
    interrupted = False
    if processes <= 1:
        for spec in specs:
            if run_state(spec) == "finished":
                results.append(
                    execute_run(spec, recorder_factory=recorder_factory, fresh_episodes=fresh_episodes)
                )
                continue
            stop = _poll_during(spec, progress)
            try:
                res = execute_run(spec, recorder_factory=recorder_factory, fresh_episodes=fresh_episodes)
            except Exception as exc:  # noqa: BLE001 - one failed run is reported; the others go on
                res = {
                    "label": spec.label,
                    "status": "failed",
                    "error": "".join(traceback.format_exception_only(type(exc), exc)).strip(),
                }
            finally:
                stop()
            results.append(res)
            if progress is not None:
                progress.run_finished()
            if res["status"] == "interrupted":
                interrupted = True
                break
        return SweepResult(results, interrupted, time.perf_counter() - t0)

    ctx = mp.get_context("spawn")
    queue = ctx.Queue()
    pending = [s for s in specs]
    running: dict[str, Any] = {}
    stopping = False

    def on_sigint(signum: int, frame: Any) -> None:
        nonlocal stopping
        if stopping:
            raise KeyboardInterrupt
        stopping = True
        print(
            "\nmav-gs reproduce: finishing the running generations, then stopping (Ctrl-C again to abort)",
            file=sys.stderr,
            flush=True,
        )

    old = signal.signal(signal.SIGINT, on_sigint) if _main_thread() else None
    try:
        while pending or running:
            while pending and len(running) < processes and not stopping:
                spec = pending.pop(0)
                if run_state(spec) == "finished":
                    results.append(
                        execute_run(spec, recorder_factory=recorder_factory, fresh_episodes=fresh_episodes)
                    )
                    continue
                p = ctx.Process(
                    target=_worker,
                    args=(spec, recorder_factory, fresh_episodes, queue, os.getpid()),
                    name=f"sweep-{spec.label}",
                    daemon=True,
                )
                p.start()
                running[spec.label] = p
            if stopping and not running:
                break
            try:
                res = queue.get(timeout=poll_s)
            except Exception:  # noqa: BLE001 - queue.Empty
                res = None
            if res is not None:
                results.append(res)
                proc = running.pop(res["label"], None)
                if proc is not None:
                    proc.join(timeout=30)
                if res["status"] != "finished" and res["status"] != "skipped":
                    stopping = stopping or res["status"] == "interrupted"
                if progress is not None:
                    progress.run_finished()
            for label, proc in list(running.items()):  # a worker that died without reporting
                if not proc.is_alive() and proc.exitcode not in (0, None) and queue.empty():
                    running.pop(label)
                    results.append(
                        {
                            "label": label,
                            "status": "failed",
                            "error": f"worker exited with status {proc.exitcode}",
                        }
                    )
            if progress is not None:
                progress.poll()
    finally:
        if old is not None:
            signal.signal(signal.SIGINT, old)
    interrupted = stopping or any(r["status"] == "interrupted" for r in results)
    return SweepResult(results, interrupted, time.perf_counter() - t0)


def _main_thread() -> bool:
    import threading

    return threading.current_thread() is threading.main_thread()


def _poll_during(spec: RunSpec, progress: Progress | None) -> Callable[[], None]:
    """In-process runs: a thread that refreshes the bar between generations (the kernels hold
    the GIL, so it wakes when a generation ends)."""
    if progress is None:
        return lambda: None
    import threading

    done = threading.Event()

    def loop() -> None:
        while not done.wait(0.5):
            progress.poll()

    th = threading.Thread(target=loop, name="sweep-progress", daemon=True)
    th.start()

    def stop() -> None:
        done.set()
        th.join(timeout=5)

    return stop
