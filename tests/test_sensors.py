"""Sensor impairments (``sitl/sensors.py``, docs/MODEL.md "Sensor impairments"): each by hand, off
leaves every value as it was, the world keys and their flags, and the batch world senses through
the same draws a vehicle makes."""

import math

import numpy as np
import pytest

from maps.loader import load_map
from sitl.params import SONAR_NO_HIT_CM, SONAR_RANGE_CM, STREAM_GPS_A, STREAM_GPS_B
from sitl.rng import uniform01
from sitl.sensors import compass_heading_rad, gaussian_pair, gps_fix_m, impaired, sonar_reading_cm
from sitl.settings import WorldSettings, add_world_args, world_flag_values
from tests.conftest import homing_genome

SEED = np.uint64(1)
OFF = WorldSettings().rules()


def rules(**keys):
    return WorldSettings(**keys).rules()


def test_off_is_the_identity_and_draws_nothing():
    assert not impaired(OFF)
    for x, y in [(0.0, 0.0), (123.456789, -0.1), (1e-300, 399.99999999)]:
        assert gps_fix_m(OFF, SEED, 5, 2, x, y) == (x, y)
    for h in [0.0, 1.2345678901234, 2 * math.pi - 1e-15]:
        assert compass_heading_rad(OFF, SEED, 5, 2, h) == h
    for r in [0, 1, 1234, SONAR_RANGE_CM, SONAR_NO_HIT_CM]:
        for s in range(3):
            assert sonar_reading_cm(OFF, SEED, 5, 2, s, r) == r


def test_gaussian_pair_is_box_muller_of_its_two_streams():
    u1 = uniform01(SEED, 0, 0, STREAM_GPS_A)
    u2 = uniform01(SEED, 0, 0, STREAM_GPS_B)
    r = math.sqrt(-2.0 * math.log(1.0 - u1))
    assert gaussian_pair(SEED, 0, 0, STREAM_GPS_A, STREAM_GPS_B) == (
        r * math.cos(2 * math.pi * u2),
        r * math.sin(2 * math.pi * u2),
    )


def test_each_impairment_gives_the_documented_draw():
    """docs/MODEL.md's worked examples: seed 1, state 0, MAV 0."""
    x, y = gps_fix_m(rules(gps_noise_m=2.0), SEED, 0, 0, 100.0, 200.0)
    assert (round(x - 100.0, 6), round(y - 200.0, 6)) == (0.449479, 1.409286)
    h = compass_heading_rad(rules(compass_noise_deg=2.0), SEED, 0, 0, 1.0)
    assert round(math.degrees(h - 1.0), 6) == 2.574515
    r = rules(sonar_noise_cm=3.0, sonar_dropout_p=0.05)
    assert [sonar_reading_cm(r, SEED, 0, 0, s, 1500) for s in range(3)] == [1500, 1503, SONAR_NO_HIT_CM]


def test_gps_noise_is_gaussian_per_axis_and_keyed():
    r = rules(gps_noise_m=3.0)
    d = np.array([gps_fix_m(r, SEED, k, m, 0.0, 0.0) for k in range(4000) for m in range(4)])
    assert abs(d.mean(axis=0)).max() < 0.1  # 16,000 draws: the mean's sd is 3 / 126 m
    assert np.allclose(d.std(axis=0), 3.0, rtol=0.03)
    assert abs(np.corrcoef(d.T)[0, 1]) < 0.03
    # the key, not the order of calls, fixes a draw
    assert gps_fix_m(r, SEED, 7, 1, 0.0, 0.0) == tuple(d[7 * 4 + 1])
    assert gps_fix_m(r, np.uint64(2), 7, 1, 0.0, 0.0) != tuple(d[7 * 4 + 1])


def test_gps_quantization_rounds_half_up_to_the_quantum():
    r = rules(gps_quantum_m=2.5)
    assert gps_fix_m(r, SEED, 0, 0, 3.7, -1.25) == (2.5, 0.0)
    assert gps_fix_m(r, SEED, 0, 0, 3.75, -1.3) == (5.0, -2.5)
    # noise first, then quantization
    both = rules(gps_noise_m=2.0, gps_quantum_m=2.5)
    x, y = gps_fix_m(rules(gps_noise_m=2.0), SEED, 3, 1, 10.0, 10.0)
    assert gps_fix_m(both, SEED, 3, 1, 10.0, 10.0) == (
        2.5 * math.floor(x / 2.5 + 0.5),
        2.5 * math.floor(y / 2.5 + 0.5),
    )


