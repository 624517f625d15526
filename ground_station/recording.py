"""Rerun recordings (.rrd files) of flights and of evolution runs, for researchers to review.

Nothing here serves, spawns a viewer or touches the network: every recording is a dedicated
``rr.RecordingStream(application_id="mavswarm", recording_id=...)`` whose only sink is a file
(``RecordingStream.save``). The rerun SDK is pinned (``rerun-sdk==0.41.0`` in pyproject.toml);
the calls below follow that version's Python API.

One flight (``write_flight_rrd``), entity tree, with ``P`` = "" (a flight file) or
``flights/gen_{generation:05d}/`` (a flight inside an evolution file):

    P world                    Transform3D scale (1, -1, 1), static: rerun's 2-D view is y-down,
                               the map is y-up (north); data stays in map metres
    P world/map/boundary       LineStrips2D, static: the map rectangle
    P world/map/buildings/{i}  LineStrips2D, static: building i of MapData.buildings (rings)
    P world/map/enclosure      LineStrips2D, static (only when the map has one)
    P world/mav/{id}           Points2D, one row per state 0..end_step (radius BODY_RADIUS_M,
                               the vehicle's colour, label "MAV id"; at end_step greyed and
                               labelled with the end reason; latest-at keeps it where it ended)
    P world/mav/{id}/trail     LineStrips2D, one segment per step 1..end_step (state k-1 -> k);
                               the blueprint gives this entity a visible time range of
                               (-inf, cursor], so the timeline reveals the path flown so far
                               with linear data (2,336 segments, not 2,336 growing strips);
                               under another layout it shows only its latest segment
    P world/mav/{id}/sonar     LineStrips2D, rows 0..end_step-1: the three rays (heading - 45°,
                               0, + 45°) from the MAV with the sensed length, or the full
                               SONAR_RANGE_M in a faint colour when nothing is in range; an empty
                               row at end_step clears them
    P world/target             Points2D, one row per state 0..steps, coloured by target state
    P events                   TextLog: each MAV's end (reason, step, tag distance) at its
                               end_step, and each target-state transition at the state it happens
    P mav/{id}/energy          Scalars, one row per state 0..end_step (energy left)
    P outcome                  TextDocument, static: the outcome dict as JSON

Timelines: ``step`` (sequence: the state index k) and ``sim_time`` (duration, k * STEP_S
seconds) on every temporal row. An event during step k is logged at k + 1, matching
``end_step`` (docs/MODEL.md). Every time series goes in with ``send_columns``; the log_time and
log_tick timelines are switched off.

An evolution run (``EvolutionRecorder``): ``evolution/{field}`` Scalars on a ``generation``
timeline, one row per logged generation, and best-team flights below ``flights/gen_NNNNN/``.

Recording ids are deterministic (the same flight, or the same run directory, gives the same
logical recording); row ids inside the file are rerun's own and differ between writes.
"""

from __future__ import annotations

import hashlib
import json
import re
import uuid
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from evolve.evaluator import Trace
from maps.files import atomic_write_bytes
from maps.mapdata import MapData
from sitl.params import (
    BODY_RADIUS_M,
    CAPTURED,
    END_REASON_NAMES,
    ENERGY_PER_STEP,
    ENERGY_START,
    FLYING,
    SONAR_OFFSETS_RAD,
    SONAR_RANGE_CM,
    SONAR_RANGE_M,
    STEP_S,
    TAG,
    TAG_RADIUS_M,
    TAGGED,
    TARGET_STATE_NAMES,
    UNTAGGED,
)

APPLICATION_ID = "mavswarm"
_ID_NAMESPACE = uuid.uuid5(uuid.NAMESPACE_URL, "mavswarm/ground_station/recording")

