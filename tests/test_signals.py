"""Signals between MAVs (``autopilot.signals``, docs/MODEL.md "Signals"): the channel by hand with a
scripted controller defined only in tests (``tests.plugin_controller:Counter``: each MAV sends its step
count, and each teammate hears at step t what was sent at step t - 1, the strongest of the
teammates flying, none of its own); a range limit; the wire precision; genome files and the
settings that carry K; the signal message's checks. The default (no signals) is the parity
tests' business: they run unchanged."""

from __future__ import annotations

import math

import numpy as np
import pytest

from autopilot.genome_file import GenomeError, GenomeFile, load_genome, save_genome
from autopilot.network import layout_for
from evolve.evaluator import BatchEvaluator
from maps.constants import MAX_TURN_RAD
from maps.loader import load_map
from maps.wire import (
    SIGNAL_LEVELS,
    position_roundtrip_m,
    signal_roundtrip,
    signal_to_wire,
    turn_roundtrip_rad,
)
from sitl.params import FLYING
from sitl.settings import WorldSettings
from tests.plugin_controller import Counter, sent_value, steering

PLAIN = load_map("plain")


def _world(signals: int, cooperative: bool = False, **keys) -> WorldSettings:
    return WorldSettings.of(PLAIN, cooperative=cooperative, signals=signals, **keys)


def _fly(signals: int, cooperative: bool = False, **keys):
    base = 9 if cooperative else 7
    ev = BatchEvaluator(
        _world(signals, cooperative, **keys), controller=Counter(base + signals, 1, 2 + signals)
    )
    stats, tr = ev.evaluate(np.zeros((1, 1)), np.array([3]), trace_episodes=[0])
    return int(stats.steps[0]), tr


def _want_turn(heard: list[float]) -> float:
    return float(turn_roundtrip_rad((2.0 * steering(heard) - 1.0) * MAX_TURN_RAD))


def _heard(tr, t: int, i: int, signals: int, range_m: float = 0.0) -> list[float]:
    """What MAV i must hear at step t (module docstring): per channel the largest value sent at
    t - 1 by another MAV flying at t within ``range_m`` of it (GPS fixes at wire precision)."""
    n = tr.reason.shape[2]
    lat0, lon0 = PLAIN.origin_lat_deg, PLAIN.origin_lon_deg
    wire = [position_roundtrip_m(*tr.pos_m[0, t, j], lat0, lon0) for j in range(n)]
    near = [
        j
        for j in range(n)
        if j != i and tr.reason[0, t, j] == FLYING and (not range_m or math.dist(wire[i], wire[j]) <= range_m)
    ]
    return [max([sent_value(t - 1, j, c) for j in near] or [0.0]) if t > 0 else 0.0 for c in range(signals)]


def _check_turns(steps: int, tr, signals: int, range_m: float = 0.0) -> tuple[int, int]:
    """Every applied turn is the one of what the MAV must hear; returns the (step, MAV) checked and
    how many of them heard nothing."""
    checked = silent = 0
    for t in range(steps):
        for i in range(tr.reason.shape[2]):
            if tr.reason[0, t, i] != FLYING:
                continue
            heard = _heard(tr, t, i, signals, range_m)
            assert tr.turn_rad[0, t, i] == _want_turn(heard), (t, i, heard)
            checked += 1
            silent += not any(heard)
    return checked, silent


@pytest.mark.parametrize("signals,cooperative", [(1, False), (2, True)])
def test_each_teammate_hears_the_step_before(signals, cooperative):
    """At step t, MAV i hears on channel c the largest of (t - 1 + j + 10 c) / 255 over the other
    MAVs j flying at t (0 at step 0), and steers by it: every applied turn is that one."""
    steps, tr = _fly(signals, cooperative)
    checked, silent = _check_turns(steps, tr, signals)
    assert steps > 20 and checked > 4 * 20 and silent >= 4  # step 0, and a MAV flying alone
    assert len({float(tr.turn_rad[0, t, 0]) for t in range(1, 20)}) > 10  # the heard value changes
    # The trace records what each MAV sent at each step it flew (the recordings show it).
    assert tr.signal.shape == (1, tr.reason.shape[1], 4, signals)
    for t in range(steps):
        for i in np.flatnonzero(tr.reason[0, t] == FLYING):
            assert tr.signal[0, t, i].tolist() == [sent_value(t, i, c) for c in range(signals)], (t, i)