def test_compass_noise_in_degrees_wraps_into_a_turn():
    r = rules(compass_noise_deg=5.0)
    h = np.array([compass_heading_rad(r, SEED, k, 0, 0.0) for k in range(8000)])
    assert ((h >= 0.0) & (h < 2 * math.pi)).all()
    d = np.where(h > math.pi, h - 2 * math.pi, h)
    assert np.isclose(np.degrees(d).std(), 5.0, rtol=0.03)
    assert abs(np.degrees(d).mean()) < 0.2


def test_sonar_noise_moves_echoes_only_and_keeps_them_in_range():
    r = rules(sonar_noise_cm=20.0)
    got = np.array([[sonar_reading_cm(r, SEED, k, 1, s, 1500) for s in range(3)] for k in range(3000)])
    assert got.dtype.kind == "i"
    assert np.isclose((got - 1500).std(), 20.0, rtol=0.05)
    assert len({tuple(row) for row in got[:, :]}) > 2900  # the three sonars draw apart
    for k in range(300):
        assert sonar_reading_cm(r, SEED, k, 0, 0, SONAR_NO_HIT_CM) == SONAR_NO_HIT_CM
        assert 0 <= sonar_reading_cm(r, SEED, k, 0, 0, 3) <= SONAR_RANGE_CM
        assert 0 <= sonar_reading_cm(r, SEED, k, 0, 0, SONAR_RANGE_CM - 2) <= SONAR_RANGE_CM


def test_sonar_dropout_reads_as_no_echo_at_its_rate():
    assert all(
        sonar_reading_cm(rules(sonar_dropout_p=1.0), SEED, k, 0, 1, 700) == SONAR_NO_HIT_CM for k in range(50)
    )
    r = rules(sonar_dropout_p=0.25)
    got = np.array(
        [sonar_reading_cm(r, SEED, k, m, s, 700) for k in range(2000) for m in range(2) for s in range(3)]
    )
    assert set(np.unique(got)) == {700, SONAR_NO_HIT_CM}
    assert abs((got == SONAR_NO_HIT_CM).mean() - 0.25) < 0.015  # 12,000 draws: sd 0.004


@pytest.mark.parametrize(
    "key, bad",
    [
        ("gps_noise_m", -1.0),
        ("gps_quantum_m", 51.0),
        ("compass_noise_deg", 91.0),
        ("sonar_noise_cm", -0.1),
        ("sonar_dropout_p", 1.5),
    ],
)
def test_keys_refuse_values_off_their_range(key, bad):
    with pytest.raises(ValueError, match=key):
        WorldSettings(**{key: bad})


def test_keys_are_off_by_default_and_travel_as_flags():
    import argparse

    w = WorldSettings()
    assert (w.gps_noise_m, w.gps_quantum_m, w.compass_noise_deg, w.sonar_noise_cm, w.sonar_dropout_p) == (
        0.0,
    ) * 5
    assert w.to_argv() == ["--map", "downtown"]
    on = w.replace(
        gps_noise_m=2.5, gps_quantum_m=0.5, compass_noise_deg=2.0, sonar_noise_cm=3.0, sonar_dropout_p=0.05
    )
    p = argparse.ArgumentParser()
    add_world_args(p)
    back = WorldSettings(**world_flag_values(p.parse_args([str(a) for a in on.to_argv()])))
    assert back == on
    assert on.rules().compass_sigma_rad == math.radians(2.0)
    assert "gps noise 2.5 m" in on.replace(map_data=load_map("plain"), map="plain").describe()


def test_the_experiment_file_omits_the_keys_at_their_default():
    from evolve.config import WorldConfig

    for key in ("gps_noise_m", "gps_quantum_m", "compass_noise_deg", "sonar_noise_cm", "sonar_dropout_p"):
        spec = next(f for f in __import__("dataclasses").fields(WorldConfig) if f.name == key).metadata[
            "spec"
        ]
        assert spec.omit_default and spec.lo == 0.0


@pytest.fixture(scope="module")
def noisy_run():
    """One traced batch episode on downtown with every impairment on, and the same episode off."""
    from evolve.evaluator import BatchEvaluator

    m = load_map("downtown")
    keys = dict(
        gps_noise_m=3.0, gps_quantum_m=0.5, compass_noise_deg=4.0, sonar_noise_cm=30.0, sonar_dropout_p=0.2
    )
    g = homing_genome(False, noise=0.5, seed=1, diagonal_m=m.diagonal_m)
    noisy = BatchEvaluator(WorldSettings.of(m, **keys))
    plain = BatchEvaluator(WorldSettings.of(m))
    seeds = [3, 4]
    return noisy, noisy.evaluate(g, seeds, trace_episodes=[0]), plain.evaluate(g, seeds), g, seeds


