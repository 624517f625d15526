"""Nothing lost: a run killed (``kill -9``), crashed or stopped with Ctrl-C at any moment and then
resumed ends with history.csv and best.npz byte-identical to an uninterrupted run with the same
seed, and with a complete evolution.rrd (every generation's row, every flight).

The subprocess tests drive ``mav-gs evolve`` itself and poll the run directory (never sleeps
tuned to a machine's speed); the in-process tests crash the trainer between checkpoints and
damage files on purpose."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from collections import defaultdict
from pathlib import Path

import numpy as np
import pytest

from evolve import run_dir as rd
from evolve.config import load_experiment, to_toml, with_overrides
from evolve.trainer import Trainer
from maps.files import atomic_write_json

TIMEOUT_S = 60.0


def small(generations: int, checkpoint_every: int, flights_every: int, tests: int = 4):
    return with_overrides(
        load_experiment("prelim-plain"),
        name="small",
        population=20,
        parents=4,
        copies=5,
        generations=generations,
        tests=tests,
        checkpoint_every=checkpoint_every,
        flights_every=flights_every,
    )


def history_rows(out: Path) -> int:
    try:
        return len(rd.read_history(out / rd.HISTORY_FILE))
    except (OSError, StopIteration, ValueError):
        return 0


def start(toml: Path, out: Path, *extra: str) -> subprocess.Popen:
    return subprocess.Popen(
        [
            sys.executable,
            "-m",
            "ground_station.cli",
            "evolve",
            "-e",
            str(toml),
            "--out",
            str(out),
            "--quiet",
            *extra,
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )


def wait_until(proc: subprocess.Popen, cond, what: str) -> None:
    deadline = time.monotonic() + TIMEOUT_S
    while not cond():
        if proc.poll() is not None:
            out, err = proc.communicate()
            pytest.fail(f"mav-gs evolve exited ({proc.returncode}) before {what}: {err[-2000:]}")
        if time.monotonic() > deadline:
            proc.kill()
            pytest.fail(f"timed out waiting for {what}")
        time.sleep(0.005)


def finish(proc: subprocess.Popen) -> tuple[int, str, str]:
    out, err = proc.communicate(timeout=TIMEOUT_S)
    return proc.returncode, out, err


def rrd_generations(path: Path) -> tuple[dict[str, list[int]], set[str]]:
    """{evolution entity: generations logged, sorted} and the set of flights/gen_NNNNN folders."""
    from rerun.chunk import RrdReader

    gens: dict[str, list[int]] = defaultdict(list)
    flights: set[str] = set()
    for ch in RrdReader(path).stream():
        ep = ch.entity_path
        if ep.startswith("/evolution/") and not ch.is_static:
            gens[ep] += ch.to_record_batch().column("generation").to_pylist()
        elif ep.startswith("/flights/"):
            flights.add(ep.split("/")[2])
    return {k: sorted(v) for k, v in gens.items()}, flights


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """An uninterrupted CLI run of the kill tests' experiment: its directory."""
    base = tmp_path_factory.mktemp("ref")
    toml = base / "small.toml"
    toml.write_text(to_toml(small(generations=120, checkpoint_every=10, flights_every=25)))
    out = base / "run"
    code, _, err = finish(start(toml, out, "--seed", "5"))
    assert code == 0, err
    return toml, out


def assert_same_results(a: Path, b: Path) -> None:
    for name in (rd.HISTORY_FILE, rd.BEST_FILE, rd.CONFIG_FILE):
        assert (a / name).read_bytes() == (b / name).read_bytes(), f"{name} differs"
    assert rd.checkpoint_generations(b)[-1] == rd.checkpoint_generations(a)[-1]