def test_out_of_range_teammates_are_not_heard():
    """With signal_range_m 60 m a teammate is heard only when near (the MAVs start at the map's
    corners, farther apart): silence at first, then the near teammates' values; with a range
    past the map's diagonal, the unlimited channel's flight."""
    from evolve.study.signal_info import samples

    steps, tr = _fly(1, signal_range_m=60.0)
    checked, silent = _check_turns(steps, tr, 1, 60.0)
    assert 4 < silent < checked
    # The signals study's reading of what each MAV heard (from the trace) is the rule's.
    got = samples(_world(1, signal_range_m=60.0), tr, np.array([steps]), np.array([3]))
    want = [
        _heard(tr, t, i, 1, 60.0) for t in range(1, steps) for i in np.flatnonzero(tr.reason[0, t] == FLYING)
    ]
    assert got.heard.tolist() == want and got.sent.shape[0] == checked
    far, tr_far = _fly(1, signal_range_m=PLAIN.diagonal_m + 1.0)
    unlimited, tr_unl = _fly(1)
    assert far == unlimited and np.array_equal(tr_far.turn_rad, tr_unl.turn_rad)


def test_wire_precision_is_one_byte():
    v = np.linspace(0.0, 1.0, 1001)
    codes = np.array([signal_to_wire(x) for x in v])
    assert codes.min() == 0 and codes.max() == SIGNAL_LEVELS == 255
    back = np.array([signal_roundtrip(x) for x in v])
    assert np.all(np.abs(back - v) <= 0.5 / SIGNAL_LEVELS + 1e-12)
    assert all(signal_roundtrip(c / 255) == c / 255 for c in range(256))  # the grid is kept
    assert signal_roundtrip(-1.0) == 0.0 and signal_roundtrip(2.0) == 1.0 and signal_roundtrip(np.nan) == 0.0


def test_settings_and_genome_files_carry_the_signals(tmp_path):
    """world.signals is left out of a record's digest-bearing config at 0, adds K inputs and
    outputs to the layout, and genome files record it (layout and scenario) and refuse a scenario
    that disagrees."""
    assert layout_for(False, signals=1).describe() == "8-15-3"
    assert layout_for(True, 18, signals=2).describe() == "11-18-4"
    assert layout_for(True) == layout_for(True, signals=0)
    with pytest.raises(ValueError, match="signals must be an integer in"):
        WorldSettings(signals=3)
    with pytest.raises(ValueError, match="signal_range_m applies only with signals"):
        WorldSettings(signal_range_m=10.0)
    world = WorldSettings.of(PLAIN, cooperative=True, signals=1, signal_range_m=40.0)
    assert "1 signal within 40 m" in world.describe()
    assert WorldSettings.from_record(world.to_record()) == world
    lay = layout_for(True, signals=1)
    g = np.zeros(lay.genome_length)
    path = save_genome(tmp_path / "g.npz", GenomeFile(genome=g, layout=lay, scenario=world.to_record()))
    gf = load_genome(path)
    assert gf.signals == 1 and gf.cooperative and gf.make_controller().n_out == 3
    with pytest.raises(GenomeError, match="signals"):
        save_genome(tmp_path / "h.npz", GenomeFile(genome=g, layout=lay, scenario={"signals": 2}))


def _s(a):
    return 0.5 + 0.5 * a / (1.0 + abs(a))


