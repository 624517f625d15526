"""The swarm's zenoh bus is closed (``sitl.bus``, ``sitl.bus_config``, ``sitl.credentials``): a session
without the swarm's credentials, or with the previous swarm's, is refused; a member can publish only
its own keys and read only its role's; every message is authenticated and checked, so an insider
sending garbage, NaN or wrong steps changes nothing; the credentials never appear on a command line,
in an environment or in a file that outlives the swarm.

The flights are lockstep and compared with the batch evaluator: a forged message that got through
would change the outcome."""

from __future__ import annotations

import math
import os
import struct
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from maps.loader import load_map
from sitl.bus import Bus, BusError
from sitl.bus_messages import BroadcastMsg, MoveMsg, StateMsg, TraceRowMsg
from sitl.credentials import Credentials, make_swarm_credentials, read_credentials_file
from sitl.launch import RECORD_GRACE_S
from sitl.params import FLYING, MAX_TURN_RAD
from sitl.signal_msg import SignalMsg
from sitl.swarm import pick_base_port
from tests.conftest import (
    SwarmRun,
    batch_reference,
    homing_genome,
    read_outcome,
    save_test_genome,
    strip_swarm_extras,
    swarm_marker,
    wait_for_line,
    wait_until,
    with_signal,
)

pytestmark = pytest.mark.swarm

PLAIN = load_map("plain")
REFUSED_S = 1.0  # connect timeout of a session that must be refused (the default waits 60 s)


def _swarm(tmp_path: Path, name: str, *extra: str, seed: int = 1) -> tuple[SwarmRun, Path, dict]:
    genome = homing_genome(False, noise=0.5, seed=1, diagonal_m=PLAIN.diagonal_m)
    ref, _ = batch_reference(PLAIN, genome, seed=seed, cooperative=False, evader_divisor=None)
    gpath = save_test_genome(tmp_path / f"{name}.npz", genome, False)
    creds = tmp_path / f"{name}-creds"
    run = SwarmRun(
        [
            "--count",
            "4",
            "--genome",
            str(gpath),
            "--map",
            "plain",
            "--seed",
            str(seed),
            "--base-port",
            "0",
            "--export-credentials",
            str(creds),
            "--outcome",
            str(tmp_path / f"{name}.json"),
            "--command-timeout",
            "20",
            "--lost-timeout",
            "40",
            *extra,
        ],
        tmp_path / f"{name}.log",
    )
    return run, creds, ref


def _where(creds_dir: Path) -> dict:
    return read_credentials_file(creds_dir / "gs.json").swarm


def _session(
    creds_dir: Path,
    member: str | None,
    *,
    password: str | None = None,
    creds: Credentials | None = None,
    timeout_s: float = 30.0,
) -> Bus:
    where = _where(creds_dir)
    if creds is None and member is not None:
        creds = read_credentials_file(creds_dir / f"{member}.json")
        if password is not None:
            creds = Credentials(
                creds.role, creds.instance, creds.user, password, creds.bus_key, creds.link_key
            )
    return Bus.open_client(where["zenoh_port"], where["prefix"], creds, connect_timeout_s=timeout_s)


def test_outsiders_and_the_previous_swarms_credentials_are_refused(tmp_path):
    first, creds1, _ = _swarm(tmp_path, "first", "--realtime", "--speedup", "2")
    try:
        wait_for_line(first.log_path, "all ready", timeout=120, proc=first.proc)
        old = {m: read_credentials_file(creds1 / f"{m}.json") for m in ("gs", "vehicle0")}
        control = _session(creds1, "gs")  # a member is let in: the refusals below are the credentials'
        control.close()
    finally:
        first.kill()
    second, creds2, _ = _swarm(tmp_path, "second", "--realtime", "--speedup", "2")
    try:
        wait_for_line(second.log_path, "all ready", timeout=120, proc=second.proc)
        for label, kwargs in (
            ("no credentials", {"member": None}),
            ("a wrong password", {"member": "gs", "password": "not-the-password"}),
            ("the previous swarm's ground station", {"member": None, "creds": old["gs"]}),
            ("the previous swarm's vehicle 0", {"member": None, "creds": old["vehicle0"]}),
        ):
            t0 = time.monotonic()
            with pytest.raises(BusError, match="cannot reach the swarm's zenoh router"):
                _session(creds2, timeout_s=REFUSED_S, **kwargs).close()
            assert time.monotonic() - t0 < 30, label
        member = _session(creds2, "gs")
        member.close()
    finally:
        second.kill()