# Stable vehicle colours by position in the team (RGBA); kept clear of the target's colours.
MAV_COLORS: tuple[tuple[int, int, int, int], ...] = (
    (31, 119, 180, 255),  # blue
    (148, 103, 189, 255),  # purple
    (23, 190, 207, 255),  # cyan
    (227, 119, 194, 255),  # pink
    (140, 86, 75, 255),  # brown
    (188, 189, 34, 255),  # olive
    (127, 127, 127, 255),  # grey
    (255, 152, 150, 255),  # salmon
)
TARGET_COLORS: dict[int, tuple[int, int, int, int]] = {
    UNTAGGED: (214, 39, 40, 255),  # red
    TAGGED: (255, 187, 0, 255),  # amber
    CAPTURED: (44, 160, 44, 255),  # green
}
BUILDING_COLOR = (160, 160, 160, 255)
BOUNDARY_COLOR = (220, 220, 220, 255)
ENCLOSURE_COLOR = (200, 150, 60, 255)
RAY_MISS_COLOR = (180, 180, 180, 50)
ENDED_ALPHA = 110
LINE_RADIUS = rr.components.Radius.ui_points(1.0)
RAY_RADIUS = rr.components.Radius.ui_points(0.75)
TRAIL_RADIUS = rr.components.Radius.ui_points(1.25)

_CRASHES = {"edge", "building", "collision"}


def mav_color(index: int) -> tuple[int, int, int, int]:
    """The colour of the index-th vehicle of a team (stable across every recording)."""
    return MAV_COLORS[index % len(MAV_COLORS)]


# --------------------------------------------------------------------------------------------
# Public API


def write_flight_rrd(
    path: str | Path,
    map_data: MapData,
    trace: Trace,
    slot: int,
    outcome: Mapping[str, Any],
    *,
    recording_name: str = "flight",
    mav_ids: Sequence[int] | None = None,
    recording_id: str | None = None,
) -> Path:
    """Write episode ``slot`` of ``trace`` (with its ``outcome`` dict, sitl.outcome schema) as an .rrd.

    ``mav_ids`` name the vehicles (default 0..N-1) in entity paths and labels. ``recording_id``
    defaults to one derived from the outcome, the map and the traced positions, so rewriting the
    same flight gives the same logical recording and different flights never merge in a viewer.
    The file is written next to ``path`` and moved into place once complete. Returns ``path``."""
    path = Path(path)
    _check_dir(path)
    flight = _Flight.from_trace(trace, slot, outcome, mav_ids)
    rid = recording_id if recording_id is not None else _flight_recording_id(map_data, flight, outcome)
    rec = _new_stream(rid)
    try:
        mem = _memory_sink(
            rec, rrb.Blueprint(_flight_container("", flight.mav_ids, map_data), collapse_panels=False)
        )
        rec.send_recording_name(recording_name)
        _log_flight(rec, "", map_data, flight, outcome)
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
    """The evolution recording of one run: fitness curves and the best team's flights.

    Each recorder writes a fresh file at ``path`` (an existing file is replaced): rerun files
    are not appended to. The trainer's ``--resume`` therefore re-creates evolution.rrd from
    scratch, replaying every history row through ``log_generation`` and re-logging the flights
    with ``log_flight``; with the same ``recording_id`` (default: derived from the experiment
    name and the resolved path) the result is the same logical recording as an uninterrupted
    run. The file is readable while being written; ``close()`` flushes it, adds the blueprint
    (one tab per logged flight) and writes rerun's footer."""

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
            else str(uuid.uuid5(_ID_NAMESPACE, f"evolution:{experiment_name}:{self.path.resolve()}"))
        )
        _check_dir(self.path)
        self._rec: rr.RecordingStream | None = _new_stream(self.recording_id)
        self._rec.save(self.path)
        self._rec.send_recording_name(f"{experiment_name} evolution")
        self._fields: dict[str, str] = {}  # field -> entity path, for styling once
        self._flights: dict[int, list[int]] = {}  # generation -> the flight's MAV ids

    def log_generation(self, generation: int, row: Mapping[str, Any]) -> None:
        """Log each numeric field of ``row`` (bools as 0/1; strings, None and the 'generation'
        key itself are skipped) as a Scalar at ``evolution/{field}``, time ``generation``."""
        rec = self._stream()
        gen = int(generation)
        rec.set_time("generation", sequence=gen)
        try:
            for name, value in row.items():
                if name == "generation" or not _is_number(value):
                    continue
                entity = self._fields.get(name)
                if entity is None:
                    entity = self._fields[name] = f"evolution/{_entity_part(name)}"
                    rec.log(entity, rr.SeriesLines(names=str(name)), static=True)
                rec.log(entity, rr.Scalars(float(value)))
        finally:
            rec.reset_time()

    def log_flight(self, generation: int, trace: Trace, slot: int, outcome: Mapping[str, Any]) -> None:
        """Log the best team's flight of ``generation`` under ``flights/gen_{generation:05d}/``
        (the entity layout of ``write_flight_rrd`` below that prefix, same timelines)."""
        rec = self._stream()
        gen = int(generation)
        if gen in self._flights:
            raise ValueError(f"a flight for generation {gen} is already in {self.path}")
        flight = _Flight.from_trace(trace, slot, outcome, self.mav_ids)
        _log_flight(rec, _flight_prefix(gen), self.map_data, flight, outcome)
        self._flights[gen] = flight.mav_ids

    def close(self) -> None:
        """Send the blueprint, flush and finalise the file. Safe to call twice."""
        if self._rec is None:
            return
        rec, self._rec = self._rec, None
        rec.send_blueprint(rrb.Blueprint(self._blueprint_root(), collapse_panels=False))
        _finish(rec)

    def __enter__(self) -> EvolutionRecorder:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _stream(self) -> rr.RecordingStream:
        if self._rec is None:
            raise RuntimeError(f"the evolution recorder of {self.path} is closed")
        return self._rec

    def _blueprint_root(self) -> rrb.Container:
        curves = rrb.TimeSeriesView(origin="evolution", name=f"{self.experiment_name}: evolution")
        if not self._flights:
            return rrb.Horizontal(curves)
        tabs = [
            _flight_container(_flight_prefix(g), ids, self.map_data, name=f"gen {g}", side_panel="compact")
            for g, ids in sorted(self._flights.items())
        ]
        return rrb.Horizontal(curves, rrb.Tabs(*tabs, active_tab=len(tabs) - 1), column_shares=[1, 2])


