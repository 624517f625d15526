"""The evolution loop of one run: ask -> evaluate -> fitness -> tell, and the run directory's files.

The loop only wires the parts (after EvoJAX's trainer; built by ``evolve.generation``): the
optimizer (``evolve.optimizers``), the batch evaluator (``evolve.evaluator``), the fitness formula
(``evolve.fitness``) and the episode seeds (``evolve.seeds``). Everyone in generation g is
scored on the same ``tests`` episodes, seeded by ``episode_seeds(run_seed, g, tests)``. Fitness
is higher-is-better.

Per generation g, in this order: evaluate the population of g; ``tell`` (population of g + 1);
append g's row to history.csv (``evolve.history_file``); log the row (and, every
``record.flights_every`` generations and at the last one, the best team's flight on test 0) to
the recording; every ``record.checkpoint_every`` generations and at the end, write
``checkpoints/gen-(g+1).npz``,
best.npz and run.json (``evolve.run_records``). The files and their guarantees are described in
``evolve.run_dir``.

Resume (``resume=True``) loads the latest checkpoint whose history.csv prefix is intact,
truncates history.csv to it and recomputes from there: the generations after the checkpoint are
recomputed identically, so history.csv and best.npz end byte-identical to an uninterrupted run.
The recording is rebuilt from the kept history rows and re-simulated flights (each recorder
writes a fresh file). A finished run is refused unless ``force``; a resume whose config or seed
differs from the run's is refused, naming the differing key.

Extension (``resume=True`` with a config whose only difference is a larger
``budget.generations``): the run continues to the new budget, and its files end byte-identical
to a run started with it (``evolve.run_open``; docs/workflow.md says what "exactly" covers).
best_ever.npz, written beside best.npz at every checkpoint, is the optimizer's best-ever team; its
generation is tracked as the optimizer improves and, on resume, found in the kept history rows.
Before anything is created, the map is loaded and the controller made (``evolve.run_open``), so a
bad input leaves no run directory; a map file is copied into the run directory (``run_form``).

The recording is optional and injected (``recorder_factory``, ``evolve.run_types``; e.g.
``ground_station.recording.EvolutionRecorder``): ``evolve`` never imports ``ground_station``.

SIGINT (Ctrl-C) while ``run`` is active in the main thread (``evolve.run_guard``, which also
holds the run directory's lock): the current generation is finished, a checkpoint written, and
``run`` returns with ``interrupted=True`` (the CLI exits 130). A second Ctrl-C raises KeyboardInterrupt at once; the files are still consistent (all writes are atomic
or appends that a resume truncates).

A write the system refuses (a full disk, a read-only file system) raises an OSError that names
the file, and leaves the files as a kill would: consistent, and resumable once there is room
(``--resume`` truncates a torn history line and recomputes from the last checkpoint).

This module keeps exporting the names of the parts it wires (``build_parts``,
``evaluate_generation``, ``GenerationResult``, ``RecorderFactory``, ...) for their importers.
"""

from __future__ import annotations

import contextlib
import math
import os
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from evolve import provenance as pv
from evolve import run_dir as rd
from evolve.config import ExperimentConfig
from evolve.descriptors import team_descriptors
from evolve.generation import (
    GenerationResult,
    Parts,
    build_parts,
    evaluate_generation,
    fly_best,
    history_row,
    make_optimizer,
)
from evolve.history_file import history_errors, open_history
from evolve.opt_state import OptState
from evolve.run_guard import dir_lock, sigint_guard
from evolve.run_open import RunOpening
from evolve.run_records import best_ever_generation, write_best, write_best_ever
from evolve.run_types import ProgressFn, Recorder, RecorderFactory, RunResult, Timings
from maps.mapdata import MapData

__all__ = [
    "GenerationResult",
    "Parts",
    "ProgressFn",
    "Recorder",
    "RecorderFactory",
    "RunResult",
    "Timings",
    "Trainer",
    "best_ever_generation",
    "build_parts",
    "evaluate_generation",
    "fly_best",
    "history_row",
    "make_optimizer",
]

