"""How one flight goes into a rerun recording: the entities of a traced episode and their layout.

``ground_station.recording`` owns the files (a flight's .rrd, the evolution recording) and states
the whole entity tree; this module logs one flight below an entity prefix (``log_flight``) and
builds its blueprint container (``flight_container``). A flight inside an evolution recording
also carries the ``generation`` timeline (every row at its generation), so that the flight shows
on the recording's default timeline too: the whole path flown, each MAV where it ended.

Labels: each MAV's point carries "MAV id" (and its end reason on its last row); an ended MAV's
label is switched off one step after its end, so that MAVs ended at the same spot (a capture)
leave their dimmed points but no pile of labels there. With signals (a trace whose ``signal``
field has K >= 1 channels) each MAV's label also shows what it sent at that step ("MAV 0: 0.42"),
and ``signals/mav{id}/c{c}`` plots each channel.
"""

from __future__ import annotations

import hashlib
import json
import re
import uuid
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from evolve.evaluator import Trace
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

ID_NAMESPACE = uuid.uuid5(uuid.NAMESPACE_URL, "mavswarm/ground_station/recording")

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
# The three sonar rays in SONAR_OFFSETS_RAD's order (heading - 45°, 0, + 45°; compass headings).
RAY_NAMES = ("left", "front", "right")
RAY_PLOT_COLORS = ((255, 127, 14, 255), (31, 119, 180, 255), (44, 160, 44, 255))
ENDED_ALPHA = 110
LINE_RADIUS = rr.components.Radius.ui_points(1.0)
RAY_RADIUS = rr.components.Radius.ui_points(0.75)
TRAIL_RADIUS = rr.components.Radius.ui_points(1.25)

_CRASHES = {"edge", "building", "collision"}


def mav_color(index: int) -> tuple[int, int, int, int]:
    """The colour of the index-th vehicle of a team (stable across every recording)."""
    return MAV_COLORS[index % len(MAV_COLORS)]


class Flight:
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
        self.n_signals = int(trace.signal.shape[-1])  # K signal channels (0: none)

    @classmethod
    def from_trace(
        cls, trace: Trace, slot: int, outcome: Mapping[str, Any], mav_ids: Sequence[int] | None
    ) -> Flight:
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