# --------------------------------------------------------------------------------------------
# One flight: what is read from the trace, and how it is logged


class _Flight:
    """The parts of one traced episode the recording needs, checked against its outcome."""

    def __init__(
        self,
        trace: Trace,
        slot: int,
        steps: int,
        mav_ids: list[int],
        end_step: np.ndarray,
        end_reason: np.ndarray,
        tag_distance: list[float | None],
    ) -> None:
        self.trace = trace
        self.slot = slot
        self.steps = steps
        self.mav_ids = mav_ids
        self.end_step = end_step
        self.end_reason = end_reason
        self.tag_distance = tag_distance

    @classmethod
    def from_trace(
        cls, trace: Trace, slot: int, outcome: Mapping[str, Any], mav_ids: Sequence[int] | None
    ) -> _Flight:
        n_slots, n_states, n = trace.reason.shape
        slot = int(slot)
        if not 0 <= slot < n_slots:
            raise ValueError(f"trace slot {slot} is out of range: the trace holds {n_slots} episode(s)")
        steps = int(outcome["steps"])
        if not 1 <= steps < n_states:
            raise ValueError(f"outcome steps {steps} does not fit a trace of {n_states} state slots")
        ids = list(range(n)) if mav_ids is None else [int(i) for i in mav_ids]
        if len(ids) != n or len(set(ids)) != n:
            raise ValueError(f"mav_ids {ids} must name each of the trace's {n} MAVs once")
        mavs = outcome.get("mavs")
        if mavs is not None and len(mavs) != n:
            raise ValueError(f"the outcome lists {len(mavs)} MAVs, the trace {n}")
        reason = trace.reason[slot, : steps + 1]
        end_step = np.full(n, steps, dtype=np.int64)
        end_reason = np.full(n, FLYING, dtype=np.int64)
        tag_distance: list[float | None] = [None] * n
        for i in range(n):
            ended = np.flatnonzero(reason[:, i] != FLYING)
            if ended.size:
                end_step[i] = int(ended[0])
                end_reason[i] = int(reason[ended[0], i])
            if mavs is not None:
                m = mavs[i]
                if int(m["end_step"]) != end_step[i] or m["end_reason"] != END_REASON_NAMES[end_reason[i]]:
                    raise ValueError(
                        f"trace slot {slot} and the outcome disagree on MAV {ids[i]}: trace says "
                        f"{END_REASON_NAMES[end_reason[i]]} at step {end_step[i]}, outcome "
                        f"{m['end_reason']} at step {m['end_step']}"
                    )
                td = m.get("tag_distance_m")
                tag_distance[i] = None if td is None else float(td)
        return cls(trace, slot, steps, ids, end_step, end_reason, tag_distance)