def test_kill_9_at_several_moments_then_resume_is_byte_identical(reference, tmp_path):
    """Killed before the first checkpoint, just after one and between two, resumed each time."""
    toml, ref = reference
    out = tmp_path / "run"
    stops = []
    proc = start(toml, out, "--seed", "5")
    for rows_at_least in (3, 31, 57, 88):
        wait_until(proc, lambda n=rows_at_least: history_rows(out) >= n, f"{rows_at_least} history rows")
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=TIMEOUT_S)
        ckpts = rd.checkpoint_generations(out)
        stops.append((history_rows(out), ckpts[-1] if ckpts else 0))
        proc = start(toml, out, "--resume")  # the seed comes from the run directory
    code, _, err = finish(proc)
    assert code == 0, err
    assert_same_results(ref, out)
    # The kills landed where intended: one before any checkpoint, and some after rows that the
    # latest checkpoint did not cover (recomputed on resume).
    assert stops[0][1] == 0, stops
    assert any(rows > ckpt for rows, ckpt in stops[1:]), stops
    meta = rd.read_run_json(out)
    assert meta["status"] == "finished" and len(meta["sessions"]) >= 2
    # The recording was rebuilt: every generation exactly once, every flight.
    gens, flights = rrd_generations(out / rd.RECORDING_FILE)
    ref_gens, ref_flights = rrd_generations(ref / rd.RECORDING_FILE)
    assert gens["/evolution/fitness/fitness_max"] == list(range(120))
    assert gens == ref_gens and flights == ref_flights
    assert flights == {f"gen_{g:05d}" for g in (0, 25, 50, 75, 100, 119)}


def test_ctrl_c_finishes_the_generation_prints_how_to_resume_and_exits_130(reference, tmp_path):
    toml, ref = reference
    out = tmp_path / "run"
    proc = start(toml, out, "--seed", "5")
    wait_until(proc, lambda: history_rows(out) >= 23, "23 history rows")
    proc.send_signal(signal.SIGINT)
    code, _, err = finish(proc)
    assert code == 130, err
    assert "Traceback" not in err
    assert f"mav-gs evolve --resume --out {out}" in err
    rows = history_rows(out)
    assert rd.checkpoint_generations(out)[-1] == rows, "the stop writes a checkpoint at the last generation"
    assert rd.read_run_json(out)["status"] == "interrupted"
    code, _, err = finish(start(toml, out, "--resume"))
    assert code == 0, err
    assert_same_results(ref, out)


class FakeRecorder:
    """Keeps what the trainer logs: [("gen", g, row)] and [("flight", g, outcome)]."""

    instances: list[FakeRecorder] = []

    def __init__(self, path, map_data, name, recording_id):
        self.events: list[tuple] = []
        self.recording_id = recording_id
        self.closed = False
        FakeRecorder.instances.append(self)

    def log_generation(self, generation, row):
        self.events.append(("gen", generation, dict(row)))

    def log_flight(self, generation, trace, slot, outcome):
        assert trace.pos_m.shape[0] == 1 and slot == 0
        self.events.append(("flight", generation, outcome))

    def close(self):
        self.closed = True


class Crash(Exception):
    pass


def crash_at(generation: int):
    def hook(result):
        if result.generation == generation:
            raise Crash(generation)

    return hook


def run(cfg, seed, out, **kw):
    return Trainer(cfg, seed, out, handle_sigint=False, recorder_factory=FakeRecorder, **kw).run()


def test_crash_between_checkpoints_recomputes_identically_and_rebuilds_the_recording(tmp_path):
    cfg = small(generations=20, checkpoint_every=5, flights_every=4, tests=2)
    FakeRecorder.instances.clear()
    run(cfg, 8, tmp_path / "ref")
    ref_events = FakeRecorder.instances[-1].events
    out = tmp_path / "run"
    with pytest.raises(Crash):
        run(cfg, 8, out, on_result=crash_at(13))  # generations 0..13 in history, checkpoint at 10
    assert history_rows(out) == 14 and rd.checkpoint_generations(out) == [5, 10]
    FakeRecorder.instances.clear()
    res = run(cfg, 8, out, resume=True)
    assert res.finished and res.resumed_from == 10
    assert_same_results(tmp_path / "ref", out)
    rec = FakeRecorder.instances[-1]
    assert rec.closed and rec.events == ref_events  # rebuilt rows + re-flown flights, in order
    assert [e[1] for e in rec.events if e[0] == "flight"] == [0, 4, 8, 12, 16, 19]