def _forge_moves(bus: Bus, i: int, stop: threading.Event, sent: list[int]) -> None:
    """Vehicle ``i``'s credentials, used to send everything a vehicle must not: moves on another
    vehicle's key, garbage, NaN, impossible values and wrong steps on its own, a state and a
    broadcast that would end the episode."""
    keys = bus.keys
    n = 0
    while not stop.is_set():
        for k in range(0, 400, 7):
            good = MoveMsg(k, 0, 100.0, 100.0, 1.0, 4000.0, 1, k + 1, 0x01, 0, 0, (10, 10, 10), 0.0)
            bus.publish(keys.move(0), good.pack())  # vehicle 0's key: the router refuses it
            bus.publish(
                keys.state,
                StateMsg(
                    k,
                    True,
                    0.0,
                    0.0,
                    2,
                    np.zeros(4),
                    np.zeros(4),
                    np.zeros(4, np.int8),
                    np.zeros(4, np.int32),
                ).pack(),
            )
            bus.publish(
                keys.broadcast,
                BroadcastMsg(
                    k, True, 0, 0, 2, np.zeros(4, np.int32), np.zeros(4, np.int32), np.zeros(4, np.uint8)
                ).pack(),
            )
            own = [
                b"\xff" * 7,
                b"",
                good.pack()[:-1],  # garbage, empty, truncated
                MoveMsg(k, i, math.nan, 1.0, 1.0, 1.0, FLYING, 0, 0, 0, 0, (1, 1, 1), 0.0).pack(),
                MoveMsg(
                    k, i, 1.0, 1.0, 7.0, 1.0, FLYING, 0, 0, 0, 0, (1, 1, 1), 0.0
                ).pack(),  # heading > 2 pi
                MoveMsg(k, i, 1.0, 1.0, 1.0, 1.0, FLYING, 0, 0, 0, 0, (1, 1, 1), 2 * MAX_TURN_RAD).pack(),
                MoveMsg(
                    k, i, 1.0, 1.0, 1.0, 1.0, 99, 0, 0, 0, 0, (1, 1, 1), 0.0
                ).pack(),  # no such end reason
                # a step that never comes (a valid move for a step that does come is vehicle i's
                # own business: its credentials are the swarm's trust in it)
                MoveMsg(k + 100000, i, 1.0, 1.0, 1.0, 1.0, FLYING, 0, 0, 0, 0, (1, 1, 1), 0.0).pack(),
                MoveMsg(k, (i + 1) % 4, 1.0, 1.0, 1.0, 1.0, FLYING, 0, 0, 0, 0, (1, 1, 1), 0.0).pack(),
            ]
            for payload in own:
                bus.publish(keys.move(i), payload)
            # the barrier: another member's ready key (refused by the router), garbage on its own
            bus.publish(keys.ready_of("vehicle", 0), b"vehicle/0/1")
            bus.publish(keys.ready_of("vehicle", i), b"\xff/not/a/ready")
            bus.publish(keys.ready_of("vehicle", i), f"vehicle/{(i + 1) % 4}/1".encode())
            n += 6 + len(own)
        sent[0] = n
        stop.wait(0.02)  # a steady stream, not a flood that would only slow the flight down


def test_an_insider_can_neither_forge_others_keys_nor_get_garbage_through(tmp_path):
    run, creds, ref = _swarm(tmp_path, "swarm", "--record", str(tmp_path / "rec"))
    stop = threading.Event()
    sent = [0]
    buses = []
    try:
        wait_until(
            lambda: (creds / "gs.json").is_file(),
            "the exported credentials (gs.json is the last)",
            60,
            run.proc,
        )
        forger = _session(creds, "vehicle1")
        buses.append(forger)
        snoop = _session(creds, "autopilot0")  # an autopilot must not read the vehicles' state
        buses.append(snoop)
        wide = _session(creds, "vehicle2")  # nor a vehicle anything beyond its role
        buses.append(wide)
        snoop.subscribe(snoop.keys.state)
        wide.subscribe(f"{wide.keys.prefix}/**")
        th = threading.Thread(target=_forge_moves, args=(forger, 1, stop, sent), daemon=True)
        th.start()
        rc, _ = run.wait(timeout=180)
        stop.set()
        th.join(timeout=30)
    finally:
        stop.set()
        run.kill()
        for b in buses:  # an open zenoh session would hold the interpreter at its exit
            b.close()
    assert rc == 0, run.stderr()
    assert sent[0] > 100
    got = read_outcome(tmp_path / "swarm.json")
    assert strip_swarm_extras(got) == ref  # nothing forged changed the flight
    assert got["refused_bus_messages"] > 0  # the garbage reached the arbiter and was refused
    assert snoop.get(0) is None  # no state for the autopilot's session
    seen = []
    while (item := wide.get(0)) is not None:
        seen.append(item[0])
    assert all(k == wide.keys.state for k in seen), set(seen)  # vehicle 2 may read the state, nothing else


