"""Rerun recordings (.rrd files) of flights and of evolution runs, for researchers to review.

Nothing here serves, spawns a viewer or touches the network: every recording is a dedicated
``rr.RecordingStream`` whose only sink is a file. The rerun SDK is pinned (``rerun-sdk==0.41.0``
in pyproject.toml); the calls follow that version's Python API. How one flight is logged lives in
``ground_station.flight_recording``; this module owns the files and states the entity tree.

Names: a flight's recording is named "<run> seed <episode seed> on <map>" (``<run>``: what the
caller gives, e.g. "A3-s0 gen 120" from ``mav-gs replay``, else the name of the folder the file is
written to), an evolution recording "<experiment>-s<seed> evolution". The application id is
"mavswarm flight <name>" or "mavswarm evolution <experiment>-s<seed>": rerun's viewer shares one
blueprint between recordings of one application id, so a flight opened beside an evolution run
(or beside a flight on another map) keeps its own layout. Recording ids are deterministic (the
same flight, or the same run, gives the same logical recording); row ids are rerun's own.

One flight, entity tree, with ``P`` = "" (a flight file) or ``flights/gen_{generation:05d}/`` (a
flight inside an evolution file):

    P world                    Transform3D scale (1, -1, 1), static: rerun's 2-D view is y-down,
                               the map is y-up (north); data stays in map metres
    P world/map/boundary       LineStrips2D, static: the map rectangle
    P world/map/buildings/{i}  LineStrips2D, static: building i of MapData.buildings (rings)
    P world/map/enclosure      LineStrips2D, static (only when the map has one)
    P world/mav/{id}           Points2D, one row per state 0..end_step (radius BODY_RADIUS_M,
                               the vehicle's colour, label "MAV id"; at end_step greyed and
                               labelled with the end reason; latest-at keeps it where it ended);
                               show_labels rows: on at state 0, off at end_step + 1 when the MAV
                               ended before the episode did (no pile of labels where MAVs ended)
    P world/mav/{id}/trail     LineStrips2D, one segment per step 1..end_step (state k-1 -> k);
                               the blueprint gives this entity a visible time range of
                               (-inf, cursor] on every timeline, so the path flown so far shows
    P world/mav/{id}/sonar     LineStrips2D, rows 0..end_step-1: the three rays (heading - 45°,
                               0, + 45°) from the MAV with the sensed length, or the full
                               SONAR_RANGE_M in a faint colour when nothing is in range; an empty
                               row at end_step clears them
    P world/target             Points2D, one row per state 0..steps, coloured by target state
    P events                   TextLog: each MAV's end (reason, step, tag distance) at its
                               end_step, and each target-state transition at the state it happens
    P signals/mav{id}/c{c}     Scalars, rows 0..end_step-1, only with signals (K >= 1 channels):
                               what the MAV sent on channel c at step k (in [0, 1], wire
                               precision), one plot for the team; its world/mav/{id} labels
                               then read "MAV id: v0[, v1]" at each step it flew
    P mav/{id}/energy          Scalars, one row per state 0..end_step (energy left)
    P mav/{id}/sonar/{ray}     Scalars, rows 0..end_step-1, ray = left | front | right: the range
                               sensed, metres (SONAR_RANGE_M when nothing is in range), plotted
                               0..SONAR_RANGE_M, one tab per MAV
    P outcome                  TextDocument, static: the outcome dict as JSON

Timelines: ``step`` (sequence: the state index k) and ``sim_time`` (duration, k * STEP_S
seconds) on every temporal row; a flight inside an evolution file also has every row at its
generation on the ``generation`` timeline. An event during step k is logged at k + 1, matching
``end_step`` (docs/MODEL.md). Every time series goes in with ``send_columns``; the log_time and
log_tick timelines are switched off. A flight file's blueprint opens on ``step``.

An evolution run (``EvolutionRecorder``), on the ``generation`` timeline (the blueprint opens on
it), one plot per quantity (``QUANTITIES``): ``evolution/{quantity}/{field}`` Scalars, one row per
logged generation, for each numeric field of the history row (``evolve.run_dir.history_columns``):

    evolution/fitness/{fitness_max, fitness_mean, fitness_best_so_far}
    evolution/percent_of_tests/{success_pct, best_team_success_pct, hit_pct, approach_pct}
                               % (0..100) everywhere, as in history.csv; plotted 0..100
    evolution/distance_m/{tag_distance_mean_m, tag_distance_min_m}
    evolution/steps/steps_mean
    evolution/agent_steps/agent_steps
    evolution/{field}/{field}  any other numeric field, on a plot of its own

The best team's index (``best_team``) is not a quantity and is not logged. The best team's
flights go below ``flights/gen_NNNNN/``, one tab each beside the plots; on the ``generation``
timeline a tab shows the whole flight, on ``step`` it plays.
"""