def test_batch_senses_through_the_vehicles_draws(noisy_run):
    """Every traced sonar reading is the vehicle's: the true ranges at the traced state, then
    ``sonar_reading_cm`` with the episode's key (what ``sitl.vehicle`` sends)."""
    from sitl.params import FLYING
    from sitl.state import episode_state
    from sitl.world import initial_state, sonar_ranges_cm

    ev, (stats, tr), _, _, seeds = noisy_run
    r, n = ev.rules, ev.team_size
    steps = int(stats.steps[0])
    tx, ty = ev.target_for_seed(seeds[0])
    st = episode_state(n)
    initial_state(st, ev.starts, tx, ty)
    checked = dropped = moved = 0
    for k in range(min(steps, 120)):
        st.x_m[:] = tr.pos_m[0, k, :, 0]
        st.y_m[:] = tr.pos_m[0, k, :, 1]
        st.heading_rad[:] = tr.heading_rad[0, k]
        st.sin_h[:] = np.sin(st.heading_rad)
        st.cos_h[:] = np.cos(st.heading_rad)
        st.target_m[:] = tr.target_m[0, k]
        np.equal(tr.reason[0, k], FLYING, out=st.flying)
        for i in np.flatnonzero(st.flying):
            true_cm = sonar_ranges_cm(ev.grid, st, int(i), r.beam_cos, r.beam_sin)
            want = [sonar_reading_cm(r, np.uint64(seeds[0]), k, int(i), s, true_cm[s]) for s in range(3)]
            assert list(tr.ranges_cm[0, k, i]) == want, (k, i)
            checked += 1
            dropped += sum(w == SONAR_NO_HIT_CM and t <= SONAR_RANGE_CM for w, t in zip(want, true_cm))
            moved += sum(w != t and w != SONAR_NO_HIT_CM for w, t in zip(want, true_cm))
    assert checked > 100 and dropped > 0 and moved > 0


def test_batch_with_impairments_is_deterministic_and_differs_from_off(noisy_run):
    ev, (stats, _), (off, _), g, seeds = noisy_run
    again, _ = ev.evaluate(g, seeds)
    for f in ("end_reason", "end_step", "end_pos_m", "target_state", "steps"):
        assert np.array_equal(getattr(again, f), getattr(stats, f)), f
    assert not np.array_equal(stats.end_pos_m, off.end_pos_m)


@pytest.mark.parametrize(
    "map_name, coop, divisor, seed",
    [("downtown", False, None, 2), ("plain", True, None, 0), ("downtown", False, 3.0, 5)],
)
def test_fast_world_equals_the_oracle_with_impairments_on(map_name, coop, divisor, seed):
    """The batch world and the plain-Python oracle (``tests/reference_sensors.py``, MODEL.md read
    again) fly the same episode with every impairment on: same ends, bit for bit."""
    from tests.conftest import batch_reference
    from tests.reference_sensors import RefSensors
    from tests.reference_world import RefEpisode

    m = load_map(map_name)
    keys = dict(
        gps_noise_m=2.5, gps_quantum_m=0.5, compass_noise_deg=6.0, sonar_noise_cm=50.0, sonar_dropout_p=0.1
    )
    g = homing_genome(coop, noise=0.5, seed=1, diagonal_m=m.diagonal_m)
    fast, _ = batch_reference(m, g, seed=seed, cooperative=coop, evader_divisor=divisor, **keys)
    exact, _ = batch_reference(m, g, seed=seed, cooperative=coop, evader_divisor=divisor)
    ref = RefEpisode(m, seed, cooperative=coop, evader_divisor=divisor, sensors=RefSensors(**keys)).run(g)
    assert fast["steps"] == ref["steps"] and fast["target"]["state"] == ref["target"]["state"]
    for a, b in zip(fast["mavs"], ref["mavs"]):
        assert (a["end_reason"], a["end_step"], a["end_position_m"]) == (
            b["end_reason"],
            b["end_step"],
            b["end_position_m"],
        )
    assert fast["mavs"] != exact["mavs"]  # the impairments changed the flight