def _forge_signals(outsiders: list[Bus], insider: Bus, stop: threading.Event, sent: list[int]) -> None:
    """Signals (``sitl.signal_msg``) from those who may not send them: a vehicle, the ground
    station and another autopilot on autopilot 0's key, valid-looking for every step (the router
    must refuse them); and from autopilot 1 on its own key, everything its checks refuse: garbage,
    NaN, a value outside [0, 1] or off the wire's levels, the wrong number of channels, a step that
    never comes, another instance's number.

    Paced (one step's forgeries every 5 ms, about 2,000 messages a second): unpaced, tens of
    thousands a second, the four autopilots spent the flight checking them (27 s instead of 7 s
    on a quiet machine; on a loaded one the swarm stalled past the test's timeout). A member that
    floods its own key is outside the bus's threat model (docs/swarm.md "The closed bus")."""
    n = 0
    k = 0
    own = insider.keys.signal(1)
    while not stop.is_set():
        for bus in outsiders:
            bus.publish(bus.keys.signal(0), SignalMsg(k, 0, np.array([1.0])).pack())
        for payload in (
            b"\xff" * 5,
            b"",
            SignalMsg(k, 1, np.array([math.nan])).pack(),
            SignalMsg(k, 1, np.array([1.5])).pack(),
            SignalMsg(k, 1, np.array([0.3])).pack(),  # not a multiple of 1/255
            SignalMsg(k, 1, np.array([0.0, 1.0])).pack(),
            SignalMsg(k + 100000, 1, np.array([1.0])).pack(),
            SignalMsg(k, 2, np.array([1.0])).pack(),
        ):
            insider.publish(own, payload)
        n += len(outsiders) + 8
        sent[0] = n
        k = (k + 1) % 400
        stop.wait(0.005)


def test_signals_travel_only_between_the_swarms_autopilots(tmp_path):
    """With signals on, only autopilot i may publish ``signal/<i>``: forgeries from a vehicle, the
    ground station and another autopilot never reach a listener, the garbage an insider sends on
    its own key is refused by the autopilots' checks, and the flight is the batch world's."""
    genome = with_signal(homing_genome(True, diagonal_m=PLAIN.diagonal_m), True, 5)
    target_at = (PLAIN.width_m / 2 - 30.0, PLAIN.height_m / 2 + 15.0)
    ref, _ = batch_reference(
        PLAIN, genome, seed=0, cooperative=True, evader_divisor=None, target_xy=target_at, signals=1
    )
    gpath = save_test_genome(tmp_path / "g.npz", genome, True, signals=1)
    creds = tmp_path / "creds"
    run = SwarmRun(
        ["--count", "4", "--genome", str(gpath), "--map", "plain", "--seed", "0", "--cooperative"]
        + ["--signals", "1", "--target-at", f"{target_at[0]!r},{target_at[1]!r}", "--base-port", "0"]
        + ["--export-credentials", str(creds), "--outcome", str(tmp_path / "swarm.json")]
        + ["--command-timeout", "20", "--lost-timeout", "40"],
        tmp_path / "swarm.log",
    )
    stop = threading.Event()
    sent = [0]
    buses = []
    try:
        wait_until(lambda: (creds / "gs.json").is_file(), "the exported credentials", 60, run.proc)
        outsiders = [_session(creds, m) for m in ("vehicle2", "gs", "autopilot3")]
        insider = _session(creds, "autopilot1")
        listener = _session(creds, "autopilot2")  # hears what autopilot 2 would hear
        vehicle_ear = _session(creds, "vehicle0")  # a vehicle may not listen to signals
        buses += [*outsiders, insider, listener, vehicle_ear]
        listener.subscribe(listener.keys.signal_all)
        vehicle_ear.subscribe(vehicle_ear.keys.signal_all)
        th = threading.Thread(target=_forge_signals, args=(outsiders, insider, stop, sent), daemon=True)
        th.start()
        rc, _ = run.wait(timeout=180)
        stop.set()
        th.join(timeout=30)
    finally:
        stop.set()
        run.kill()
        for b in buses:
            b.close()
    assert rc == 0, run.stderr()
    assert sent[0] > 100
    assert strip_swarm_extras(read_outcome(tmp_path / "swarm.json")) == ref  # nothing forged got in
    heard = []
    while (item := listener.get(0)) is not None:
        heard.append(item)
    real = [SignalMsg.unpack(p) for key, p in heard if key == listener.keys.signal(0)]
    assert real and all(m is not None and m.i == 0 and m.k < 1000 for m in real)
    assert len({m.k for m in real}) == len(real)  # autopilot 0's own, one per step: no forgery
    assert any(key == listener.keys.signal(1) for key, _ in heard)  # the insider's garbage got through
    assert vehicle_ear.get(0) is None


