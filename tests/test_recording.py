"""Rerun recordings: flights and evolution runs are written to .rrd files and read back.

rerun-sdk 0.41 has no ``rerun.dataframe`` module (and its DataFusion-based ``ChunkStore.reader``
needs the ``datafusion`` package, which is not installed), so these tests read the files with
``rerun.chunk.RrdReader``: every chunk with its entity path, static flag and Arrow record batch.
Rows of one entity may be split over several chunks; the helpers below add them up.
"""

import json
import math
import time
from collections import defaultdict
from pathlib import Path

import numpy as np
import pyarrow as pa
import pytest
from rerun.chunk import RrdReader

from evolve.evaluator import BatchEvaluator, Trace
from ground_station.recording import EvolutionRecorder, write_flight_rrd
from maps.loader import load_map
from sitl.outcome import outcome_dict, outcome_from_stats
from sitl.params import (
    ENERGY,
    ENERGY_PER_STEP,
    ENERGY_START,
    SONAR_NO_HIT_CM,
    STEP_LENGTH_M,
    STEP_S,
)

FULL_STEPS = 2336  # the last step an energy budget of 5000 can pay for (docs/MODEL.md)


class Rrd:
    """What a .rrd file holds: temporal and static record batches per entity path."""

    def __init__(self, path: Path) -> None:
        self.path = Path(path)
        reader = RrdReader(self.path)
        self.recordings = reader.recordings()
        self.blueprints = reader.blueprints()
        self.temporal: dict[str, list] = defaultdict(list)
        self.static: dict[str, list] = defaultdict(list)
        for chunk in reader.stream():
            (self.static if chunk.is_static else self.temporal)[chunk.entity_path].append(
                chunk.to_record_batch()
            )
        self.footer_ok = len(reader.store()) > 0  # LazyStore needs rerun's footer (manifest)
        self.blueprint: dict[str, list] = defaultdict(list)  # blueprint column -> its values
        for store in self.blueprints:
            for chunk in reader.stream(store=store):
                batch = chunk.to_record_batch()
                for name in batch.schema.names:
                    if ":" in name:
                        rows = [v for v in batch.column(name).to_pylist() if v]
                        self.blueprint[name].extend(v[0] if len(v) == 1 else v for v in rows)

    def rows(self, entity: str) -> int:
        """Rows of the entity's data (a MAV's show_labels switches are not counted)."""
        return sum(
            b.num_rows
            for b in self.temporal.get("/" + entity, [])
            if any(":" in n and n != "Points2D:show_labels" for n in b.schema.names)
        )

    def column(self, entity: str, name: str) -> list:
        """The column's values over every chunk, None in chunks without it."""
        out: list = []
        for b in self.temporal.get("/" + entity, []):
            if name not in b.schema.names:
                out.extend([None] * b.num_rows)
                continue
            col = b.column(name)
            if pa.types.is_duration(col.type):  # sim_time: nanoseconds as int
                col = col.cast(pa.int64())
            out.extend(col.to_pylist())
        return out

    def sorted_by_step(self, entity: str, name: str, timeline: str = "step") -> list:
        steps = self.column(entity, timeline)
        values = self.column(entity, name)
        return [v for _, v in sorted(zip(steps, values), key=lambda sv: sv[0]) if v is not None]

    def static_value(self, entity: str, name: str) -> list:
        """The rows (each a list of instances) of a static column."""
        return [
            v for b in self.static["/" + entity] if name in b.schema.names for v in b.column(name).to_pylist()
        ]

    def timelines(self, entity: str) -> set[str]:
        return {
            n
            for b in self.temporal["/" + entity]
            for n in b.schema.names
            if n in ("step", "sim_time", "generation", "log_time", "log_tick")
        }


def _events(rrd: Rrd, prefix: str = "") -> list[str]:
    return [t for row in rrd.sorted_by_step(f"{prefix}events", "TextLog:text") for t in row]