def log_flight(
    rec: rr.RecordingStream,
    prefix: str,
    map_data: MapData,
    flight: Flight,
    outcome: Mapping[str, Any],
    *,
    generation: int | None = None,
) -> None:
    """Log ``flight`` below ``prefix`` (the entity tree of ``ground_station.recording``); with
    ``generation``, every temporal row also at that time on the ``generation`` timeline."""

    def idx(ks: np.ndarray) -> list[rr.TimeColumn]:
        return indexes(ks, generation)

    log_map(rec, prefix, map_data)
    tr, s = flight.trace, flight.slot
    for i, mid in enumerate(flight.mav_ids):
        end = int(flight.end_step[i])
        color = np.array(mav_color(i), dtype=np.uint8)
        ks = np.arange(end + 1)
        base = f"{prefix}world/mav/{mid}"
        pos = tr.pos_m[s, : end + 1, i]

        colors = np.tile(color, (end + 1, 1))
        labels = [f"MAV {mid}"] * (end + 1)
        sent = tr.signal[s, :end, i]  # (end, K): what it sent at each step it flew
        if flight.n_signals:
            labels[:end] = [f"MAV {mid}: " + ", ".join(f"{v:.2f}" for v in row) for row in sent]
        if flight.end_reason[i] != FLYING:
            colors[-1] = _dim(color)
            labels[-1] = f"MAV {mid}: {END_REASON_NAMES[flight.end_reason[i]]}"
        rec.log(base, rr.Points2D.from_fields(radii=BODY_RADIUS_M), static=True)
        rec.send_columns(
            base, indexes=idx(ks), columns=rr.Points2D.columns(positions=pos, colors=colors, labels=labels)
        )
        # Labels on from state 0; off one step after an end before the episode's last state (the
        # end reason is in the events). Sent after the positions: at one time (the generation
        # timeline) the later row wins.
        shown = [0] + ([end + 1] if end < flight.steps else [])
        rec.send_columns(
            base,
            indexes=idx(np.asarray(shown, dtype=np.int64)),
            columns=rr.Points2D.columns(show_labels=[True, False][: len(shown)]),
        )

        segments = np.stack([pos[:-1], pos[1:]], axis=1)  # row k (1..end): state k-1 -> k
        rec.log(f"{base}/trail", rr.LineStrips2D.from_fields(radii=TRAIL_RADIUS, colors=color), static=True)
        rec.send_columns(
            f"{base}/trail", indexes=idx(ks[1:]), columns=rr.LineStrips2D.columns(strips=segments)
        )

        ranges_cm = tr.ranges_cm[s, :end, i]
        rays, ray_colors = _sonar_rays(tr.pos_m[s, :end, i], tr.heading_rad[s, :end, i], ranges_cm, color)
        rec.log(f"{base}/sonar", rr.LineStrips2D.from_fields(radii=RAY_RADIUS), static=True)
        rec.send_columns(
            f"{base}/sonar",
            indexes=idx(ks),
            columns=rr.LineStrips2D.columns(strips=rays, colors=ray_colors).partition(
                np.r_[np.full(end, 3), 0]
            ),
        )
        # The three ranges as numbers, metres (nothing in range reads as the full range).
        sensed_m = np.minimum(ranges_cm, SONAR_RANGE_CM) / 100.0
        for r, ray in enumerate(RAY_NAMES if end > 0 else ()):
            entity = f"{prefix}mav/{mid}/sonar/{ray}"
            rec.log(entity, rr.SeriesLines(colors=RAY_PLOT_COLORS[r], names=f"{ray} (m)"), static=True)
            rec.send_columns(entity, indexes=idx(ks[:-1]), columns=rr.Scalars.columns(scalars=sensed_m[:, r]))

        for c in range(flight.n_signals if end > 0 else 0):
            entity = f"{prefix}signals/mav{mid}/c{c}"
            rec.log(entity, rr.SeriesLines(colors=color, names=f"MAV {mid} c{c}"), static=True)
            rec.send_columns(entity, indexes=idx(ks[:-1]), columns=rr.Scalars.columns(scalars=sent[:, c]))

        energy = np.subtract.accumulate(np.r_[ENERGY_START, np.full(end, ENERGY_PER_STEP)])
        rec.log(f"{prefix}mav/{mid}/energy", rr.SeriesLines(colors=color, names=f"MAV {mid}"), static=True)
        rec.send_columns(
            f"{prefix}mav/{mid}/energy", indexes=idx(ks), columns=rr.Scalars.columns(scalars=energy)
        )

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
        indexes=idx(np.arange(flight.steps + 1)),
        columns=rr.Points2D.columns(
            positions=tr.target_m[s, : flight.steps + 1], colors=tcolors, labels=tlabels
        ),
    )

    ev_steps, ev_text, ev_level = flight_events(flight, states)
    rec.send_columns(
        f"{prefix}events",
        indexes=idx(np.asarray(ev_steps, dtype=np.int64)),
        columns=rr.TextLog.columns(text=ev_text, level=ev_level),
    )
    rec.log(
        f"{prefix}outcome", rr.TextDocument(outcome_json(outcome), media_type=rr.MediaType.TEXT), static=True
    )


def flight_events(flight: Flight, states: np.ndarray) -> tuple[list[int], list[str], list[str]]:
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


def log_map(rec: rr.RecordingStream, prefix: str, m: MapData) -> None:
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


