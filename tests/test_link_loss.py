"""Link impairments (``sitl/link_loss.py``, docs/MODEL.md "Link impairments"): each by hand, off
delivers every message at once and draws nothing, the batch world's ring buffers and the vehicle's
shim follow the same rule, delay d shifts what arrives by d steps, the world keys and their flags."""

import argparse
import math

import numpy as np
import pytest

from maps.loader import load_map
from sitl.link_loss import (
    LinkShim,
    command_delivered,
    command_source,
    link_lost,
    link_state,
    sensor_delivered,
    sensor_source,
)
from sitl.params import MAX_TURN_RAD, STREAM_LINK_COMMAND, STREAM_LINK_SENSOR
from sitl.rng import uniform01
from sitl.settings import WorldSettings, add_world_args, world_flag_values

SEED = np.uint64(1)
OFF = WorldSettings().rules()
KEYS = ("sensor_link_loss_p", "sensor_link_delay_steps", "command_link_loss_p", "command_link_delay_steps")


def rules(**keys):
    return WorldSettings(**keys).rules()


def _reading(j):
    """A distinct sensor message of state j (x, y, heading, three ranges)."""
    return (100.0 + j, 200.0 - j, 0.01 * j, 1000 + j, 2000 + j, 3001)


def test_off_delivers_every_message_at_once():
    for k in range(50):
        for mav in range(3):
            assert sensor_source(OFF, SEED, k, mav) == k
            assert command_source(OFF, SEED, k, mav) == k
    assert not link_lost(0.0, SEED, 3, 0, STREAM_LINK_SENSOR)


def test_a_fixed_seed_loses_the_documented_messages():
    """docs/MODEL.md's worked example: seed 1, MAV 0, loss 0.2 on both links; a message of step j is
    lost when uniform01(seed, j, mav, stream) < p, state 0's sensor message never."""
    r = rules(sensor_link_loss_p=0.2, command_link_loss_p=0.2)
    lost_sensor = [k for k in range(40) if sensor_source(r, SEED, k, 0) < 0]
    lost_command = [k for k in range(40) if command_source(r, SEED, k, 0) < 0]
    assert lost_sensor[:5] == [1, 9, 12, 20, 22]
    assert lost_command[:5] == [0, 1, 8, 16, 27]
    assert lost_sensor == [k for k in range(1, 40) if uniform01(SEED, k, 0, STREAM_LINK_SENSOR) < 0.2]
    assert lost_command == [k for k in range(40) if uniform01(SEED, k, 0, STREAM_LINK_COMMAND) < 0.2]
    assert uniform01(SEED, 0, 0, STREAM_LINK_SENSOR) < 0.2  # state 0 would draw lost, and is kept
    assert sensor_source(rules(sensor_link_loss_p=1.0), SEED, 0, 0) == 0


def test_loss_rate_is_the_configured_one_within_a_binomial_bound():
    p, steps, mavs = 0.25, 4000, 3
    r = rules(sensor_link_loss_p=p, command_link_loss_p=p)
    for source in (sensor_source, command_source):
        lost = sum(source(r, SEED, k, m) < 0 for k in range(1, steps + 1) for m in range(mavs))
        n = steps * mavs
        assert abs(lost / n - p) < 4.0 * math.sqrt(p * (1 - p) / n)  # 12,000 draws: 4 sd = 0.016
    # the two links and the MAVs draw apart
    a = [sensor_source(r, SEED, k, 0) < 0 for k in range(1, 400)]
    assert a != [command_source(r, SEED, k, 0) < 0 for k in range(1, 400)]
    assert a != [sensor_source(r, SEED, k, 1) < 0 for k in range(1, 400)]


@pytest.mark.parametrize("d", [0, 1, 3])
def test_delay_shifts_the_sensor_messages_by_d_steps(d):
    """With delay d and no loss the autopilot decides at step k on state k - d's message, and on
    state 0's before step d; with loss it holds the newest that arrived."""
    r = rules(sensor_link_delay_steps=d)
    ln = link_state(2, d, 0)
    for k in range(12):
        got = sensor_delivered(r, SEED, k, 1, ln, *_reading(k))
        assert got == _reading(max(k - d, 0)), k
    lossy = rules(sensor_link_delay_steps=d, sensor_link_loss_p=0.4)
    ln = link_state(2, d, 0)
    held = None
    for k in range(60):
        got = sensor_delivered(lossy, SEED, k, 0, ln, *_reading(k))
        j = sensor_source(lossy, SEED, k, 0)
        held = _reading(j) if j >= 0 else held
        assert got == held, k