def _target_transitions(trace: Trace, slot: int, steps: int) -> int:
    s = trace.target_state[slot, : steps + 1]
    return int(np.count_nonzero(s[1:] != s[:-1]))


@pytest.fixture(scope="module")
def downtown():
    return load_map("downtown")


@pytest.fixture(scope="module")
def random_flight(downtown):
    """The longest-flying of 300 fixed random teams (tag output biased off), traced on seed 0."""
    ev = BatchEvaluator(downtown, evader_divisor=3)
    layout = ev.layout
    genomes = np.random.default_rng(0).normal(0.0, 1.0, (300, layout.genome_length))
    genomes[:, layout.n_hidden * (layout.n_in + 1) + layout.n_hidden + 1] = -2.0  # tag output bias
    stats, _ = ev.evaluate(genomes, seeds=[0, 1])
    best = int(np.argmax(stats.end_step[0::2].max(axis=1)))  # episodes of seed 0
    stats, trace = ev.evaluate(genomes[best], seeds=[0, 1], trace_episodes=[0])
    outcome = outcome_from_stats(stats, 0, map_name="downtown", seed=0, cooperative=False)
    return trace, stats, outcome


def _tagging_flight(m, *, cooperative: bool, dist_m: float):
    """MAV 0 flies straight at a target placed dist_m ahead of it and tags when the (wire)
    distance rounds to 2 m or less: hidden neuron 0 reads the distance input, the tag output reads
    hidden neuron 0; steering is zero. Every other MAV flies straight towards the centre."""
    ev = BatchEvaluator(m, evader_divisor=3, cooperative=cooperative)
    lay = ev.layout
    g = np.zeros(lay.genome_length)
    g[1] = -1000.0  # hidden 0: weight on x1 (scaled distance)
    tag_out = lay.n_hidden * (lay.n_in + 1) + lay.n_hidden + 1
    g[tag_out], g[tag_out + 1] = -1.5, 10.0
    x, y, h = ev.starts[0]
    target = np.array([[x + dist_m * math.sin(h), y + dist_m * math.cos(h)]])
    stats, trace = ev.evaluate(g, seeds=[0], targets=target, trace_episodes=[0])
    return trace, outcome_from_stats(stats, 0, map_name=m.name, seed=0, cooperative=cooperative)