_utc_now = pv.utc_now


class Trainer(RunOpening):
    """One run of ``cfg`` with ``run_seed`` into ``run_dir``; call ``run()`` once.

    resume: continue the run in run_dir (its config and seed must match).
    force: replace whatever run is in run_dir.
    recorder_factory: makes the evolution.rrd recorder; None records nothing.
    on_start(generation): called once with the first generation this session computes.
    on_generation(row, timings): called after every generation (progress bars).
    on_result(result): called with every evaluated ``GenerationResult`` (tests, tools).
    stop_after: stop as if interrupted once this many generations are done (tests).
    """

    def __init__(
        self,
        cfg: ExperimentConfig,
        run_seed: int,
        run_dir: str | Path,
        *,
        resume: bool = False,
        force: bool = False,
        recorder_factory: RecorderFactory | None = None,
        on_start: Callable[[int], None] | None = None,
        on_generation: ProgressFn | None = None,
        on_result: Callable[[GenerationResult], None] | None = None,
        handle_sigint: bool = True,
        stop_after: int | None = None,
    ) -> None:
        if int(run_seed) != run_seed or run_seed < 0 or run_seed >= 1 << 63:
            raise rd.RunDirError(f"--seed must be an integer in [0, 2**63), got {run_seed!r}")
        if resume and force:
            raise rd.RunDirError("give --resume (continue the run) or --force (start it over), not both")
        self.cfg = cfg
        self.run_seed = int(run_seed)
        self.run_dir = Path(run_dir)
        self.resume = resume
        self.force = force
        self.recorder_factory = recorder_factory
        self.on_start = on_start
        self.on_generation = on_generation
        self.on_result = on_result
        self.handle_sigint = handle_sigint
        self.stop_after = stop_after
        self.columns = rd.history_columns(cfg.world.cooperative)
        self._stop_requested = False
        self._map: MapData | None = None  # the run's (first) map, loaded before anything is created
        self._maps: tuple[MapData, ...] = ()  # every map of the run (world.maps), in order
        self._map_copies: dict[str, bytes] = {}  # map files' bytes, by their copy's name in the run dir
        self._git = pv.git_revision()
        self._best_ever_generation = -1

    # -- paths ---------------------------------------------------------------------------------
    @property
    def history_path(self) -> Path:
        return self.run_dir / rd.HISTORY_FILE

    def recording_id(self) -> str:
        return f"mavswarm-evolve-{self.cfg.name}-s{self.run_seed}"

    # -- entry point ---------------------------------------------------------------------------
    def run(self) -> RunResult:
        if self.run_dir.exists() and not self.run_dir.is_dir():
            raise rd.RunDirError(f"{self.run_dir}: not a directory (give --out a directory for the run)")
        if self.resume and not rd.is_run_dir(self.run_dir):
            raise rd.RunDirError(
                f"{self.run_dir}: nothing to resume (no run there); start it without --resume"
            )
        self._check_inputs()  # nothing is created before the map and the controller are known good
        self.run_dir.mkdir(parents=True, exist_ok=True)
        with dir_lock(self.run_dir), sigint_guard(self.handle_sigint, self._request_stop):
            return self._run_locked()

    def _request_stop(self) -> None:
        """Finish the current generation, checkpoint and return (the first Ctrl-C)."""
        self._stop_requested = True

    def _run_locked(self) -> RunResult:
        started = time.time()
        t_start = time.perf_counter()
        n_gen = self.cfg.budget.generations
        ckpt = self._open()
        if ckpt == "finished":
            return RunResult(
                self.run_dir, n_gen, n_gen, finished=True, interrupted=False, already_finished=True
            )
        parts = build_parts(self.cfg, self.run_seed)
        if isinstance(ckpt, rd.Checkpoint):
            state = ckpt.state
            last_best = (ckpt.last_best_genome, ckpt.last_best_fitness) if state.generation > 0 else None
            flight_gens = [int(g) for g in ckpt.flight_generations]
            flight_genomes = [g.copy() for g in ckpt.flight_genomes]
            resumed_from: int | None = state.generation
            self._best_ever_generation = best_ever_generation(
                rd.read_history(self.history_path), state.best_fitness
            )
        else:
            state = parts.optimizer.init()
            last_best = None
            flight_gens, flight_genomes = [], []
            resumed_from = 0 if self.resume else None
        timings = Timings()
        recorder = self._make_recorder(parts, flight_gens, flight_genomes)
        result = RunResult(
            self.run_dir,
            state.generation,
            n_gen,
            finished=False,
            interrupted=False,
            resumed_from=resumed_from,
            timings=timings,
        )
        session = {
            "started_utc": _utc_now(),
            "from_generation": int(state.generation),
            "resumed": resumed_from is not None,
            "generations": n_gen,  # the budget this session ran towards (an extension raises it)
            "git": self._git,
        }
        last_ckpt_gen = state.generation
        if self.on_start is not None:
            self.on_start(state.generation)
        closed = False
        try:
            with open_history(self.history_path) as hist:
                while state.generation < n_gen:
                    gres = evaluate_generation(parts, state)
                    t0 = time.perf_counter()
                    best_before = state.best_fitness
                    descriptors = (
                        team_descriptors(gres.stats, parts.tests)
                        if parts.optimizer.descriptor_count
                        else None
                    )
                    state = parts.optimizer.tell(state, gres.fitness, descriptors)
                    t1 = time.perf_counter()
                    g = gres.generation
                    if state.best_fitness != best_before:  # the optimizer only ever keeps a higher one
                        self._best_ever_generation = g
                    row = history_row(parts, gres, state.best_fitness)
                    with history_errors(self.history_path):
                        hist.write(rd.history_line(self.columns, row))
                        hist.flush()
                    t2 = time.perf_counter()
                    team = gres.best_team
                    last_best = (gres.genomes[team].copy(), float(gres.fitness[team]))
                    if recorder is not None:
                        recorder.log_generation(g, self._numeric(row))
                    if self._is_flight_generation(g):
                        flight_gens.append(g)
                        flight_genomes.append(last_best[0])
                        if recorder is not None:
                            trace, outcome = fly_best(parts, last_best[0], g)
                            outcome["fitness"] = last_best[1]
                            recorder.log_flight(g, trace, 0, outcome)
                    t3 = time.perf_counter()
                    timings.ask_s += gres.ask_s
                    timings.evaluate_s += gres.evaluate_s
                    timings.tell_s += t1 - t0
                    timings.history_s += t2 - t1
                    timings.record_s += t3 - t2
                    timings.generations += 1
                    timings.agent_steps += int(row["agent_steps"])
                    result.last_row = row
                    if self.stop_after is not None and state.generation >= self.stop_after:
                        self._stop_requested = True
                    due = (
                        self.cfg.record.checkpoint_every > 0
                        and state.generation % self.cfg.record.checkpoint_every == 0
                    )
                    if due or state.generation == n_gen or self._stop_requested:
                        t4 = time.perf_counter()
                        with history_errors(self.history_path):
                            hist.flush()
                            os.fsync(hist.fileno())
                        self._checkpoint(parts, state, last_best, flight_gens, flight_genomes)
                        last_ckpt_gen = state.generation
                        session.update(
                            ended_utc=_utc_now(),
                            to_generation=int(state.generation),
                            wall_s=round(time.perf_counter() - t_start, 3),
                        )
                        status = rd.STATUS_FINISHED if state.generation == n_gen else rd.STATUS_RUNNING
                        self._write_run_json(status, state.generation, session, timings, started)
                        timings.checkpoint_s += time.perf_counter() - t4
                    if self.on_result is not None:
                        self.on_result(gres)
                    if self.on_generation is not None:
                        self.on_generation(row, timings)
                    if self._stop_requested:
                        break
            if state.generation == n_gen and last_ckpt_gen != n_gen:
                self._checkpoint(parts, state, last_best, flight_gens, flight_genomes)
            elif state.generation == n_gen and last_best is not None:  # resumed at the end: same bytes again
                write_best(self.run_dir, self.cfg, self.run_seed, parts, state.generation - 1, *last_best)
                write_best_ever(
                    self.run_dir, self.cfg, self.run_seed, parts, state, self._best_ever_generation
                )
            interrupted = state.generation < n_gen
            session.update(
                ended_utc=_utc_now(),
                to_generation=int(state.generation),
                wall_s=round(time.perf_counter() - t_start, 3),
            )
            status = rd.STATUS_INTERRUPTED if interrupted else rd.STATUS_FINISHED
            self._write_run_json(status, state.generation, session, timings, started)
            closed = True
            if recorder is not None:
                recorder.close()
        finally:
            if recorder is not None and not closed:
                # Already failing (a full disk, Ctrl-C): closing the recording may fail the same
                # way, and must not replace the error that names the first file that failed.
                with contextlib.suppress(Exception):
                    recorder.close()
        result.generations_done = state.generation
        result.finished = state.generation == n_gen
        result.interrupted = not result.finished
        if last_best is not None:
            result.best_fitness = last_best[1]
            result.best_generation = state.generation - 1
        result.wall_s = time.perf_counter() - t_start
        return result

    # -- pieces --------------------------------------------------------------------------------
    @staticmethod
    def _numeric(row: dict[str, float | int]) -> dict[str, float]:
        return {k: float(v) for k, v in row.items() if k != "generation"}

    def _make_recorder(
        self, parts: Parts, flight_gens: list[int], flight_genomes: list[np.ndarray]
    ) -> Recorder | None:
        if self.recorder_factory is None:
            return None
        recorder = self.recorder_factory(
            self.run_dir / rd.RECORDING_FILE, parts.map_data, self.cfg.name, self.recording_id()
        )
        flights = dict(zip(flight_gens, flight_genomes))
        for row in rd.read_history(self.history_path):  # a resume: rebuild what was recorded
            g = int(row["generation"])
            recorder.log_generation(g, self._numeric(row))
            if g in flights:
                trace, outcome = fly_best(parts, flights[g], g)
                outcome["fitness"] = float(row["fitness_max"])
                recorder.log_flight(g, trace, 0, outcome)
        return recorder

    def _checkpoint(
        self,
        parts: Parts,
        state: OptState,
        last_best: tuple[np.ndarray, float] | None,
        flight_gens: list[int],
        flight_genomes: list[np.ndarray],
    ) -> None:
        g_len = parts.layout.genome_length
        size = self.history_path.stat().st_size
        ckpt = rd.Checkpoint(
            state=state,
            run_seed=self.run_seed,
            config_sha256=rd.config_sha256(self.cfg),
            history_bytes=size,
            history_sha256=rd.sha256_prefix(self.history_path, size) or "",
            last_best_genome=last_best[0] if last_best is not None else np.zeros(0),
            last_best_fitness=last_best[1] if last_best is not None else math.nan,
            flight_generations=np.array(flight_gens, dtype=np.int64),
            flight_genomes=np.array(flight_genomes, dtype=np.float64).reshape(len(flight_gens), g_len),
        )
        if last_best is not None:  # best.npz first: a checkpoint at the end implies best.npz is there
            write_best(self.run_dir, self.cfg, self.run_seed, parts, state.generation - 1, *last_best)
            write_best_ever(self.run_dir, self.cfg, self.run_seed, parts, state, self._best_ever_generation)
        rd.write_checkpoint(self.run_dir, ckpt)