def _log_flight(
    rec: rr.RecordingStream, prefix: str, map_data: MapData, flight: _Flight, outcome: Mapping[str, Any]
) -> None:
    _log_map(rec, prefix, map_data)
    tr, s = flight.trace, flight.slot
    for i, mid in enumerate(flight.mav_ids):
        end = int(flight.end_step[i])
        color = np.array(mav_color(i), dtype=np.uint8)
        ks = np.arange(end + 1)
        idx = _indexes(ks)
        base = f"{prefix}world/mav/{mid}"
        pos = tr.pos_m[s, : end + 1, i]

        colors = np.tile(color, (end + 1, 1))
        labels = [f"MAV {mid}"] * (end + 1)
        if flight.end_reason[i] != FLYING:
            colors[-1] = _dim(color)
            labels[-1] = f"MAV {mid}: {END_REASON_NAMES[flight.end_reason[i]]}"
        rec.log(base, rr.Points2D.from_fields(radii=BODY_RADIUS_M, show_labels=True), static=True)
        rec.send_columns(
            base, indexes=idx, columns=rr.Points2D.columns(positions=pos, colors=colors, labels=labels)
        )

        segments = np.stack([pos[:-1], pos[1:]], axis=1)  # row k (1..end): state k-1 -> k
        rec.log(f"{base}/trail", rr.LineStrips2D.from_fields(radii=TRAIL_RADIUS, colors=color), static=True)
        rec.send_columns(
            f"{base}/trail", indexes=_indexes(ks[1:]), columns=rr.LineStrips2D.columns(strips=segments)
        )

        rays, ray_colors = _sonar_rays(
            tr.pos_m[s, :end, i], tr.heading_rad[s, :end, i], tr.ranges_cm[s, :end, i], color
        )
        rec.log(f"{base}/sonar", rr.LineStrips2D.from_fields(radii=RAY_RADIUS), static=True)
        rec.send_columns(
            f"{base}/sonar",
            indexes=idx,
            columns=rr.LineStrips2D.columns(strips=rays, colors=ray_colors).partition(
                np.r_[np.full(end, 3), 0]
            ),
        )

        energy = np.subtract.accumulate(np.r_[ENERGY_START, np.full(end, ENERGY_PER_STEP)])
        rec.log(f"{prefix}mav/{mid}/energy", rr.SeriesLines(colors=color, names=f"MAV {mid}"), static=True)
        rec.send_columns(f"{prefix}mav/{mid}/energy", indexes=idx, columns=rr.Scalars.columns(scalars=energy))

    states = tr.target_state[s, : flight.steps + 1].astype(np.int64)
    tcolors = np.array([TARGET_COLORS[v] for v in (UNTAGGED, TAGGED, CAPTURED)], np.uint8)[
        np.clip(states, 0, 2)
    ]
    tlabels = [f"target: {TARGET_STATE_NAMES[int(v)]}" for v in states]
    rec.log(
        f"{prefix}world/target", rr.Points2D.from_fields(radii=BODY_RADIUS_M, show_labels=True), static=True
    )
    rec.send_columns(
        f"{prefix}world/target",
        indexes=_indexes(np.arange(flight.steps + 1)),
        columns=rr.Points2D.columns(
            positions=tr.target_m[s, : flight.steps + 1], colors=tcolors, labels=tlabels
        ),
    )

    ev_steps, ev_text, ev_level = flight_events(flight, states)
    rec.send_columns(
        f"{prefix}events",
        indexes=_indexes(np.asarray(ev_steps, dtype=np.int64)),
        columns=rr.TextLog.columns(text=ev_text, level=ev_level),
    )
    rec.log(
        f"{prefix}outcome", rr.TextDocument(_outcome_json(outcome), media_type=rr.MediaType.TEXT), static=True
    )