from __future__ import annotations

import re
import uuid
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from evolve.evaluator import Trace
from ground_station.flight_recording import (
    ID_NAMESPACE,
    Flight,
    check_dir,
    finish,
    flight_container,
    flight_recording_id,
    log_flight,
    new_stream,
)
from maps.files import atomic_write_bytes
from maps.mapdata import MapData

APP_PREFIX = "mavswarm"

# (quantity, the plot's title, its y range or None); fields map to quantities by quantity_of.
QUANTITIES: tuple[tuple[str, str, tuple[float, float] | None], ...] = (
    ("fitness", "fitness (best, mean, best so far)", None),
    ("percent_of_tests", "% of tests (success, hit, approach)", (0.0, 100.0)),
    ("distance_m", "closest tag distance (m)", None),
    ("steps", "episode length (steps)", None),
    ("agent_steps", "MAV-steps flown per generation", None),
)
NOT_PLOTTED = frozenset({"generation", "best_team"})


def quantity_of(field: str) -> str | None:
    """The plot (``QUANTITIES``, or a plot of its own) a history field goes to; None: not logged."""
    if field in NOT_PLOTTED:
        return None
    if "fitness" in field:
        return "fitness"
    if field.endswith("_pct"):
        return "percent_of_tests"
    if field.endswith("_m"):
        return "distance_m"
    if field == "agent_steps":
        return "agent_steps"
    if field.startswith("steps"):
        return "steps"
    return _entity_part(field)


def flight_name(outcome: Mapping[str, Any], run: str) -> str:
    """'<run> seed <episode seed> on <map>': a flight recording's name."""
    seed = outcome.get("seed")
    where = f" on {outcome['map']}" if outcome.get("map") else ""
    return f"{run}{'' if seed is None else f' seed {seed}'}{where}"


# --------------------------------------------------------------------------------------------
# Public API


def write_flight_rrd(
    path: str | Path,
    map_data: MapData,
    trace: Trace,
    slot: int,
    outcome: Mapping[str, Any],
    *,
    run: str | None = None,
    recording_name: str | None = None,
    mav_ids: Sequence[int] | None = None,
    recording_id: str | None = None,
) -> Path:
    """Write episode ``slot`` of ``trace`` (with its ``outcome`` dict, sitl.outcome schema) as an .rrd.

    ``run`` names what flew (e.g. "A3-s0 gen 120"; default: the name of the file's folder); the
    recording is named ``recording_name`` or else ``flight_name(outcome, run)``. ``mav_ids`` name
    the vehicles (default 0..N-1) in entity paths and labels. ``recording_id`` defaults to one
    derived from the name, the outcome, the map and the traced positions, so rewriting the same
    flight gives the same logical recording and different flights never merge in a viewer. The
    file is written next to ``path`` and moved into place once complete. Returns ``path``."""
    path = Path(path)
    check_dir(path)
    flight = Flight.from_trace(trace, slot, outcome, mav_ids)
    name = recording_name or flight_name(outcome, run or path.resolve().parent.name)
    rid = recording_id or f"{_slug(name)}-{flight_recording_id(map_data, flight, outcome)}"
    rec = new_stream(f"{APP_PREFIX} flight {name}", rid)
    try:
        blueprint = rrb.Blueprint(
            flight_container("", flight.mav_ids, map_data, signals=flight.n_signals),
            rrb.TimePanel(timeline="step"),
            collapse_panels=False,
        )
        mem = _memory_sink(rec, blueprint)
        rec.send_recording_name(name)
        log_flight(rec, "", map_data, flight, outcome)
        rec.flush()
        data = mem.drain_as_bytes()
    finally:
        rec.disconnect()
    atomic_write_bytes(path, data, durable=False)
    return path