def _full_length_trace() -> tuple[Trace, dict]:
    """A synthetic 4-MAV episode that runs the whole energy budget (2,336 steps): each MAV
    circles (radius 100 m) in its own quarter of the plain map; sonar hits half of the time."""
    trace = Trace.empty(1, 4)
    k = np.arange(trace.pos_m.shape[1])
    rng = np.random.default_rng(0)
    for i in range(4):
        cx, cy = 150.0 + 400.0 * (i % 2), 150.0 + 400.0 * (i // 2)
        a = k * STEP_LENGTH_M / 100.0
        trace.pos_m[0, :, i, 0] = cx + 100.0 * np.cos(a)
        trace.pos_m[0, :, i, 1] = cy + 100.0 * np.sin(a)
        trace.heading_rad[0, :, i] = np.mod(-a, 2 * np.pi)
        trace.ranges_cm[0, :FULL_STEPS, i] = np.where(
            rng.random((FULL_STEPS, 3)) < 0.5, SONAR_NO_HIT_CM, rng.integers(0, 3001, (FULL_STEPS, 3))
        )
        trace.reason[0, FULL_STEPS:, i] = ENERGY
    trace.reason[0, FULL_STEPS + 1 :] = 0  # beyond the episode: zeros, as the evaluator leaves them
    trace.target_m[0, : FULL_STEPS + 1] = (355.0, 380.0)
    energy = np.subtract.accumulate(np.r_[ENERGY_START, np.full(FULL_STEPS, ENERGY_PER_STEP)])[-1]
    outcome = outcome_dict(
        map_name="plain",
        seed=0,
        cooperative=False,
        steps=FULL_STEPS,
        target_state=0,
        target_pos_m=(355.0, 380.0),
        end_reason=[ENERGY] * 4,
        end_step=[FULL_STEPS] * 4,
        end_pos_m=trace.pos_m[0, FULL_STEPS],
        energy_left=[energy] * 4,
        tag_distance_m=[np.nan] * 4,
    )
    return trace, outcome


# --------------------------------------------------------------------------------------------


def test_flight_rrd_reads_back(tmp_path, downtown, random_flight):
    trace, stats, outcome = random_flight
    steps = int(stats.steps[0])
    assert steps > 50  # a flight worth looking at
    path = write_flight_rrd(tmp_path / "flight.rrd", downtown, trace, 0, outcome)
    assert path == tmp_path / "flight.rrd"
    assert path.read_bytes()[:4] == b"RRF2"  # rerun's file magic
    assert [p.name for p in tmp_path.iterdir()] == ["flight.rrd"]  # no temporary file left behind
    rrd = Rrd(path)
    assert rrd.footer_ok
    # Named after what flew (default: the file's folder) and the episode seed.
    assert [r.application_id for r in rrd.recordings] == [
        f"mavswarm flight {tmp_path.name} seed 0 on downtown"
    ]
    assert rrd.static_value("__properties", "RecordingInfo:name") == [[f"{tmp_path.name} seed 0 on downtown"]]
    assert len(rrd.blueprints) == 1

    # The map: boundary, every building, the enclosure, the y-up transform; all static.
    assert {"/world/map/boundary", "/world/map/enclosure", "/world"} <= set(rrd.static)
    assert sum(e.startswith("/world/map/buildings/") for e in rrd.static) == len(downtown.buildings)
    assert not any(e.startswith("/world/map") for e in rrd.temporal)
    assert rrd.static_value("world", "Transform3D:scale") == [[[1.0, -1.0, 1.0]]]

    for i in range(4):
        end = int(stats.end_step[0, i])
        mav = f"world/mav/{i}"
        assert rrd.rows(mav) == end + 1  # one row per state 0..end_step
        assert rrd.timelines(mav) == {"step", "sim_time"}
        has_pos = [p is not None for p in rrd.column(mav, "Points2D:positions")]
        assert sorted(k for k, h in zip(rrd.column(mav, "step"), has_pos) if h) == list(range(end + 1))
        sim = sorted(t for t, h in zip(rrd.column(mav, "sim_time"), has_pos) if h)
        assert sim[-1] == pytest.approx(end * STEP_S * 1e9, abs=1.0)  # duration, ns
        positions = rrd.sorted_by_step(mav, "Points2D:positions")
        np.testing.assert_allclose(
            np.array([p[0] for p in positions]), trace.pos_m[0, : end + 1, i], atol=1e-4
        )
        labels = rrd.sorted_by_step(mav, "Points2D:labels")
        assert labels[0] == [f"MAV {i}"]
        assert labels[-1] == [f"MAV {i}: {outcome['mavs'][i]['end_reason']}"]
        # Labels on from state 0, off one step after an end before the episode's (no pile-up).
        shown = dict(zip(rrd.column(mav, "step"), rrd.column(mav, "Points2D:show_labels")))
        want = {0: [True]} | ({end + 1: [False]} if end < steps else {})
        assert {k: v for k, v in shown.items() if v is not None} == want
        assert rrd.rows(f"{mav}/trail") == end  # one segment per step flown
        sonar = rrd.sorted_by_step(f"{mav}/sonar", "LineStrips2D:strips")
        assert [len(r) for r in sonar] == [3] * end + [0]  # three rays a step, cleared at the end
        ray = np.array(sonar[0][1])  # front ray at state 0: from the MAV, along its heading
        r_cm = int(trace.ranges_cm[0, 0, i, 1])
        length = r_cm / 100.0 if r_cm <= 3000 else 30.0
        np.testing.assert_allclose(ray[0], trace.pos_m[0, 0, i], atol=1e-4)
        np.testing.assert_allclose(np.hypot(*(ray[1] - ray[0])), length, atol=1e-3)
        for r, ray in enumerate(("left", "front", "right")):  # the sonar's ranges, metres
            sensed = [v[0] for v in rrd.sorted_by_step(f"mav/{i}/sonar/{ray}", "Scalars:scalars")]
            want_m = np.minimum(trace.ranges_cm[0, :end, i, r], 3000) / 100.0
            np.testing.assert_allclose(sensed, want_m, atol=1e-9)
        energy = rrd.sorted_by_step(f"mav/{i}/energy", "Scalars:scalars")
        assert len(energy) == end + 1
        assert energy[-1][0] == pytest.approx(outcome["mavs"][i]["energy_left"])

    assert rrd.rows("world/target") == steps + 1
    events = _events(rrd)
    assert len(events) == 4 + _target_transitions(trace, 0, steps)
    assert json.loads(rrd.static_value("outcome", "TextDocument:text")[0][0]) == outcome
    # The layout opens on the step timeline, with a sonar plot per MAV at the sonar's full range.
    assert rrd.blueprint["TimePanelBlueprint:timeline"] == ["step"]
    assert {f"mav/{i}/sonar" for i in range(4)} <= set(rrd.blueprint["ViewBlueprint:space_origin"])
    assert [0.0, 30.0] in rrd.blueprint["ScalarAxis:range"]
    assert [f"+ $origin/{i}/energy" for i in range(4)] in rrd.blueprint["ViewContents:query"]


def test_flight_events_capture_and_tag_window(tmp_path, downtown):
    # Individual mode: MAV 0 tags within the radius and the target is captured at once.
    trace, outcome = _tagging_flight(downtown, cooperative=False, dist_m=12.0)
    assert outcome["target"]["state"] == "captured"
    rrd = Rrd(write_flight_rrd(tmp_path / "a.rrd", downtown, trace, 0, outcome))
    events = _events(rrd)
    assert _target_transitions(trace, 0, outcome["steps"]) == 1
    assert len(events) == 4 + 1
    assert any(e.startswith("MAV 0 tagged at step 7") and "(hit" in e for e in events)
    assert any(e.startswith("target captured by MAV 0 at step 7") for e in events)
    assert sum("still flying" in e for e in events) == 3
    colors = rrd.sorted_by_step("world/target", "Points2D:colors")
    assert colors[0] != colors[-1]  # untagged -> captured changes the target's colour

    # Cooperative: the first tag marks it, nobody follows within 10 steps, so it is untagged again.
    trace, outcome = _tagging_flight(downtown, cooperative=True, dist_m=12.0)
    rrd = Rrd(write_flight_rrd(tmp_path / "b.rrd", downtown, trace, 0, outcome))
    events = _events(rrd)
    assert _target_transitions(trace, 0, outcome["steps"]) == 2
    assert len(events) == 4 + 2
    steps_of = dict(zip(events, sorted(rrd.column("events", "step"))))
    assert steps_of["target tagged by MAV 0 at step 7 (was untagged)"] == 7
    assert steps_of["target untagged again at step 17 (tag window expired)"] == 17


def test_recording_ids_are_deterministic(tmp_path, downtown, random_flight):
    trace, _, outcome = random_flight
    a = Rrd(write_flight_rrd(tmp_path / "a.rrd", downtown, trace, 0, outcome)).recordings[0].recording_id
    b = Rrd(write_flight_rrd(tmp_path / "b.rrd", downtown, trace, 0, outcome)).recordings[0].recording_id
    assert a == b
    other = dict(outcome, seed=99)
    c = Rrd(write_flight_rrd(tmp_path / "c.rrd", downtown, trace, 0, other)).recordings[0].recording_id
    assert c != a
    d = Rrd(
        write_flight_rrd(tmp_path / "d.rrd", downtown, trace, 0, outcome, recording_id="given")
    ).recordings
    assert d[0].recording_id == "given"


def test_mav_ids_name_the_entities(tmp_path, downtown, random_flight):
    trace, stats, outcome = random_flight
    with_numpy = dict(
        outcome, generation=np.int64(3), best_fitness=np.float32(0.5)
    )  # extra keys, numpy typed
    rrd = Rrd(write_flight_rrd(tmp_path / "f.rrd", downtown, trace, 0, with_numpy, mav_ids=[1, 2, 3, 4]))
    doc = json.loads(rrd.static_value("outcome", "TextDocument:text")[0][0])
    assert doc["generation"] == 3 and doc["best_fitness"] == 0.5
    assert rrd.rows("world/mav/1") == int(stats.end_step[0, 0]) + 1
    assert rrd.rows("world/mav/0") == 0
    assert rrd.sorted_by_step("world/mav/4", "Points2D:labels")[0] == ["MAV 4"]


def test_refuses_a_mismatched_outcome_or_slot(tmp_path, downtown, random_flight):
    trace, _, outcome = random_flight
    wrong = json.loads(json.dumps(outcome))
    wrong["mavs"][0]["end_step"] += 1
    with pytest.raises(ValueError, match="disagree on MAV 0"):
        write_flight_rrd(tmp_path / "f.rrd", downtown, trace, 0, wrong)
    with pytest.raises(ValueError, match="slot 1 is out of range"):
        write_flight_rrd(tmp_path / "f.rrd", downtown, trace, 1, outcome)
    with pytest.raises(ValueError, match="mav_ids"):
        write_flight_rrd(tmp_path / "f.rrd", downtown, trace, 0, outcome, mav_ids=[1, 1, 2, 3])
    with pytest.raises(FileNotFoundError, match="no directory"):
        write_flight_rrd(tmp_path / "missing" / "f.rrd", downtown, trace, 0, outcome)
    assert not list(tmp_path.iterdir())


def test_full_length_flight_is_fast(tmp_path):
    trace, outcome = _full_length_trace()
    plain = load_map("plain")
    t0 = time.perf_counter()
    path = write_flight_rrd(tmp_path / "flight.rrd", plain, trace, 0, outcome)
    elapsed = time.perf_counter() - t0
    assert elapsed < 2.0, f"writing a {FULL_STEPS}-step 4-MAV flight took {elapsed:.2f} s"
    rrd = Rrd(path)
    for i in range(4):
        assert rrd.rows(f"world/mav/{i}") == FULL_STEPS + 1
        assert rrd.rows(f"world/mav/{i}/trail") == FULL_STEPS
        assert rrd.rows(f"world/mav/{i}/sonar") == FULL_STEPS + 1
        assert rrd.sorted_by_step(f"mav/{i}/energy", "Scalars:scalars")[-1][0] == pytest.approx(0.96)
    assert len(_events(rrd)) == 4


def test_evolution_recorder(tmp_path, downtown, random_flight):
    trace, stats, outcome = random_flight
    path = tmp_path / "evolution.rrd"

    def run() -> Rrd:
        with EvolutionRecorder(path, downtown, "exp_a", recording_id="mavswarm-evolve-exp_a-s3") as rec:
            for g in range(5):
                rec.log_generation(
                    g,
                    {
                        "generation": g,
                        "best_fitness": 1.0 + g,
                        "mean_fitness": np.float32(0.5 * g),
                        "success_pct": 25.0 * g,
                        "agent_steps": 600_000 + g,
                        "best_team": 7,
                        "evaluations": 40 * (g + 1),
                        "improved": g % 2 == 0,
                        "note": "text",
                        "missing": None,
                    },
                )
            rec.log_flight(0, trace, 0, outcome)
            rec.log_flight(3, trace, 0, outcome)
            with pytest.raises(ValueError, match="generation 3"):
                rec.log_flight(3, trace, 0, outcome)
        return Rrd(path)

    rrd = run()
    assert path.read_bytes()[:4] == b"RRF2"
    assert rrd.footer_ok and len(rrd.blueprints) == 1
    assert [r.application_id for r in rrd.recordings] == ["mavswarm evolution exp_a-s3"]
    assert rrd.static_value("__properties", "RecordingInfo:name") == [["exp_a-s3 evolution"]]
    # One plot per quantity: fitness together, % on its own, agent-steps on its own, the rest
    # each alone; the team index, text and None are not logged; "generation" is the time.
    series = {e for e in rrd.temporal if e.startswith("/evolution/")}
    assert series == {
        "/evolution/fitness/best_fitness",
        "/evolution/fitness/mean_fitness",
        "/evolution/percent_of_tests/success_pct",
        "/evolution/agent_steps/agent_steps",
        "/evolution/evaluations/evaluations",
        "/evolution/improved/improved",
    }
    fit = "evolution/fitness/best_fitness"
    assert rrd.rows(fit) == 5
    assert rrd.timelines(fit) == {"generation"}
    assert sorted(rrd.column(fit, "generation")) == [0, 1, 2, 3, 4]
    assert rrd.sorted_by_step(fit, "Scalars:scalars", "generation") == [[1.0], [2.0], [3.0], [4.0], [5.0]]
    pct = rrd.sorted_by_step("evolution/percent_of_tests/success_pct", "Scalars:scalars", "generation")
    assert pct == [[0.0], [25.0], [50.0], [75.0], [100.0]]  # % as given, not a fraction
    assert rrd.rows("evolution/improved/improved") == 5
    # The blueprint: a time-series view per quantity, % on 0..100, opening on the generation timeline.
    origins = [
        o
        for o, k in zip(
            rrd.blueprint["ViewBlueprint:space_origin"], rrd.blueprint["ViewBlueprint:class_identifier"]
        )
        if k == "TimeSeries"
    ]
    assert {o for o in origins if o.startswith("evolution/")} == {
        "evolution/fitness",
        "evolution/percent_of_tests",
        "evolution/agent_steps",
        "evolution/evaluations",
        "evolution/improved",
    }
    assert [0.0, 100.0] in rrd.blueprint["ScalarAxis:range"]
    assert rrd.blueprint["TimePanelBlueprint:timeline"] == ["generation"]
    for g in (0, 3):
        prefix = f"flights/gen_{g:05d}/"
        mav = prefix + "world/mav/0"
        assert rrd.rows(mav) == int(stats.end_step[0, 0]) + 1
        # On the generation timeline too (the file's default), every row at its generation.
        assert rrd.timelines(mav) == {"step", "sim_time", "generation"}
        assert set(rrd.column(mav, "generation")) == {g}
        assert set(rrd.column(prefix + "world/mav/0/trail", "generation")) == {g}
        assert len(_events(rrd, prefix)) == 4 + _target_transitions(trace, 0, int(stats.steps[0]))
        assert "/" + prefix + "world/map/boundary" in rrd.static
        assert json.loads(rrd.static_value(prefix + "outcome", "TextDocument:text")[0][0]) == outcome
    first_id = rrd.recordings[0].recording_id

    # --resume writes the file again from scratch: same logical recording, nothing doubled.
    rrd = run()
    assert rrd.recordings[0].recording_id == first_id
    assert rrd.rows(fit) == 5


def test_closed_recorder_refuses(tmp_path, downtown):
    rec = EvolutionRecorder(tmp_path / "e.rrd", downtown, "exp", recording_id="fixed")
    rec.close()
    rec.close()  # twice is fine
    with pytest.raises(RuntimeError, match="closed"):
        rec.log_generation(0, {"best_fitness": 1.0})
    assert Rrd(tmp_path / "e.rrd").recordings[0].recording_id == "fixed"


def test_application_ids_need_no_migration_by_rerun():
    """rerun rewrites an application id with '.', '/', '(' ... (warning on stderr, hash appended):
    ours keep only what it takes, so a report's flights print no warnings."""
    import re

    from ground_station.flight_recording import app_id

    got = app_id("mavswarm flight prelim-plain: best team (run s9), fresh placement 1.5/2")
    assert got == "mavswarm flight prelim-plain: best team -run s9-- fresh placement 1-5-2"
    assert re.fullmatch(r"[A-Za-z0-9 _:-]+", got)