def test_credentials_are_never_on_a_command_line_in_an_environment_or_left_on_disk(tmp_path):
    run, creds, _ = _swarm(
        tmp_path, "swarm", "--realtime", "--speedup", "2", "--record", str(tmp_path / "rec")
    )
    marker = swarm_marker(run.proc.pid)
    try:
        wait_for_line(run.log_path, "all ready", timeout=120, proc=run.proc)
        secrets = set()
        for f in creds.glob("*.json"):
            c = read_credentials_file(f)
            secrets |= {c.password.encode(), c.bus_key.hex().encode()}
            if c.link_key:
                secrets.add(c.link_key.hex().encode())
        assert len(secrets) >= 9
        scanned = 0
        for d in Path("/proc").iterdir():
            if not d.name.isdigit():
                continue
            try:
                cmdline = (d / "cmdline").read_bytes()
                environ = (d / "environ").read_bytes()
            except OSError:
                continue
            if marker.encode() in cmdline.replace(b"\0", b" ") or int(d.name) == run.proc.pid:
                scanned += 1
            for s in secrets:
                assert s not in cmdline and s not in environ, f"pid {d.name}"
        assert scanned >= 10  # the launcher, the arbiter, 4 vehicles, 4 autopilots, the ground station
        os.killpg(run.pgid, 2)
        # A recorded swarm may take up to the launcher's own RECORD_GRACE_S to store its record
        # after a Ctrl-C (about 3 s on a quiet machine; it came near 30 s at load 20, where a
        # 30 s wait once ran out): wait past that bound, not on it.
        run.wait(timeout=RECORD_GRACE_S + 30)
    finally:
        run.kill()
    assert not list(creds.glob("*.json"))  # the exported credentials went with the swarm
    tmp = Path(os.environ.get("TMPDIR", "/tmp"))
    assert not list(tmp.glob("mavswarm-bus-*"))  # the router's dictionary lived only for its open


# ------------------------------------------------------------------------------- in one process
def test_a_message_without_the_bus_keys_tag_is_dropped_and_counted():
    creds = make_swarm_credentials(1)
    port = pick_base_port(1) + 9
    router = Bus.open_router(port, "mavswarm/hmac-test", creds["arbiter"], 1)
    router.subscribe(router.keys.move(0))
    honest = Bus.open_client(port, "mavswarm/hmac-test", creds["vehicle0"], connect_timeout_s=10)
    c = creds["vehicle0"]
    wrong_key = Bus.open_client(
        port,
        "mavswarm/hmac-test",
        Credentials(c.role, c.instance, c.user, c.password, b"\x00" * 32),
        connect_timeout_s=10,
    )
    try:
        deadline = time.monotonic() + 20
        got = []
        # Both sessions publish until the router has had one of each (the subscription takes a
        # moment to reach each publisher): the honest one delivered, the wrong-key one refused.
        while not (got and router.refused) and time.monotonic() < deadline:
            wrong_key.publish(router.keys.move(0), b"forged")
            honest.publish(router.keys.move(0), b"honest")
            item = router.get(0.2)
            while item is not None:
                got.append(item[1])
                item = router.get(0)
        assert got and set(got) == {b"honest"}
        assert router.refused > 0
    finally:
        for b in (wrong_key, honest, router):
            b.close()