@pytest.mark.parametrize("d", [0, 2])
def test_delay_and_loss_of_commands(d):
    """Step k applies step k - d's command; before the first arrives the vehicle flies straight and
    never tags; a lost command holds the last turn, never its tag."""
    turns = [MAX_TURN_RAD * ((-1) ** k) * (k + 1) / 60 for k in range(60)]
    r = rules(command_link_delay_steps=d)
    ln = link_state(1, 0, d)
    for k in range(10):
        got = command_delivered(r, SEED, k, 0, ln, turns[k], True)
        assert got == ((turns[k - d], True) if k >= d else (0.0, False))
    lossy = rules(command_link_delay_steps=d, command_link_loss_p=0.4)
    ln = link_state(1, 0, d)
    held = 0.0
    for k in range(60):
        got = command_delivered(lossy, SEED, k, 0, ln, turns[k], k % 2 == 0)
        j = command_source(lossy, SEED, k, 0)
        if j >= 0:
            held = turns[j]
        assert got == ((turns[j], j % 2 == 0) if j >= 0 else (held, False)), k


def test_the_vehicles_shim_follows_the_batch_rule():
    """``LinkShim`` (the vehicle's end) delivers what ``LinkState`` (the batch world) does, message
    for message, and counts what was due and what was lost."""
    r = rules(
        sensor_link_loss_p=0.3, sensor_link_delay_steps=2, command_link_loss_p=0.3, command_link_delay_steps=1
    )
    shim = LinkShim(r, 1, 2)
    ln = link_state(3, 2, 1)
    for k in range(300):
        assert shim.reading(k, _reading(k)) == sensor_delivered(r, SEED, k, 2, ln, *_reading(k))
        yaw = 0.01 * k
        assert shim.command(k, (yaw, k % 3 == 0)) == command_delivered(r, SEED, k, 2, ln, yaw, k % 3 == 0)
    c = shim.counts
    assert (c["sensor_due"], c["command_due"]) == (297, 299)  # states 1..297 and steps 0..298 were due
    assert c["sensor_lost"] == sum(sensor_source(r, SEED, k, 2) < 0 for k in range(3, 300))
    assert 0.2 < c["command_lost"] / c["command_due"] < 0.4
    # real time: a command that never arrived is a lost one (the turn held, no tag)
    shim = LinkShim(rules(command_link_delay_steps=1), 1, 0)
    assert shim.command(0, (0.5, True)) == (0.0, False)
    assert shim.command(1, None) == (0.5, True)
    assert shim.command(2, (0.7, False)) == (0.5, False)


def test_batch_world_flies_straight_until_the_first_command_arrives():
    """A team turning at a constant rate: with command delay d its first d steps fly straight
    (traced turns 0), then the constant turn; off, it turns from step 0."""
    from autopilot.network import layout_for
    from evolve.evaluator import BatchEvaluator

    m = load_map("plain")
    lay = layout_for(False)
    g = np.zeros(lay.genome_length)
    g[lay.n_hidden * (lay.n_in + 1)] = 0.05  # output 0's bias: a constant gentle turn right
    g[lay.n_hidden * (lay.n_in + 1) + lay.n_hidden + 1] = -5.0  # output 1's bias: never tag
    off = BatchEvaluator(WorldSettings.of(m)).evaluate(g, [0], trace_episodes=[0])[1]
    late = BatchEvaluator(WorldSettings.of(m, command_link_delay_steps=3)).evaluate(
        g, [0], trace_episodes=[0]
    )[1]
    turn = off.turn_rad[0, 0, 0]
    assert turn > 0.0 and (off.turn_rad[0, :20, 0] == turn).all()
    assert (late.turn_rad[0, :3] == 0.0).all() and (late.turn_rad[0, 3:20] == turn).all()


def test_batch_with_link_loss_is_deterministic_and_differs_from_off():
    from evolve.evaluator import BatchEvaluator
    from tests.conftest import homing_genome

    m = load_map("plain")
    g = homing_genome(False, noise=0.5, seed=1, diagonal_m=m.diagonal_m)
    seeds = np.arange(6)
    on = BatchEvaluator(WorldSettings.of(m, sensor_link_loss_p=0.3, command_link_loss_p=0.3))
    a, _ = on.evaluate(g, seeds)
    b, _ = on.evaluate(g, seeds)
    off, _ = BatchEvaluator(WorldSettings.of(m)).evaluate(g, seeds)
    for f in ("end_reason", "end_step", "end_pos_m", "steps"):
        assert np.array_equal(getattr(a, f), getattr(b, f)), f
    assert not np.array_equal(a.steps, off.steps)