def flight_events(flight: _Flight, states: np.ndarray) -> tuple[list[int], list[str], list[str]]:
    """The events of a flight as (step, text, level) columns, in step order: one end entry per
    MAV (at its end_step; still-flying MAVs at the episode's last state) and one entry per
    change of the target state (at the state where the new value first appears)."""
    rows: list[tuple[int, int, str, str]] = []  # (step, order, text, level)
    for i, mid in enumerate(flight.mav_ids):
        k = int(flight.end_step[i])
        reason = END_REASON_NAMES[int(flight.end_reason[i])]
        when = f"step {k} ({k * STEP_S:.1f} s)"
        if reason == "flying":
            rows.append((k, 0, f"MAV {mid} still flying when the episode ended at {when}", "INFO"))
        elif reason == "tag":
            td = flight.tag_distance[i]
            if td is None:
                dist = "tag distance unknown"
            else:
                dist = f"{td:.2f} m from the target ({'hit' if td <= TAG_RADIUS_M else 'miss'}, "
                dist += f"tag radius {TAG_RADIUS_M} m)"
            rows.append((k, 0, f"MAV {mid} tagged at {when}: {dist}", "INFO"))
        else:
            level = "WARN" if reason in _CRASHES else "INFO"
            rows.append((k, 0, f"MAV {mid} ended at {when}: {reason}", level))
    for k in np.flatnonzero(states[1:] != states[:-1]) + 1:
        old, new = int(states[k - 1]), int(states[k])
        by = [
            str(mid)
            for i, mid in enumerate(flight.mav_ids)
            if flight.end_reason[i] == TAG
            and flight.end_step[i] == k
            and flight.tag_distance[i] is not None
            and flight.tag_distance[i] <= TAG_RADIUS_M
        ]
        who = f" by MAV {', '.join(by)}" if by and new != UNTAGGED else ""
        if new == UNTAGGED:
            text = f"target untagged again at step {k} (tag window expired)"
        else:
            text = f"target {TARGET_STATE_NAMES[new]}{who} at step {k} (was {TARGET_STATE_NAMES[old]})"
        rows.append((int(k), 1, text, "INFO"))
    rows.sort(key=lambda r: (r[0], r[1]))
    return [r[0] for r in rows], [r[2] for r in rows], [r[3] for r in rows]