def test_message_checks_name_what_is_wrong():
    n = 2
    z, zi8, zi32 = np.zeros(n), np.zeros(n, np.int8), np.zeros(n, np.int32)
    assert StateMsg(3, False, 1.0, 1.0, 0, z, z, zi8, zi32).check(n, 3) is None
    assert "step 4, expected 3" in StateMsg(4, False, 1.0, 1.0, 0, z, z, zi8, zi32).check(n, 3)
    assert "MAVs" in StateMsg(
        3, False, 1.0, 1.0, 0, np.zeros(3), np.zeros(3), np.zeros(3, np.int8), np.zeros(3, np.int32)
    ).check(n, 3)
    assert "finite" in StateMsg(3, False, math.inf, 1.0, 0, z, z, zi8, zi32).check(n, 3)
    assert "code" not in (StateMsg(3, False, 1.0, 1.0, 0, z, z, zi8, zi32).check(n, 3) or "")
    assert "unknown" in StateMsg(3, False, 1.0, 1.0, 7, z, z, zi8, zi32).check(n, 3)
    ok = MoveMsg(5, 1, 1.0, 2.0, 0.5, 100.0, FLYING, 0, 0, 1, 2, (3001, 3001, 3001), MAX_TURN_RAD)
    assert ok.check(1, 5) is None
    for bad, what in (
        (MoveMsg(5, 0, 1.0, 2.0, 0.5, 100.0, FLYING, 0, 0, 1, 2, (1, 1, 1), 0.0), "vehicle 0 on"),
        (MoveMsg(6, 1, 1.0, 2.0, 0.5, 100.0, FLYING, 0, 0, 1, 2, (1, 1, 1), 0.0), "step 6"),
        (MoveMsg(5, 1, math.nan, 2.0, 0.5, 100.0, FLYING, 0, 0, 1, 2, (1, 1, 1), 0.0), "finite"),
        (MoveMsg(5, 1, 1.0, 2.0, 0.5, 100.0, FLYING, 0, 0x80, 1, 2, (1, 1, 1), 0.0), "flag"),
        (MoveMsg(5, 1, 1.0, 2.0, 0.5, 100.0, FLYING, 0, 0, 1, 2, (1, 1, 4000), 0.0), "sonar"),
    ):
        assert what in bad.check(1, 5)
    b = BroadcastMsg(2, False, 0, 0, 1, zi32, zi32, np.zeros(n, np.uint8))
    assert b.check(n, 2) is None and "step" in b.check(n, 3)
    assert "flag" in BroadcastMsg(2, False, 0, 0, 1, zi32, zi32, np.full(n, 2, np.uint8)).check(n, 2)
    row = TraceRowMsg(
        1,
        1.0,
        1.0,
        0,
        z,
        z,
        z,
        z,
        np.full(n, np.nan),
        z,
        zi8,
        zi32,
        np.zeros((n, 3), np.int32),
        np.zeros(n, bool),
    )
    assert row.check(n) is None  # a NaN tag distance means "did not tag"
    assert TraceRowMsg.unpack(row.pack()).check(n) is None
    assert StateMsg.unpack(b"\x01" + struct.pack("<I", 1)) is None  # too short: not a message at all


def test_message_checks_refuse_what_numpy_refuses():
    """The checks' builtin form (``sitl.bus_messages._out_of``: sum, min, max) refuses exactly the arrays
    that a test of every value with numpy refuses: NaN or an infinity anywhere, first or last
    (where min and max alone would be fooled by NaN), a value just out of range, none in range."""
    n, big = 5, 1e7
    zi8, zi32 = np.zeros(n, np.int8), np.zeros(n, np.int32)
    for bad in (math.nan, math.inf, -math.inf, big * (1 + 1e-15), -2 * big, None):
        for at in range(n):
            x = np.linspace(-big, big, n)
            if bad is not None:
                x[at] = bad
            want = not (np.all(np.isfinite(x)) and not np.any(np.abs(x) > big))
            got = StateMsg(3, False, 1.0, 1.0, 0, x, np.zeros(n), zi8, zi32).check(n, 3)
            assert (got is not None) == want, (bad, at, got)
            both = x.copy()
            both[(at + 1) % n] = math.inf if bad is not None and bad != bad else math.nan
            assert StateMsg(3, False, 1.0, 1.0, 0, np.zeros(n), both, zi8, zi32).check(n, 3) is not None
    for at in range(n):
        e = np.zeros(n, np.int32)
        e[at] = 4
        assert "end step" in StateMsg(3, False, 1.0, 1.0, 0, np.zeros(n), np.zeros(n), zi8, e).check(n, 3)
        e[at] = 3
        assert StateMsg(3, False, 1.0, 1.0, 0, np.zeros(n), np.zeros(n), zi8, e).check(n, 3) is None
        r = np.zeros(n, np.int8)
        r[at] = -1
        assert "unknown" in StateMsg(3, False, 1.0, 1.0, 0, np.zeros(n), np.zeros(n), r, zi32).check(n, 3)
    assert "finite" in StateMsg(3, False, 1.0, math.nan, 0, np.zeros(n), np.zeros(n), zi8, zi32).check(n, 3)
