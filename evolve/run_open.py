"""How a trainer opens its run directory before the first generation: the inputs checked before
anything is created (the map loaded, the controller made, the fitness function found:
``_check_inputs``), then a fresh start, a resume, an extension to a larger budget or a refusal
naming why (``_open``, ``_open_resume``), and run.json written with the run's provenance
(``_write_run_json``).

``RunOpening`` is a base class of ``evolve.trainer.Trainer``, which sets the attributes annotated
on it (its run, the maps loaded, the map files' bytes) in its ``__init__``; it owns no loop.
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path
from typing import Any

from autopilot.controller import make_controller
from autopilot.network import layout_for
from evolve import run_dir as rd
from evolve.config import ConfigError, ExperimentConfig, map_is_file, map_values, map_worlds, to_toml
from evolve.fitness import fitness_for
from evolve.history_file import truncate_history
from evolve.run_records import write_run_json
from evolve.run_types import Timings
from maps.files import atomic_write_bytes, atomic_write_text, named_os_error
from maps.mapdata import MapData


class RunOpening:
    """The opening of a run directory, shared by ``evolve.trainer.Trainer`` (its base class)."""

    # Set by the trainer's __init__ (see there).
    cfg: ExperimentConfig
    run_seed: int
    run_dir: Path
    resume: bool
    force: bool
    columns: tuple[str, ...]
    history_path: Path
    _map: MapData | None
    _maps: tuple[MapData, ...]
    _map_copies: dict[str, bytes]
    _git: Any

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

    def _is_flight_generation(self, g: int) -> bool:
        every = self.cfg.record.flights_every
        return g == self.cfg.budget.generations - 1 or (every > 0 and g % every == 0)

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