def _sonar_rays(
    pos: np.ndarray, heading: np.ndarray, ranges_cm: np.ndarray, color: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """(K*3, 2, 2) ray segments and (K*3, 4) colours for K sensing steps (left, front, right)."""
    k = pos.shape[0]
    ang = heading[:, None] + np.asarray(SONAR_OFFSETS_RAD)[None, :]  # (K, 3)
    hit = ranges_cm <= SONAR_RANGE_CM
    length = np.where(hit, ranges_cm / 100.0, SONAR_RANGE_M)
    tips = pos[:, None, :] + length[..., None] * np.stack([np.sin(ang), np.cos(ang)], axis=-1)
    rays = np.stack([np.broadcast_to(pos[:, None, :], tips.shape), tips], axis=2).reshape(k * 3, 2, 2)
    hit_color = color.copy()
    hit_color[3] = 230
    colors = np.where(hit.reshape(-1, 1), hit_color, np.array(RAY_MISS_COLOR, np.uint8)).astype(np.uint8)
    return rays, colors


def _log_map(rec: rr.RecordingStream, prefix: str, m: MapData) -> None:
    w, h = m.width_m, m.height_m
    rec.log(f"{prefix}world", rr.Transform3D(scale=[1.0, -1.0, 1.0]), static=True)  # y-up on screen
    rec.log(
        f"{prefix}world/map/boundary",
        rr.LineStrips2D([[[0, 0], [w, 0], [w, h], [0, h], [0, 0]]], colors=BOUNDARY_COLOR, radii=LINE_RADIUS),
        static=True,
    )
    for i, poly in enumerate(m.buildings):
        rings = [np.asarray(r.coords, dtype=np.float64)[:, :2] for r in (poly.exterior, *poly.interiors)]
        rec.log(
            f"{prefix}world/map/buildings/{i}",
            rr.LineStrips2D(rings, colors=BUILDING_COLOR, radii=LINE_RADIUS),
            static=True,
        )
    if m.enclosure is not None:
        ring = np.asarray(m.enclosure.exterior.coords, dtype=np.float64)[:, :2]
        rec.log(
            f"{prefix}world/map/enclosure",
            rr.LineStrips2D([ring], colors=ENCLOSURE_COLOR, radii=LINE_RADIUS),
            static=True,
        )


def _flight_container(
    prefix: str, mav_ids: Sequence[int], m: MapData, *, name: str = "flight", side_panel: str = "full"
) -> rrb.Container:
    """The layout of one flight: the map view (y-up via the world transform, trails revealed
    up to the time cursor), and beside it energy, events and the outcome."""
    origin = prefix.rstrip("/") or "/"
    reveal = rrb.VisibleTimeRanges(
        [
            rrb.VisibleTimeRange(
                "step", start=rrb.TimeRangeBoundary.infinite(), end=rrb.TimeRangeBoundary.cursor_relative()
            ),
            rrb.VisibleTimeRange(
                "sim_time",
                start=rrb.TimeRangeBoundary.infinite(),
                end=rrb.TimeRangeBoundary.cursor_relative(),
            ),
        ]
    )
    margin = 0.03 * max(m.width_m, m.height_m)
    view = rrb.Spatial2DView(
        origin=origin,
        contents="$origin/world/**",
        name=name,
        visual_bounds=rrb.VisualBounds2D(
            x_range=[-margin, m.width_m + margin], y_range=[-m.height_m - margin, margin]
        ),
        overrides={f"/{prefix}world/mav/{mid}/trail": reveal for mid in mav_ids},
    )
    side: list[rrb.View] = [
        rrb.TextLogView(origin=f"{prefix}events", name="events"),
        rrb.TextDocumentView(origin=f"{prefix}outcome", name="outcome"),
    ]
    if side_panel == "full":
        side.insert(0, rrb.TimeSeriesView(origin=f"{prefix}mav", name="energy"))
    return rrb.Horizontal(view, rrb.Vertical(*side), column_shares=[3, 1], name=name)


# --------------------------------------------------------------------------------------------
# Helpers


def _check_dir(path: Path) -> None:
    if not path.parent.is_dir():
        raise FileNotFoundError(f"cannot write {path}: no directory {path.parent}")


def _json_default(v: Any) -> Any:
    if isinstance(v, np.generic):
        return v.item()
    if isinstance(v, np.ndarray):
        return v.tolist()
    raise TypeError(f"{type(v).__name__} is not JSON serialisable")


def _outcome_json(outcome: Mapping[str, Any]) -> str:
    return json.dumps(outcome, indent=2, default=_json_default)


def _new_stream(recording_id: str) -> rr.RecordingStream:
    rec = rr.RecordingStream(APPLICATION_ID, recording_id=recording_id, send_properties=False)
    rec.set_log_time_enabled(False)
    rec.set_log_tick_enabled(False)
    return rec


def _finish(rec: rr.RecordingStream) -> None:
    """Flush everything to the file and close it (writes rerun's footer)."""
    rec.flush()
    rec.disconnect()


def _indexes(ks: np.ndarray) -> list[rr.TimeColumn]:
    return [rr.TimeColumn("step", sequence=ks), rr.TimeColumn("sim_time", duration=ks * STEP_S)]


def _dim(color: np.ndarray) -> np.ndarray:
    grey = np.array([128, 128, 128], dtype=np.float64)
    rgb = (0.5 * color[:3].astype(np.float64) + 0.5 * grey).round()
    return np.r_[rgb, ENDED_ALPHA].astype(np.uint8)


def _flight_prefix(generation: int) -> str:
    return f"flights/gen_{generation:05d}/"


def _is_number(v: Any) -> bool:
    return isinstance(v, (bool, int, float, np.bool_, np.integer, np.floating))


def _entity_part(name: str) -> str:
    """A history field name as one entity-path part (anything odd becomes '_')."""
    return re.sub(r"[^A-Za-z0-9_.\-]", "_", str(name)) or "_"


def _flight_recording_id(m: MapData, flight: _Flight, outcome: Mapping[str, Any]) -> str:
    tr, s, k = flight.trace, flight.slot, flight.steps + 1
    h = hashlib.sha256()
    h.update(m.name.encode())
    h.update(json.dumps(outcome, sort_keys=True, default=_json_default).encode())
    h.update(json.dumps(flight.mav_ids).encode())
    for a in (tr.pos_m[s, :k], tr.heading_rad[s, :k], tr.target_m[s, :k]):
        h.update(np.ascontiguousarray(a).tobytes())
    return str(uuid.uuid5(_ID_NAMESPACE, "flight:" + h.hexdigest()))