def _memory_sink(rec: rr.RecordingStream, blueprint: rrb.Blueprint):
    """Send ``rec`` into memory, ``blueprint`` as its default blueprint; the caller drains the
    .rrd bytes and writes them with ``maps.files``. Why not the SDK's file sink: on a full disk it
    can leave ``RecordingStream.save`` waiting forever for its writer thread (rerun-sdk 0.41, about
    one write in ten into a 16 KiB tmpfs), where our own write fails at once with an OSError
    naming the file. A flight's recording is a few hundred KiB."""
    mem = rec.memory_recording()
    rec.send_blueprint(blueprint, make_active=False, make_default=True)
    return mem


class EvolutionRecorder:
    """The evolution recording of one run: one plot per quantity and the best team's flights.

    Each recorder writes a fresh file at ``path`` (an existing file is replaced): rerun files
    are not appended to. The trainer's ``--resume`` therefore re-creates evolution.rrd from
    scratch, replaying every history row through ``log_generation`` and re-logging the flights
    with ``log_flight``; with the same ``recording_id`` (the trainer's
    "mavswarm-evolve-<experiment>-s<seed>", which also gives the run's name; default: derived
    from the experiment name and the resolved path) the result is the same logical recording as
    an uninterrupted run. The file is readable while being written; ``close()`` flushes it, adds
    the blueprint (the plots, one tab per logged flight) and writes rerun's footer."""

    def __init__(
        self,
        path: str | Path,
        map_data: MapData,
        experiment_name: str,
        *,
        recording_id: str | None = None,
        mav_ids: Sequence[int] | None = None,
    ) -> None:
        self.path = Path(path)
        self.map_data = map_data
        self.experiment_name = experiment_name
        self.mav_ids = None if mav_ids is None else list(mav_ids)
        self.recording_id = (
            recording_id
            if recording_id is not None
            else str(uuid.uuid5(ID_NAMESPACE, f"evolution:{experiment_name}:{self.path.resolve()}"))
        )
        seed = re.fullmatch(rf"mavswarm-evolve-{re.escape(experiment_name)}-s(\d+)", self.recording_id)
        self.run_name = f"{experiment_name}-s{seed.group(1)}" if seed else experiment_name
        check_dir(self.path)
        self._rec: rr.RecordingStream | None = new_stream(
            f"{APP_PREFIX} evolution {self.run_name}", self.recording_id
        )
        self._rec.save(self.path)
        self._rec.send_recording_name(f"{self.run_name} evolution")
        self._fields: dict[str, str | None] = {}  # field -> entity path (None: not logged)
        self._quantities: list[str] = []  # in first-logged order
        self._flights: dict[int, list[int]] = {}  # generation -> the flight's MAV ids
        self._signals = 0  # signal channels of the flights (the run's world: one K for all)

    def log_generation(self, generation: int, row: Mapping[str, Any]) -> None:
        """Log each numeric field of ``row`` (bools as 0/1; strings, None, the 'generation' key
        and the best team's index are skipped) as a Scalar at ``evolution/{quantity}/{field}``
        (``quantity_of``), time ``generation``."""
        rec = self._stream()
        gen = int(generation)
        rec.set_time("generation", sequence=gen)
        try:
            for name, value in row.items():
                if not _is_number(value):
                    continue
                if name not in self._fields:
                    self._fields[name] = self._new_field(rec, str(name))
                entity = self._fields[name]
                if entity is not None:
                    rec.log(entity, rr.Scalars(float(value)))
        finally:
            rec.reset_time()

    def log_flight(self, generation: int, trace: Trace, slot: int, outcome: Mapping[str, Any]) -> None:
        """Log the best team's flight of ``generation`` under ``flights/gen_{generation:05d}/``
        (the entity layout of ``write_flight_rrd`` below that prefix, same timelines, and every
        row at ``generation`` on the generation timeline)."""
        rec = self._stream()
        gen = int(generation)
        if gen in self._flights:
            raise ValueError(f"a flight for generation {gen} is already in {self.path}")
        flight = Flight.from_trace(trace, slot, outcome, self.mav_ids)
        log_flight(rec, _flight_prefix(gen), self.map_data, flight, outcome, generation=gen)
        self._flights[gen] = flight.mav_ids
        self._signals = flight.n_signals

    def close(self) -> None:
        """Send the blueprint, flush and finalise the file. Safe to call twice."""
        if self._rec is None:
            return
        rec, self._rec = self._rec, None
        rec.send_blueprint(
            rrb.Blueprint(self._blueprint_root(), rrb.TimePanel(timeline="generation"), collapse_panels=False)
        )
        finish(rec)

    def __enter__(self) -> EvolutionRecorder:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _stream(self) -> rr.RecordingStream:
        if self._rec is None:
            raise RuntimeError(f"the evolution recorder of {self.path} is closed")
        return self._rec

    def _new_field(self, rec: rr.RecordingStream, name: str) -> str | None:
        quantity = quantity_of(name)
        if quantity is None:
            return None
        if quantity not in self._quantities:
            self._quantities.append(quantity)
        entity = f"evolution/{quantity}/{_entity_part(name)}"
        rec.log(entity, rr.SeriesLines(names=name), static=True)
        return entity

    def _blueprint_root(self) -> rrb.Container:
        known = {q: (title, y) for q, title, y in QUANTITIES}
        order = [q for q, _, _ in QUANTITIES if q in self._quantities]
        order += [q for q in self._quantities if q not in known]
        plots = []
        for q in order:
            title, y_range = known.get(q, (q, None))
            plots.append(
                rrb.TimeSeriesView(
                    origin=f"evolution/{q}",
                    name=f"{self.run_name}: {title}",
                    axis_y=rrb.ScalarAxis(range=y_range) if y_range else None,
                )
            )
        curves = rrb.Vertical(*plots, name=f"{self.run_name}: evolution")
        if not self._flights:
            return rrb.Horizontal(curves)
        tabs = [
            flight_container(
                _flight_prefix(g),
                ids,
                self.map_data,
                name=f"gen {g}",
                side_panel="compact",
                signals=self._signals,
            )
            for g, ids in sorted(self._flights.items())
        ]
        return rrb.Horizontal(curves, rrb.Tabs(*tabs, active_tab=len(tabs) - 1), column_shares=[1, 2])


# --------------------------------------------------------------------------------------------
# Helpers


def _flight_prefix(generation: int) -> str:
    return f"flights/gen_{generation:05d}/"


def _is_number(v: Any) -> bool:
    return isinstance(v, (bool, int, float, np.bool_, np.integer, np.floating))


def _entity_part(name: str) -> str:
    """A history field name as one entity-path part (anything odd becomes '_')."""
    return re.sub(r"[^A-Za-z0-9_.\-]", "_", str(name)) or "_"


def _slug(name: str) -> str:
    """A name as a recording-id part: letters, digits and '-' only."""
    return re.sub(r"[^A-Za-z0-9]+", "-", name).strip("-").lower() or "flight"