@pytest.mark.parametrize(
    "key, bad",
    [
        ("sensor_link_loss_p", 1.5),
        ("command_link_loss_p", -0.1),
        ("sensor_link_delay_steps", -1),
        ("command_link_delay_steps", 51),
        ("command_link_delay_steps", 1.5),
    ],
)
def test_keys_refuse_values_off_their_range(key, bad):
    with pytest.raises(ValueError, match=key):
        WorldSettings(**{key: bad})


def test_keys_are_off_by_default_travel_as_flags_and_are_left_out_of_config_files():
    import dataclasses

    from evolve.config import WorldConfig

    w = WorldSettings()
    assert [getattr(w, k) for k in KEYS] == [0.0, 0, 0.0, 0]
    assert w.to_argv() == ["--map", "downtown"]
    on = w.replace(
        sensor_link_loss_p=0.1,
        sensor_link_delay_steps=2,
        command_link_loss_p=0.05,
        command_link_delay_steps=1,
    )
    p = argparse.ArgumentParser()
    add_world_args(p)
    back = WorldSettings(**world_flag_values(p.parse_args([str(a) for a in on.to_argv()])))
    assert back == on and isinstance(back.rules().sensor_link_delay_steps, int)
    assert WorldSettings.from_record(
        on.replace(map_data=load_map("plain"), map="plain").to_record()
    ) == on.replace(map="plain")
    assert "sensor link delay 2 steps" in on.replace(map_data=load_map("plain"), map="plain").describe()
    specs = {f.name: f.metadata["spec"] for f in dataclasses.fields(WorldConfig)}
    assert all(specs[k].omit_default for k in KEYS)


@pytest.mark.parametrize(
    "map_name, coop, divisor, seed",
    [("downtown", False, None, 2), ("plain", True, None, 0), ("downtown", False, 3.0, 5)],
)
def test_fast_world_equals_the_oracle_with_link_impairments_on(map_name, coop, divisor, seed):
    """The batch world and the plain-Python oracle (``tests/reference_link.py``, MODEL.md read
    again) fly the same episode with loss and delay on both links: same ends, bit for bit."""
    from tests.conftest import batch_reference, homing_genome
    from tests.reference_link import RefLink
    from tests.reference_world import RefEpisode

    m = load_map(map_name)
    keys = dict(
        sensor_link_loss_p=0.3,
        sensor_link_delay_steps=2,
        command_link_loss_p=0.25,
        command_link_delay_steps=1,
    )
    g = homing_genome(coop, noise=0.5, seed=1, diagonal_m=m.diagonal_m)
    fast, _ = batch_reference(m, g, seed=seed, cooperative=coop, evader_divisor=divisor, **keys)
    exact, _ = batch_reference(m, g, seed=seed, cooperative=coop, evader_divisor=divisor)
    ref = RefEpisode(m, seed, cooperative=coop, evader_divisor=divisor, link=RefLink(**keys)).run(g)
    assert fast["steps"] == ref["steps"] and fast["target"] == ref["target"]
    for a, b in zip(fast["mavs"], ref["mavs"]):
        assert (a["end_reason"], a["end_step"], a["end_position_m"], a["energy_left"]) == (
            b["end_reason"],
            b["end_step"],
            b["end_position_m"],
            b["energy_left"],
        )
    assert fast["mavs"] != exact["mavs"]  # the link changed the flight


def test_an_experiment_carries_the_keys_into_its_world_and_its_config_file():
    """Set in an experiment, the keys reach the world settings (which the genome file's scenario
    records) and the run's config.toml, which reads back the same; at their defaults config.toml
    leaves them out, so every committed config keeps its digest."""
    from evolve.config import load_experiment, loads_experiment, to_toml, with_overrides, world_settings

    base = load_experiment("prelim-plain")
    cfg = with_overrides(base, sensor_link_loss_p=0.1, command_link_delay_steps=2)
    w = world_settings(cfg)
    assert (w.sensor_link_loss_p, w.command_link_delay_steps) == (0.1, 2)
    assert w.to_record()["command_link_delay_steps"] == 2
    text = to_toml(cfg)
    assert "sensor_link_loss_p = 0.1" in text and "command_link_delay_steps = 2" in text
    assert "sensor_link_delay_steps" not in text
    assert world_settings(loads_experiment(text, source="config.toml", record=True)) == w
    assert not any(k in to_toml(base) for k in KEYS)
