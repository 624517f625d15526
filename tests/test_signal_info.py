"""What the signals carry (``evolve.study.signal_info``, ``mav-gs signals``): the plug-in mutual
information on a case of known MI and on independent data (within its shuffled null); the
evaluator's ablation hook (``sent_override``), which with the intact episode's own signals flies
it bit for bit and with zeros changes a flight the signals steer; the flight recording's signal
entities read back; and the command on a tiny finished run of B-fixed-comm on the plain map that
the test evolves (population 10, 2 tests, 1 generation): its three files, determinism, --render-only,
and bad input (a run without signals among it) as one line naming the path."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from evolve import run_dir as rd
from evolve.config import load_experiment, with_overrides
from evolve.evaluator import BatchEvaluator
from evolve.study import signal_info as si
from evolve.trainer import Trainer
from ground_station.cli import main
from maps.loader import load_map
from sitl.settings import WorldSettings
from tests.conftest import homing_genome, with_signal

PLAIN = load_map("plain")


def test_mutual_information_of_a_known_case_and_of_independent_data():
    """y = x over 4 equally likely values: 2 bits; a bit copied with 10 % flips: 1 - H(0.1) bits;
    independent draws: close to 0, within the shuffled null (p well above 0.05), while the copied
    bit is above every shuffle of it."""
    rng = np.random.default_rng(7)
    x = np.repeat(np.arange(4), 500)
    assert si.mutual_information_bits(x, x) == pytest.approx(2.0, abs=1e-12)
    flips = np.tile(np.arange(10) == 0, 2000)  # exactly one in ten, as often for 0 as for 1
    bit = np.tile(np.repeat([0, 1], 10), 1000)
    order = np.random.default_rng(3).permutation(bit.size)
    bit, noisy = bit[order], (bit ^ flips)[order]
    h = -(0.1 * math.log2(0.1) + 0.9 * math.log2(0.9))
    assert si.mutual_information_bits(bit, noisy) == pytest.approx(1.0 - h, abs=1e-9)
    groups = np.repeat(np.arange(20), 1000)  # 20 "episodes"
    dep = si.permutation_test(bit, noisy, groups, 100, np.random.default_rng(1))
    assert dep["p_value"] == pytest.approx(1 / 101) and dep["null_p95_bits"] < 0.01
    a, b = rng.integers(0, 4, 20000), rng.integers(0, 3, 20000)
    ind = si.permutation_test(a, b, groups, 100, np.random.default_rng(2))
    assert ind["mi_bits"] < 0.002 and ind["p_value"] > 0.05
    assert abs(ind["mi_bits"] - ind["null_mean_bits"]) < 0.002
    assert si.permutation_test(a, b, groups, 100, np.random.default_rng(2)) == ind  # seeded
    edges = si.quantile_edges(np.r_[np.zeros(10), np.ones(10)])
    assert edges.tolist() == [0.0]  # tied quartiles merge: two bins, {0} and (0, 1]
    assert si.signal_bin(np.array([0.0, 0.5, 1.0]), edges).tolist() == [0, 1, 1]
    assert si.signal_bin(np.arange(8) / 7, si.quantile_edges(np.arange(8) / 7)).tolist() == [
        0,
        0,
        1,
        1,
        2,
        2,
        3,
        3,
    ]


def _signalling():
    """The cooperative homing team with one signal channel, heard within 80 m, on the swarm's
    signals parity case (tests/test_swarm_parity.py: episode seed 0, the target placed near the
    map's centre, where the same team deaf to the signals flies otherwise) and 3 placements."""
    world = WorldSettings.of(PLAIN, cooperative=True, signals=1, signal_range_m=80.0)
    base = homing_genome(True, noise=0.0, seed=0, diagonal_m=PLAIN.diagonal_m)
    ev = BatchEvaluator(world)
    seeds = np.arange(4)
    targets = np.array(
        [(PLAIN.width_m / 2 - 30.0, PLAIN.height_m / 2 + 15.0)] + [ev.target_for_seed(s) for s in seeds[1:]]
    )
    return ev, with_signal(base, True, 5)[None, :], seeds, targets


def _same(a, b) -> bool:
    """Every field bit for bit (NaN where NaN: a tag distance without a tag)."""
    return all(
        np.asarray(getattr(a, f)).tobytes() == np.asarray(getattr(b, f)).tobytes()
        for f in a.__dataclass_fields__
    )


def test_the_ablation_hook_is_exact_and_off_by_default():
    ev, g, seeds, targets = _signalling()
    stats, tr = ev.evaluate(g, seeds, targets=targets, trace_episodes=range(4))
    assert np.any(tr.signal > 0)
    again, tr_again = ev.evaluate(g, seeds, targets=targets, trace_episodes=range(4), sent_override=tr.signal)
    assert _same(stats, again)  # the episode's own signals as the stand-in: the same flight
    assert all(x.tobytes() == y.tobytes() for x, y in zip(tr, tr_again, strict=True))
    zero = np.zeros_like(tr.signal)
    _, tr_zero = ev.evaluate(g, seeds, targets=targets, trace_episodes=range(4), sent_override=zero)
    assert not np.array_equal(tr_zero.turn_rad[0], tr.turn_rad[0])  # deaf, the team flies otherwise
    with pytest.raises(ValueError, match="sent_override has shape"):
        ev.evaluate(g, seeds, sent_override=np.zeros((1, 2, 4, 1)))
    silent = BatchEvaluator(WorldSettings.of(PLAIN, cooperative=True))
    _, tr0 = silent.evaluate(
        homing_genome(True, diagonal_m=PLAIN.diagonal_m)[None, :], seeds[:1], trace_episodes=[0]
    )
    assert tr0.signal.shape == (1, tr0.reason.shape[1], 4, 0)  # no signals: an empty field


def test_the_flight_recording_shows_the_signals(tmp_path):
    """Per MAV a signals/mav<i>/c0 line with what it sent at each step it flew, its map label with
    the value, and a plot of them in the layout."""
    from ground_station.recording import write_flight_rrd
    from sitl.outcome import outcome_from_stats
    from tests.test_recording import Rrd

    ev, g, seeds, targets = _signalling()
    stats, tr = ev.evaluate(g, seeds[:1], targets=targets[:1], trace_episodes=[0])
    outcome = outcome_from_stats(stats, 0, map_name="plain", seed=0, cooperative=True)
    rrd = Rrd(write_flight_rrd(tmp_path / "flight.rrd", PLAIN, tr, 0, outcome))
    for i in range(4):
        end = int(stats.end_step[0, i])
        got = [v[0] for v in rrd.sorted_by_step(f"signals/mav{i}/c0", "Scalars:scalars")]
        assert got == tr.signal[0, :end, i, 0].tolist() and end > 0
        labels = rrd.sorted_by_step(f"world/mav/{i}", "Points2D:labels")
        assert labels[0] == [f"MAV {i}: {tr.signal[0, 0, i, 0]:.2f}"]
    assert "signals" in rrd.blueprint["ViewBlueprint:space_origin"]


@pytest.fixture(scope="module")
def run(tmp_path_factory) -> Path:
    cfg = with_overrides(
        load_experiment("B-fixed-comm"),
        map="plain",
        population=10,
        parents=2,
        copies=5,
        tests=2,
        generations=1,
    )
    out = tmp_path_factory.mktemp("sig") / "B-fixed-comm-s1"
    Trainer(cfg, 1, out, handle_sigint=False).run()
    assert (out / rd.BEST_EVER_FILE).is_file()
    return out


def test_the_command_writes_its_files_deterministically(run, tmp_path, capsys):
    outs = [tmp_path / "a", tmp_path / "b"]
    for out in outs:
        argv = ["signals", str(run), "--out", str(out), "--episodes", "4", "--shuffles", "20", "--quiet"]
        assert main(argv) == 0
    assert sorted(p.name for p in outs[0].iterdir()) == ["SIGNALS.md", "signals.json", "signals.png"]
    a, b = (json.loads((o / "signals.json").read_text()) for o in outs)
    a.pop("provenance"), b.pop("provenance")
    assert a == b and a["format"] == si.SIGNALS_FORMAT
    r = a["runs"][0]
    assert r["episodes"] == 4 and r["mav_steps"] > 0 and set(r["ablation"]) == set(si.ABLATIONS)
    assert r["information"][0]["heard_vs_turn"]["shuffles"] == 20
    md = (outs[0] / "SIGNALS.md").read_text()
    (outs[0] / "SIGNALS.md").unlink()
    assert main(["signals", "--out", str(outs[0]), "--render-only"]) == 0
    assert (outs[0] / "SIGNALS.md").read_text() == md and "## B-fixed-comm" in md


def test_bad_input_is_one_line_naming_the_path(run, tmp_path, capsys):
    silent = tmp_path / "silent"
    silent.mkdir()
    for name in (rd.BEST_FILE, rd.BEST_EVER_FILE, rd.RUN_FILE):
        (silent / name).write_bytes((run / name).read_bytes())
    (silent / rd.CONFIG_FILE).write_text(
        (run / rd.CONFIG_FILE).read_text().replace("signals = 1", "signals = 0")
    )
    for path, words in ((tmp_path / "nope", "no such run directory"), (silent, "has no signals")):
        capsys.readouterr()
        assert main(["signals", str(run), str(path), "--out", str(tmp_path / "o")]) == 2
        err = capsys.readouterr().err.strip()
        assert err.count("\n") == 0 and str(path) in err and words in err
    assert main(["signals", str(run), "--out", str(tmp_path / "o"), "--episodes", "0"]) == 2
    assert "--episodes" in capsys.readouterr().err
    assert main(["signals", "--out", str(tmp_path / "o"), "--render-only"]) == 2
    assert str(tmp_path / "o" / "signals.json") in capsys.readouterr().err
    assert not (tmp_path / "o").exists()


def test_mav_gs_replay_records_the_signals(run, tmp_path):
    """``mav-gs replay RUN_DIR/best_ever.npz --record DIR``: a genome with a signal channel flies
    with it, and DIR/flight.rrd plots each MAV's signals (what the batch trace says it sent)."""
    from autopilot.genome_file import load_genome
    from tests.test_recording import Rrd

    rec = tmp_path / "rec"
    assert main(["replay", str(run / rd.BEST_EVER_FILE), "--seed", "3", "--record", str(rec)]) == 0
    gf = load_genome(run / rd.BEST_EVER_FILE)
    world = WorldSettings.of(PLAIN, cooperative=True, signals=1)
    stats, tr = BatchEvaluator(world, n_hidden=gf.layout.n_hidden).evaluate(
        gf.genome[None, :], [3], trace_episodes=[0]
    )
    rrd = Rrd(rec / "flight.rrd")
    for i in range(4):
        got = [v[0] for v in rrd.sorted_by_step(f"signals/mav{i}/c0", "Scalars:scalars")]
        assert got == tr.signal[0, : int(stats.end_step[0, i]), i, 0].tolist()
