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
to a run started with it (``_open_resume``; docs/workflow.md says what "exactly" covers).
best_ever.npz, written beside best.npz at every checkpoint, is the optimizer's best-ever team; its
generation is tracked as the optimizer improves and, on resume, found in the kept history rows.
Before anything is created, the map is loaded and the controller made (``_check_inputs``), so a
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
import dataclasses
import math
import os
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from autopilot.controller import make_controller
from autopilot.network import layout_for
from evolve import provenance as pv
from evolve import run_dir as rd
from evolve.config import ConfigError, ExperimentConfig, map_is_file, map_values, map_worlds, to_toml
from evolve.descriptors import team_descriptors
from evolve.fitness import fitness_for
from evolve.generation import (
    GenerationResult,
    Parts,
    build_parts,
    evaluate_generation,
    fly_best,
    history_row,
    make_optimizer,
)
from evolve.history_file import history_errors, open_history, truncate_history
from evolve.opt_state import OptState
from evolve.run_guard import dir_lock, sigint_guard
from evolve.run_records import best_ever_generation, write_best, write_best_ever, write_run_json
from evolve.run_types import ProgressFn, Recorder, RecorderFactory, RunResult, Timings
from maps.files import atomic_write_bytes, atomic_write_text, named_os_error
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


class Trainer:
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

    def _check_inputs(self) -> None:
        """Load the map (a MapError names the file), make the controller and find the fitness
        function (a plugin that does not import is refused), so that a bad input leaves no run
        directory behind."""
        worlds = map_worlds(self.cfg)
        world = worlds[0]
        self._maps = tuple(w.load_map() for w in worlds)
        self._map = self._maps[0]
        several = bool(self.cfg.world.maps)
        for k, (value, w) in enumerate(zip(map_values(self.cfg), worlds)):
            if map_is_file(value):
                path = Path(w.map)
                try:
                    self._map_copies[rd.map_copy_name(k, several)] = path.read_bytes()
                except OSError as exc:
                    raise named_os_error(exc, path) from exc
        lay = layout_for(world.cooperative, self.cfg.network.hidden, world.signals)
        try:
            make_controller(self.cfg.network.controller, lay.n_in, lay.n_hidden, lay.n_out)
        except ValueError as exc:  # a plugin that does not import, or no such class
            if isinstance(exc, ConfigError):
                raise
            raise ConfigError(f"{self.cfg.name}: 'network.controller': {exc}") from None
        fit = self.cfg.fitness
        try:
            fitness_for(fit.kind, fit.beta_without_tag, fit.beta_approached_only, fit.beta_of)
        except ValueError as exc:  # a user fitness that does not import, or no such function
            raise ConfigError(f"{self.cfg.name}: 'fitness.kind': {exc}") from None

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
    def _is_flight_generation(self, g: int) -> bool:
        every = self.cfg.record.flights_every
        return g == self.cfg.budget.generations - 1 or (every > 0 and g % every == 0)

    @staticmethod
    def _numeric(row: dict[str, float | int]) -> dict[str, float]:
        return {k: float(v) for k, v in row.items() if k != "generation"}

    def _open(self) -> rd.Checkpoint | str | None:
        """Decide fresh start / resume / refusal; prepare the files. Returns the checkpoint to
        resume from, None to start at generation 0, or "finished" when a resume finds the run done."""
        d = self.run_dir
        exists = rd.is_run_dir(d)
        if self.force and exists:
            rd.clear_run_files(d)
            exists = False
        if self.resume and exists and not (d / rd.CONFIG_FILE).is_file() and not rd.checkpoint_generations(d):
            exists = False  # killed while the run was being created: nothing was computed yet
            self.resume = False
        if self.resume and exists:
            self._open_resume()
            if rd.is_finished(d):
                return "finished"
            ckpt = rd.latest_resumable(d, self.cfg, self.run_seed)
            keep = ckpt.history_bytes if ckpt is not None else len(rd.history_header(self.columns).encode())
            truncate_history(self.history_path, self.columns, keep)
            return ckpt
        if self.resume:
            raise rd.RunDirError(f"{d}: nothing to resume (no run there); start it without --resume")
        if exists:
            if rd.is_finished(d):
                raise rd.RunDirError(
                    f"{d} holds a finished run; it is never overwritten: add --force to "
                    "replace it, or choose another --out"
                )
            gens = rd.checkpoint_generations(d)
            where = f"generation {gens[-1]} checkpointed" if gens else "no checkpoint yet"
            raise rd.RunDirError(
                f"{d} holds an unfinished run ({where}): add --resume to continue it, "
                "or --force to start over"
            )
        rd.clear_run_files(d)  # stray checkpoints of nothing
        for name, data in self._map_copies.items():  # the run carries its maps: config.toml names the copies
            atomic_write_bytes(d / name, data)
        self.cfg = rd.run_form(self.cfg, d)
        self._write_run_json(rd.STATUS_RUNNING, 0, None, Timings(), time.time())
        atomic_write_text(d / rd.CONFIG_FILE, to_toml(self.cfg))
        atomic_write_text(self.history_path, rd.history_header(self.columns))
        return None

    def _open_resume(self) -> None:
        """Check that the given config and seed are the run's (a map file by its content), and
        extend the run when the config asks for more generations than the run's budget.

        Extending rewrites config.toml first (the new budget), then every checkpoint's config
        digest and its list of flights (those the new budget records: a shorter run also flies
        its last generation), then run.json's budget, each file atomically. A kill between two
        steps is repaired by the next --resume, which finds run.json's budget behind config.toml's."""
        d = self.run_dir
        saved = rd.read_run_config(d)
        given = rd.run_form(self.cfg, d)
        n_gen = given.budget.generations
        # Only the budget of generations may change on a resume (an extension); every other key
        # must be the run's.
        same_budget = dataclasses.replace(
            given, budget=dataclasses.replace(given.budget, generations=saved.budget.generations)
        )
        diffs = rd.config_differences(saved, same_budget)
        if diffs:
            raise rd.RunDirError(f"{d}: --resume with a different experiment config: " + "; ".join(diffs))
        seed = rd.run_seed_of(d)
        if seed != self.run_seed:
            raise rd.RunDirError(f"{d}: --resume with --seed {self.run_seed}, but the run's seed is {seed}")
        meta = rd.read_run_json(d) or {}
        recorded = (meta.get("map") or {}).get("content_sha256")
        if recorded is not None and self._map is not None and recorded != self._map.content_sha256:
            raise rd.RunDirError(
                f"{d}: --resume with a different map: {map_values(self.cfg)[0]!r} has content digest "
                f"{self._map.content_sha256[:12]}..., the run's map {recorded[:12]}..."
            )
        for k, (rec, m) in enumerate(zip(meta.get("maps") or [], self._maps)):
            if isinstance(rec, dict) and rec.get("content_sha256") not in (None, m.content_sha256):
                raise rd.RunDirError(
                    f"{d}: --resume with a different map: world.maps[{k}] {map_values(self.cfg)[k]!r} has "
                    f"content digest {m.content_sha256[:12]}..., the run's {rec['content_sha256'][:12]}..."
                )
        self.cfg = given
        done = int(meta.get("generations_done", 0))
        if n_gen != saved.budget.generations:
            if n_gen <= done:
                raise rd.RunDirError(
                    f"{d}: --generations {n_gen} does not extend the run, which has {done} generations "
                    f"done; give more than {done}"
                )
            atomic_write_text(d / rd.CONFIG_FILE, to_toml(given))
        budget = meta.get("generations", n_gen)
        if isinstance(budget, int) and budget != n_gen:
            old = dataclasses.replace(given, budget=dataclasses.replace(given.budget, generations=budget))
            rd.retarget_checkpoints(
                d, rd.config_sha256(old), rd.config_sha256(given), self._is_flight_generation
            )
            status = rd.STATUS_RUNNING if meta.get("status") == rd.STATUS_FINISHED else meta.get("status")
            self._write_run_json(status or rd.STATUS_RUNNING, done, None, Timings(), time.time())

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

    def _write_run_json(
        self,
        status: str,
        generations_done: int,
        session: dict[str, Any] | None,
        timings: Timings,
        started: float,
    ) -> None:
        write_run_json(
            self.run_dir,
            self.cfg,
            self.run_seed,
            status,
            generations_done,
            session,
            timings,
            started,
            keep_old=self.resume or session is not None,
            git=self._git,
            map_data=self._map,
            maps_data=self._maps if self.cfg.world.maps else None,
        )