def test_resume_survives_a_torn_history_line_and_a_damaged_checkpoint(tmp_path):
    cfg = small(generations=20, checkpoint_every=5, flights_every=0, tests=2)
    run(cfg, 2, tmp_path / "ref")
    out = tmp_path / "run"
    with pytest.raises(Crash):
        run(cfg, 2, out, on_result=crash_at(16))
    with open(out / rd.HISTORY_FILE, "a") as fh:
        fh.write("17,12.5,3")  # a torn append
    rd.checkpoint_path(out, 15).write_bytes(b"not a checkpoint")  # unreadable: fall back to 10
    res = run(cfg, 2, out, resume=True)
    assert res.resumed_from == 10
    assert_same_results(tmp_path / "ref", out)


def test_resume_restarts_from_scratch_if_history_no_longer_matches_any_checkpoint(tmp_path):
    cfg = small(generations=12, checkpoint_every=5, flights_every=0, tests=2)
    run(cfg, 3, tmp_path / "ref")
    out = tmp_path / "run"
    with pytest.raises(Crash):
        run(cfg, 3, out, on_result=crash_at(8))
    text = (out / rd.HISTORY_FILE).read_text().splitlines(keepends=True)
    text[2] = text[2].replace(",", ";", 1)  # damage generation 1's row: no checkpoint's prefix matches
    (out / rd.HISTORY_FILE).write_text("".join(text))
    res = run(cfg, 3, out, resume=True)
    assert res.resumed_from == 0
    assert_same_results(tmp_path / "ref", out)


def test_resume_at_the_very_end_completes_the_run(tmp_path):
    """Killed after the last checkpoint but before run.json said 'finished'."""
    cfg = small(generations=10, checkpoint_every=5, flights_every=0, tests=2)
    run(cfg, 1, tmp_path / "ref")
    out = tmp_path / "run"
    run(cfg, 1, out)
    meta = rd.read_run_json(out)
    meta["status"] = "running"
    atomic_write_json(out / rd.RUN_FILE, meta)
    (out / rd.BEST_FILE).unlink()
    res = run(cfg, 1, out, resume=True)
    assert res.finished and res.resumed_from == 10
    assert_same_results(tmp_path / "ref", out)
    assert rd.is_finished(out)


def test_resume_of_a_run_killed_while_being_created_starts_it(tmp_path):
    """Only run.json was written (killed before config.toml): --resume starts the run afresh."""
    cfg = small(generations=6, checkpoint_every=5, flights_every=0, tests=2)
    run(cfg, 6, tmp_path / "ref")
    out = tmp_path / "run"
    run(cfg, 6, out, stop_after=1)
    for p in [out / rd.CONFIG_FILE, out / rd.HISTORY_FILE, out / rd.BEST_FILE, *out.glob("checkpoints/*")]:
        p.unlink()
    res = run(cfg, 6, out, resume=True)
    assert res.finished
    assert_same_results(tmp_path / "ref", out)


def test_checkpoints_hold_the_exact_optimizer_state(tmp_path):
    """A checkpoint's population is bit-identical to the one an uninterrupted run evaluates next."""
    cfg = small(generations=9, checkpoint_every=3, flights_every=0, tests=2)
    seen = {}
    run(cfg, 4, tmp_path / "run", on_result=lambda r: seen.__setitem__(r.generation, r.genomes))
    for g in (3, 6):
        ck = rd.read_checkpoint(rd.checkpoint_path(tmp_path / "run", g))
        assert np.array_equal(ck.state.population, seen[g])
        assert ck.history_bytes == len(rd.history_header(rd.history_columns(False)).encode()) + sum(
            len(line)
            for line in (tmp_path / "run" / rd.HISTORY_FILE).read_bytes().splitlines(keepends=True)[1 : g + 1]
        )


def test_second_run_in_the_same_directory_is_refused_while_one_is_running(tmp_path):
    if not hasattr(os, "fork"):
        pytest.skip("needs fcntl locks")
    import fcntl

    out = tmp_path / "run"
    out.mkdir()
    with open(out / rd.LOCK_FILE, "a+") as fh:
        fcntl.flock(fh.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        # flock locks are per open file description: a second open in this process conflicts too.
        with pytest.raises(rd.RunDirError, match="another mav-gs evolve"):
            run(small(generations=2, checkpoint_every=0, flights_every=0, tests=2), 0, out)