@pytest.mark.parametrize("name", ["feedforward", "elman"])
def test_signal_neurons_follow_the_genome_layout(name):
    """The signal outputs (``Policy.signals``, what the autopilot sends before wire precision) are
    output neurons 2 .. 1 + K after the tag's, laid out as the others (docs/MODEL.md): checked
    against the formula for a random 10-6-4 genome over three steps (Elman: with its memory)."""
    from autopilot.controller import Policy, make_controller

    n_in, n_h, k = 10, 6, 2
    c = make_controller(name, n_in, n_h, 2 + k)
    g = np.random.default_rng(4).normal(0.0, 1.0, c.genome_length)
    row = n_in + 1 + (n_h if name == "elman" else 0)
    pol = Policy(c, g)
    h = np.zeros(n_h)
    for t in range(3):
        x = np.random.default_rng(t).uniform(0.0, 1.0, n_in)
        o0, o1 = pol.outputs(x)
        new = np.empty(n_h)
        for j in range(n_h):
            a = g[j * row]
            for i in range(n_in):
                a += g[j * row + 1 + i] * x[i]
            if name == "elman":
                for m in range(n_h):
                    a += g[j * row + 1 + n_in + m] * h[m]
            new[j] = _s(a)
        h = new
        outs = []
        for o in range(2 + k):
            at = n_h * row + o * (n_h + 1)
            a = g[at]
            for j in range(n_h):
                a += g[at + 1 + j] * h[j]
            outs.append(_s(a))
        assert (o0, o1) == pytest.approx(outs[:2], abs=1e-12)
        assert pol.signals() == pytest.approx(outs[2:], abs=1e-12)


def test_signal_message_checks():
    """``sitl.signal_msg.SignalMsg``: round trip, and what its check refuses (the sender's own key,
    K values, a step in the receiver's window, finite, in [0, 1], on the byte's levels)."""
    from sitl.signal_msg import SignalMsg

    m = SignalMsg(7, 2, np.array([0.0, 51 / 255]))
    back = SignalMsg.unpack(m.pack())
    assert (back.k, back.i, back.values.tolist()) == (7, 2, [0.0, 51 / 255])
    assert back.check(2, 2, 6, 7) is None
    assert SignalMsg.unpack(m.pack()[:-1]) is None and SignalMsg.unpack(b"") is None
    for msg, want in (
        (m, "autopilot 2 on autopilot 1's key"),
        (SignalMsg(7, 1, np.array([0.2])), "1 signals, expected 2"),
        (SignalMsg(9, 1, np.array([0.0, 0.0])), "step 9, expected 6 to 7"),
        (SignalMsg(7, 1, np.array([np.nan, 0.0])), "not finite or outside"),
        (SignalMsg(7, 1, np.array([1.5, 0.0])), "not finite or outside"),
        (SignalMsg(7, 1, np.array([0.3, 0.0])), "off the wire's levels"),
    ):
        assert want in SignalMsg.unpack(msg.pack()).check(1, 2, 6, 7)


def _rows_of(tr, upto: int, n_sig: int):
    """The trace rows (``sitl.bus_messages.TraceRowMsg``) of states 0 .. ``upto`` of a batch trace, as the
    arbiter publishes them (row k: state k and what step k - 1 sensed, decided and sent)."""
    from sitl.bus_messages import TraceRowMsg

    n = tr.reason.shape[2]
    for k in range(upto + 1):

        def step(a, k=k):
            return a[0, k - 1] if k else np.zeros_like(a[0, 0])

        yield TraceRowMsg(
            k,
            *tr.target_m[0, k],
            int(tr.target_state[0, k]),
            tr.pos_m[0, k, :, 0],
            tr.pos_m[0, k, :, 1],
            tr.heading_rad[0, k],
            np.zeros(n),
            np.full(n, np.nan),
            step(tr.turn_rad),
            tr.reason[0, k],
            np.array(
                [np.flatnonzero(tr.reason[0, : k + 1, i] != FLYING)[:1].sum() for i in range(n)], np.int32
            ),
            step(tr.ranges_cm),
            step(tr.tag),
            step(tr.signal) if n_sig else None,
        )