def flight_container(
    prefix: str,
    mav_ids: Sequence[int],
    m: MapData,
    *,
    name: str = "flight",
    side_panel: str = "full",
    signals: int = 0,
) -> rrb.Container:
    """The layout of one flight: the map view (y-up via the world transform, trails revealed
    up to the time cursor on every timeline), and beside it energy ("full" only), each MAV's
    sonar ranges (one tab per MAV), the signals sent (with ``signals`` >= 1 channels), events
    and the outcome."""
    origin = prefix.rstrip("/") or "/"
    reveal = rrb.VisibleTimeRanges(
        [
            rrb.VisibleTimeRange(
                timeline, start=rrb.TimeRangeBoundary.infinite(), end=rrb.TimeRangeBoundary.cursor_relative()
            )
            for timeline in ("step", "sim_time", "generation")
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
    sonar = rrb.Tabs(
        *(
            rrb.TimeSeriesView(
                origin=f"{prefix}mav/{mid}/sonar",
                name=f"sonar MAV {mid} (m)",
                axis_y=rrb.ScalarAxis(range=(0.0, SONAR_RANGE_M)),
            )
            for mid in mav_ids
        ),
        name="sonar",
    )
    side: list[rrb.View | rrb.Container] = [
        sonar,
        rrb.TextLogView(origin=f"{prefix}events", name="events"),
        rrb.TextDocumentView(origin=f"{prefix}outcome", name="outcome"),
    ]
    if signals:
        side.insert(
            1,
            rrb.TimeSeriesView(
                origin=f"{prefix}signals", name="signals sent", axis_y=rrb.ScalarAxis(range=(0.0, 1.0))
            ),
        )
    if side_panel == "full":
        # One rule per MAV: rerun's entity queries know no wildcard but a trailing /**.
        energy = [f"+ $origin/{mid}/energy" for mid in mav_ids]
        side.insert(0, rrb.TimeSeriesView(origin=f"{prefix}mav", contents=energy, name="energy"))
    return rrb.Horizontal(view, rrb.Vertical(*side), column_shares=[3, 1], name=name)


def check_dir(path) -> None:  # noqa: ANN001 - a Path
    if not path.parent.is_dir():
        raise FileNotFoundError(f"cannot write {path}: no directory {path.parent}")


def _json_default(v: Any) -> Any:
    if isinstance(v, np.generic):
        return v.item()
    if isinstance(v, np.ndarray):
        return v.tolist()
    raise TypeError(f"{type(v).__name__} is not JSON serialisable")


def outcome_json(outcome: Mapping[str, Any]) -> str:
    return json.dumps(outcome, indent=2, default=_json_default)


def app_id(name: str) -> str:
    """``name`` as a rerun application id: rerun 0.41 takes letters, digits, spaces, '-', '_' and ':'
    and rewrites any other character (with a warning on stderr and a hash appended), so each of
    those becomes '-' here, quietly and the same way every time."""
    return re.sub(r"[^A-Za-z0-9 _:-]", "-", name)


def new_stream(application_id: str, recording_id: str) -> rr.RecordingStream:
    rec = rr.RecordingStream(app_id(application_id), recording_id=recording_id, send_properties=False)
    rec.set_log_time_enabled(False)
    rec.set_log_tick_enabled(False)
    return rec


def finish(rec: rr.RecordingStream) -> None:
    """Flush everything to the file and close it (writes rerun's footer)."""
    rec.flush()
    rec.disconnect()


def indexes(ks: np.ndarray, generation: int | None = None) -> list[rr.TimeColumn]:
    """The time columns of rows at states ``ks``: step, sim_time, and (in an evolution
    recording) the flight's generation on every row."""
    cols = [rr.TimeColumn("step", sequence=ks), rr.TimeColumn("sim_time", duration=ks * STEP_S)]
    if generation is not None:
        cols.append(rr.TimeColumn("generation", sequence=np.full(len(ks), int(generation), dtype=np.int64)))
    return cols


def _dim(color: np.ndarray) -> np.ndarray:
    grey = np.array([128, 128, 128], dtype=np.float64)
    rgb = (0.5 * color[:3].astype(np.float64) + 0.5 * grey).round()
    return np.r_[rgb, ENDED_ALPHA].astype(np.uint8)


def flight_recording_id(m: MapData, flight: Flight, outcome: Mapping[str, Any]) -> str:
    """A uuid of the flight's content: the map, the outcome, the MAV ids and the traced path."""
    tr, s, k = flight.trace, flight.slot, flight.steps + 1
    h = hashlib.sha256()
    h.update(m.name.encode())
    h.update(json.dumps(outcome, sort_keys=True, default=_json_default).encode())
    h.update(json.dumps(flight.mav_ids).encode())
    for a in (tr.pos_m[s, :k], tr.heading_rad[s, :k], tr.target_m[s, :k]):
        h.update(np.ascontiguousarray(a).tobytes())
    return str(uuid.uuid5(ID_NAMESPACE, "flight:" + h.hexdigest()))