def test_trace_rows_carry_the_signals_into_a_rebuilt_recording(tmp_path):
    """A trace row (``sitl.bus_messages.TraceRowMsg``) with signals carries what each MAV sent at step
    k - 1 and passes its checks; the ground station's record of an interrupted flight, rebuilt
    from the rows (``ground_station.fly_cmd.FlightRows``), plots the signals the MAVs sent, under
    the entity paths of the arbiter's own recording. Without signals a row's bytes are those of a
    row before signals. The swarm's own case: ``tests/test_swarm_lifecycle.py``."""
    from ground_station.fly_cmd import FlightRows, _write_records_from_rows
    from sitl.bus_messages import TraceRowMsg
    from tests.conftest import batch_reference, homing_genome, with_signal
    from tests.test_recording import Rrd

    base = homing_genome(True, noise=0.0, seed=0, diagonal_m=PLAIN.diagonal_m)
    world = _world(1, cooperative=True).replace(team_size=4)
    ref, tr = batch_reference(
        PLAIN, with_signal(base, True, 5), seed=0, cooperative=True, evader_divisor=None, signals=1
    )
    cut = min(ref["steps"], 40)  # interrupted there
    rows = FlightRows(1)
    for row in _rows_of(tr, cut, 1):
        back = TraceRowMsg.unpack(row.pack())
        assert back.check(4, 1) is None and back.check(4, 0) == "1 signals, expected 0"
        rows.add(back)
    assert np.array_equal(rows.trace.signal[0, :cut], tr.signal[0, :cut]) and tr.signal[0, :cut].any()
    _write_records_from_rows(tmp_path, rows.outcome(world, 0, "SIGTERM"), rows, "plain")
    rrd = Rrd(tmp_path / "flight.rrd")
    for i in range(4):
        end = min(cut, next((k for k in range(cut + 1) if tr.reason[0, k, i] != FLYING), cut))
        got = [v[0] for v in rrd.sorted_by_step(f"signals/mav{i}/c0", "Scalars:scalars")]
        assert got == tr.signal[0, :end, i, 0].tolist() and got

    # The checks of the signal field: the length the swarm's K says, finite, in [0, 1], on the wire.
    row = next(iter(_rows_of(tr, 1, 1)))
    assert "2 signals, expected 1" in TraceRowMsg(**{**row.__dict__, "signal": np.zeros((4, 2))}).check(4, 1)
    for bad, what in ((np.nan, "not finite"), (1.5, "outside [0, 1]"), (0.3, "off the wire's levels")):
        sig = np.zeros((4, 1))
        sig[2, 0] = bad
        assert what in TraceRowMsg.unpack(TraceRowMsg(**{**row.__dict__, "signal": sig}).pack()).check(4, 1)
    packed = row.pack()
    assert TraceRowMsg.unpack(packed[:-1]) is None and TraceRowMsg.unpack(packed + b"\0") is None
    plain = TraceRowMsg(**{**row.__dict__, "signal": None})
    assert plain.pack() == packed[: -(1 + 8 * 4)]  # K = 0: no trailer, today's bytes
    assert (
        TraceRowMsg.unpack(plain.pack()).n_signals == 0 and TraceRowMsg.unpack(plain.pack()).check(4) is None
    )


def test_ground_station_keeps_the_trace_row_a_stop_signal_landed_in():
    """The first trace row after the barrier (state 0) was lost when the swarm's SIGTERM landed
    while ``mav-gs fly`` handled it (its first signal check loaded a kernel for a second): the row
    was out of the inbox and never recorded, so a record rebuilt from the rows lacked state 0. A
    message taken from the bus is now handled again by the drain after the signal."""
    import queue

    from ground_station.fly_cmd import BusDrain
    from sitl.proc import Stopped

    class FakeBus:
        def __init__(self, items):
            self.inbox = queue.SimpleQueue()
            for it in items:
                self.inbox.put(it)

        def get(self, timeout):
            try:
                return self.inbox.get_nowait()
            except queue.Empty:
                return None

    got, stops = [], ["SIGTERM"]

    def handle(key, payload):
        if payload == b"0" and stops:  # the signal lands while state 0 is being checked
            raise Stopped(stops.pop())
        got.append(payload)

    drain = BusDrain(FakeBus([("p/trace", b"%d" % k) for k in range(3)]), handle)
    with pytest.raises(Stopped):
        drain()
    assert got == []
    drain(1.0)  # the drain after the signal (mav-gs fly: its wait for the final message)
    assert got == [b"0", b"1", b"2"]
    drain()
    assert got == [b"0", b"1", b"2"]  # nothing twice once handled
