"""Parity: a genome flown by the lockstep swarm of separate processes ends exactly as in the batch
evaluator (every end reason and end step, and bit-identical end positions, energies and tag
distances in outcome.json, which equals ``mav-gs replay --json`` apart from the swarm's own keys in
the cases with a flag or controller of their own to route through the CLI), and the positions and headings read back from each vehicle's .tlog
equal the batch trajectory at wire precision (degE7, cdeg) for every state the MAV flew.

Scenarios (plain map, hand-built homing genomes; see ``conftest.homing_genome``):
fixed target with two tags and a capture; the evader with fleeing, a collision pair and a
capture; cooperative mode with a first tag, then a capture by a second tag in the window; the
rising tag trigger (from the genome file) with a tag output high from step 0, which fires only
after it has been low; a sonar beam (``--sonar-beam-deg``), which the vehicles apply to what
they sense; the evader's clearance from walls (``--evader-clearance-m``), which the arbiter
applies when it moves the target; one signal channel heard within 80 m (``autopilot.signals``),
which the autopilots carry over the bus and the arbiter records (its trace.npz and flight.rrd
hold what the batch world's MAVs sent), with the feed-forward and the Elman controller.
Sensor and link impairments (``sitl.sensors``, ``sitl.link_loss``): each kind on its own in
cooperative mode, and all at once with a fixed target and with the evader.
Plus genomes of a small evolution made by the test on the downtown map, where the sonar sees
buildings: a capture with a fixed target, and an evader episode with a building death and tags."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from autopilot.network import layout_for
from maps.loader import load_map
from maps.wire import heading_to_cdeg, metres_to_e7
from sitl.mavlink_io import step_of_time_ms
from sitl.params import FLYING
from sitl.sensors import compass_heading_rad, gps_fix_m
from sitl.settings import WorldSettings, flag_of
from tests.conftest import (
    REPO,
    SwarmRun,
    batch_reference,
    episode_seed_where,
    evolved_genome,
    homing_genome,
    read_outcome,
    save_test_genome,
    strip_swarm_extras,
    swarm_marker,
    tlog_messages,
    wait_no_processes,
    with_signal,
)

pytestmark = pytest.mark.swarm

PLAIN = load_map("plain")
W, H = PLAIN.width_m, PLAIN.height_m
CASES = {
    # name: (cooperative, evader divisor, noise, genome seed, episode seed, target_at)
    "fixed": (False, None, 0.5, 1, 1, None),
    "evader": (False, 3.0, 0.5, 1, 1, None),
    "cooperative": (True, None, 0.0, 0, 0, (W / 2 - 30.0, H / 2 + 15.0)),
}
SENSOR_IMPAIRMENTS = dict(
    gps_noise_m=2.0, gps_quantum_m=0.5, compass_noise_deg=3.0, sonar_noise_cm=40.0, sonar_dropout_p=0.1
)
LINK_IMPAIRMENTS = dict(
    sensor_link_loss_p=0.3, sensor_link_delay_steps=1, command_link_loss_p=0.3, command_link_delay_steps=2
)


def _scenario_args(coop, divisor, seed, target_at, map_name="plain", beam=0.0, clearance=0.0, impair=None):
    a = ["--map", map_name, "--seed", str(seed)]
    for key, value in (impair or {}).items():  # sensor impairments: --gps-noise-m 2.0, ...
        a += [flag_of(key), repr(value)]
    if beam:
        a += ["--sonar-beam-deg", repr(beam)]
    if clearance:
        a += ["--evader-clearance-m", repr(clearance)]
    if divisor is not None:
        a += ["--target", "evader", "--evader-speed-divisor", repr(divisor)]
    if coop:
        a.append("--cooperative")
    if target_at is not None:
        a += ["--target-at", f"{target_at[0]!r},{target_at[1]!r}"]
    return a


@pytest.mark.parametrize("case", list(CASES))
def test_lockstep_swarm_equals_batch(case, tmp_path):
    coop, divisor, noise, gseed, seed, target_at = CASES[case]
    genome = homing_genome(coop, noise=noise, seed=gseed, diagonal_m=PLAIN.diagonal_m)
    _check_parity(PLAIN, genome, coop, divisor, seed, target_at, tmp_path)


def _reasons(out: dict) -> set[str]:
    return {m["end_reason"] for m in out["mavs"]}


EVOLVED = {
    # name: (experiment evolved here, evader divisor, what the episode must show)
    "downtown-fixed": ("prelim-downtown", None, lambda o: o["target"]["state"] == "captured"),
    "downtown-evader": ("A3", 4.0, lambda o: {"building", "tag"} <= _reasons(o)),
}


@pytest.mark.parametrize("case", list(EVOLVED))
def test_lockstep_swarm_equals_batch_evolved_genomes(case, tmp_path):
    """Genomes of a small evolution made here, on the downtown map where the sonar sees
    buildings, flown on the first episode that shows what the case names (a capture; a building
    death and tags against an evader)."""
    experiment, divisor, want = EVOLVED[case]
    downtown = load_map("downtown")
    genome = evolved_genome(experiment)
    seed = episode_seed_where(downtown, genome, want, evader_divisor=divisor)
    # No flag of its own to route through mav-gs replay: the batch reference suffices here.
    _check_parity(downtown, genome, False, divisor, seed, None, tmp_path, replay_cli=False)


def test_lockstep_swarm_equals_batch_rising_tag_trigger(tmp_path):
    """The autopilot applies the genome file's tag trigger: here the tag output is high from step
    0, so level would end every flight at step 0; rising fires each MAV's tag only after its output
    has dipped, at steps 2 to 4, as in the batch world."""
    lay = layout_for(False)
    genome = homing_genome(False, noise=0.5, seed=0, diagonal_m=PLAIN.diagonal_m)
    genome[lay.n_hidden * (lay.n_in + 1) + lay.n_hidden + 1] += 10.0  # output 1's bias
    level, _ = batch_reference(PLAIN, genome, seed=1, cooperative=False, evader_divisor=None)
    rising, _ = batch_reference(
        PLAIN, genome, seed=1, cooperative=False, evader_divisor=None, tag_trigger="rising"
    )
    assert [m["end_step"] for m in level["mavs"]] == [1, 1, 1, 1]
    assert all(m["end_reason"] == "tag" and m["end_step"] > 1 for m in rising["mavs"])
    _check_parity(PLAIN, genome, False, None, 1, None, tmp_path, tag_trigger="rising")


def test_lockstep_swarm_equals_batch_sonar_beam(tmp_path):
    """--sonar-beam-deg reaches the vehicles: with a 30-degree beam the cooperative homing team
    senses its teammates and the target off the sonars' axes (other ranges than the rays', and
    another flight), and every DISTANCE_SENSOR reading equals the batch world's with the beam."""
    coop, divisor, noise, gseed, seed, target_at = CASES["cooperative"]
    genome = homing_genome(coop, noise=noise, seed=gseed, diagonal_m=PLAIN.diagonal_m)
    ray, ray_tr = batch_reference(
        PLAIN, genome, seed=seed, cooperative=coop, evader_divisor=divisor, target_xy=target_at
    )
    beam, beam_tr = batch_reference(
        PLAIN,
        genome,
        seed=seed,
        cooperative=coop,
        evader_divisor=divisor,
        target_xy=target_at,
        sonar_beam_deg=30.0,
    )
    steps = min(ray["steps"], beam["steps"])
    assert (ray_tr.ranges_cm[0, :steps] != beam_tr.ranges_cm[0, :steps]).any()
    assert ray != beam
    _check_parity(PLAIN, genome, coop, divisor, seed, target_at, tmp_path, beam=30.0)


def test_lockstep_swarm_equals_batch_sensor_impairments(tmp_path):
    """Every sensor impairment on (``sitl.sensors``): the vehicles draw the batch world's GPS
    fixes, compass headings and sonar readings (noise and dropouts), the teammates' autopilots
    read the noisy fixes from the broadcast, and the episode ends exactly as in the batch world,
    which the impairments change."""
    coop, divisor, noise, gseed, seed, target_at = CASES["cooperative"]
    genome = homing_genome(coop, noise=noise, seed=gseed, diagonal_m=PLAIN.diagonal_m)
    impair = SENSOR_IMPAIRMENTS
    exact, _ = batch_reference(
        PLAIN, genome, seed=seed, cooperative=coop, evader_divisor=divisor, target_xy=target_at
    )
    noisy, _ = batch_reference(
        PLAIN, genome, seed=seed, cooperative=coop, evader_divisor=divisor, target_xy=target_at, **impair
    )
    assert exact["mavs"] != noisy["mavs"]
    _check_parity(PLAIN, genome, coop, divisor, seed, target_at, tmp_path, impair=impair)


def test_lockstep_swarm_equals_batch_link_impairments(tmp_path):
    """Loss and delay on both links (``sitl.link_loss``): each vehicle sends its autopilot the
    sensor reading the impaired link has delivered and applies the command that has arrived, and
    the episode (a collision pair and two tags, no capture) ends exactly as in the batch world,
    which the impairments change."""
    coop, divisor, noise, gseed, seed, target_at = CASES["cooperative"]
    genome = homing_genome(coop, noise=noise, seed=gseed, diagonal_m=PLAIN.diagonal_m)
    impair = LINK_IMPAIRMENTS
    exact, _ = batch_reference(
        PLAIN, genome, seed=seed, cooperative=coop, evader_divisor=divisor, target_xy=target_at
    )
    lossy, _ = batch_reference(
        PLAIN, genome, seed=seed, cooperative=coop, evader_divisor=divisor, target_xy=target_at, **impair
    )
    assert exact["target"]["state"] == "captured" and lossy["target"]["state"] == "untagged"
    assert {"collision", "tag"} <= _reasons(lossy)
    _check_parity(PLAIN, genome, coop, divisor, seed, target_at, tmp_path, impair=impair)


@pytest.mark.parametrize("case", ["fixed", "evader"])
def test_lockstep_swarm_equals_batch_every_impairment(case, tmp_path):
    """Every sensor and link impairment on at once, with a fixed target and with the evader (the
    two tests above show each kind in cooperative mode): the episode ends exactly as in the batch
    world, where the impairments turn a capture into four tags that miss."""
    coop, divisor, noise, gseed, seed, target_at = CASES[case]
    genome = homing_genome(coop, noise=noise, seed=gseed, diagonal_m=PLAIN.diagonal_m)
    impair = {**SENSOR_IMPAIRMENTS, **LINK_IMPAIRMENTS}
    exact, _ = batch_reference(
        PLAIN, genome, seed=seed, cooperative=coop, evader_divisor=divisor, target_xy=target_at
    )
    impaired, _ = batch_reference(
        PLAIN, genome, seed=seed, cooperative=coop, evader_divisor=divisor, target_xy=target_at, **impair
    )
    assert exact["target"]["state"] == "captured" and impaired["target"]["state"] == "untagged"
    _check_parity(PLAIN, genome, coop, divisor, seed, target_at, tmp_path, impair=impair)


def test_lockstep_swarm_equals_batch_evader_clearance(tmp_path):
    """--evader-clearance-m reaches the arbiter, which moves the target: a team evolved here (A2,
    small budget) against an evader at / 4, on the first episode where keeping the evader 5 m off
    the walls changes the flight (where the evader ends, or when the episode does); the swarm
    flies the clearance episode exactly as the batch world does."""
    from evolve.evaluator import BatchEvaluator

    downtown = load_map("downtown")
    genome = evolved_genome("A2", generations=60)
    seeds = np.arange(300)
    free, _ = BatchEvaluator(downtown, evader_divisor=4.0).evaluate(genome[None, :], seeds)
    kept, _ = BatchEvaluator(downtown, evader_divisor=4.0, evader_clearance_m=5.0).evaluate(
        genome[None, :], seeds
    )
    changed = np.flatnonzero(
        np.any(free.target_pos_m != kept.target_pos_m, axis=1) | (free.steps != kept.steps)
    )
    assert changed.size > 0
    _check_parity(downtown, genome, False, 4.0, int(changed[0]), None, tmp_path, clearance=5.0)


@pytest.mark.parametrize("mode", ["fixed", "evader", "cooperative"])
def test_lockstep_swarm_equals_batch_elman(mode, tmp_path):
    """The recurrent controller in the swarm: each autopilot carries its hidden state from step to
    step as the batch world does, on the longest of 100 episodes of a small evolved Elman
    population (made here)."""
    from tests.test_controllers import _evolved, longest_episode

    coop, divisor = mode == "cooperative", (3.0 if mode == "evader" else None)
    population = (
        _evolved("B-fixed", 20, map="plain", kind="individual") if coop else _evolved("prelim-plain", 40)
    )[2]
    genome, seed = longest_episode(population, PLAIN, coop, divisor)
    # mav-gs replay of a genome file naming its controller: shown once (fixed) and by the plugin case.
    _check_parity(
        PLAIN, genome, coop, divisor, seed, None, tmp_path, controller="elman", replay_cli=mode == "fixed"
    )


def elman_of(genome: np.ndarray, coop: bool, signals: int, seed: int, memory: float = 0.5) -> np.ndarray:
    """The feed-forward ``genome`` as an Elman net (docs/MODEL.md "Elman"): each hidden neuron
    keeps its bias and input weights and gains recurrent weights drawn N(0, ``memory``) (seeded;
    0: no memory, the feed-forward net's flight); the output neurons are unchanged."""
    lay = layout_for(coop, signals=signals)
    cut = lay.n_hidden * (lay.n_in + 1)
    rows = genome[:cut].reshape(lay.n_hidden, lay.n_in + 1)
    u = np.random.default_rng(seed).normal(0.0, 1.0, (lay.n_hidden, lay.n_hidden)) * memory
    return np.concatenate([np.hstack([rows, u]).ravel(), genome[cut:]])


@pytest.mark.parametrize("controller", ["feedforward", "elman"])
def test_lockstep_swarm_equals_batch_signals(controller, tmp_path):
    """Signals over the bus (``autopilot.signals``, ``sitl.signal_msg``): each autopilot publishes
    its signal on ``signal/<i>`` and hears its teammates' of the step before, within 80 m; the
    cooperative homing team with one signal channel (whose flight the signals change: the same
    team deaf to them flies otherwise) ends exactly as in the batch world. Elman: the same team
    with a memory (``elman_of``; without it, another flight), each autopilot carrying its hidden
    state and its signals from step to step as the batch world does."""
    coop, divisor, noise, gseed, seed, target_at = CASES["cooperative"]
    base = homing_genome(coop, noise=noise, seed=gseed, diagonal_m=PLAIN.diagonal_m)
    keys = dict(signals=1, signal_range_m=80.0)
    genome, deaf = with_signal(base, coop, 5), with_signal(base, coop, 5, deaf=True)
    variants = [genome, deaf]
    if controller == "elman":
        variants = [elman_of(g, coop, 1, 7) for g in variants] + [elman_of(genome, coop, 1, 7, memory=0.0)]
        genome = variants[0]
    ref = [
        batch_reference(
            PLAIN,
            g,
            seed=seed,
            cooperative=coop,
            evader_divisor=divisor,
            target_xy=target_at,
            controller=controller,
            **keys,
        )[0]
        for g in variants
    ]
    assert all(r["mavs"] != ref[0]["mavs"] for r in ref[1:])  # deaf (and without memory): other flights
    # mav-gs replay of a signalling genome file: shown once (feed-forward).
    rec, trace = _check_parity(
        PLAIN,
        genome,
        coop,
        divisor,
        seed,
        target_at,
        tmp_path,
        controller=controller,
        impair=keys,
        replay_cli=controller == "feedforward",
    )
    # The swarm's flight.rrd plots each MAV's signals (ground_station.recording): the batch's.
    from tests.test_recording import Rrd

    rrd = Rrd(rec / "flight.rrd")
    for i, m in enumerate(ref[0]["mavs"]):
        got = [v[0] for v in rrd.sorted_by_step(f"signals/mav{i}/c0", "Scalars:scalars")]
        assert got == trace.signal[0, : m["end_step"], i, 0].tolist() and got


def test_lockstep_swarm_flies_a_controller_defined_only_in_tests(tmp_path):
    """tests.plugin_controller: the genome file names it, mav-autopilot imports it, the swarm
    flies it exactly as the batch world does (no edit of sitl/ or evolve/)."""
    from tests.plugin_controller import Perceptron

    genome = np.random.default_rng(2).normal(0.0, 1.5, Perceptron(7, 15).genome_length)
    # Not through mav-gs replay: a plugin's kernel is compiled afresh in every process (about a
    # minute), and the batch reference here is the same computation; the CLI's routing of a genome
    # file's controller is shown by the Elman case.
    _check_parity(
        PLAIN,
        genome,
        False,
        None,
        1,
        None,
        tmp_path,
        controller="tests.plugin_controller:Perceptron",
        replay_cli=False,
    )


def _check_parity(
    map_data,
    genome,
    coop,
    divisor,
    seed,
    target_at,
    tmp_path,
    tag_trigger="level",
    beam=0.0,
    clearance=0.0,
    controller="feedforward",
    impair=None,
    replay_cli=True,
):
    """The swarm's outcome.json equals the batch world's (in this process) and, with
    ``replay_cli``, what ``mav-gs replay --json`` prints for the same flags: the cases whose
    scenario flags the CLI must route (tag trigger, beam, clearance, impairments, controllers)."""
    impair = impair or {}
    ref, trace = batch_reference(
        map_data,
        genome,
        seed=seed,
        cooperative=coop,
        evader_divisor=divisor,
        target_xy=target_at,
        tag_trigger=tag_trigger,
        sonar_beam_deg=beam,
        evader_clearance_m=clearance,
        controller=controller,
        **impair,
    )
    gpath = save_test_genome(
        tmp_path / "g.npz", genome, coop, tag_trigger, controller, signals=impair.get("signals", 0)
    )
    rec = tmp_path / "rec"
    run = SwarmRun(
        [
            "--count",
            "4",
            "--genome",
            str(gpath),
            *_scenario_args(coop, divisor, seed, target_at, map_data.name, beam, clearance, impair),
            "--base-port",
            "0",
            "--record",
            str(rec),
            "--json",
            # Generous: lockstep never needs these, but a stalled machine must not look like a fault.
            "--command-timeout",
            "20",
            "--lost-timeout",
            "40",
        ],
        tmp_path / "swarm.log",
    )
    try:
        rc, out = run.wait(timeout=150)
    finally:
        run.kill()
    assert rc == 0, run.stderr()
    got = read_outcome(rec / "outcome.json")
    assert got["lost"] == [] and got["failsafe"] == [], run.stderr()
    assert got["late_steps"] == 0
    assert strip_swarm_extras(got) == ref, run.stderr()
    if replay_cli:
        replay = subprocess.run(
            [
                sys.executable,
                "-m",
                "ground_station.cli",
                "replay",
                str(gpath),
                *_scenario_args(coop, divisor, seed, target_at, map_data.name, beam, clearance, impair),
                "--json",
            ],
            cwd=REPO,
            capture_output=True,
            text=True,
            timeout=180,
        )
        assert replay.returncode == 0, replay.stderr
        assert strip_swarm_extras(got) == json.loads(replay.stdout)  # exactly what mav-gs replay --json says
    assert wait_no_processes(swarm_marker(run.proc.pid)) == []

    # Positions and headings from the .tlog files, at wire precision, for every state flown.
    lat0, lon0 = map_data.origin_lat_deg, map_data.origin_lon_deg
    rules = WorldSettings(**impair).rules()  # the sensors' readings of the true state (sitl.sensors)
    for i, m in enumerate(ref["mavs"]):
        seen = {}
        for msg in tlog_messages(rec / f"mav{i}.tlog", ["GLOBAL_POSITION_INT"]):
            seen[step_of_time_ms(msg.time_boot_ms)] = (msg.lat, msg.lon, msg.hdg)
        for k in range(m["end_step"] + 1):
            x, y = gps_fix_m(rules, np.uint64(seed), k, i, *trace.pos_m[0, k, i])
            lat, lon = metres_to_e7(x, y, lat0, lon0)
            hdg = compass_heading_rad(rules, np.uint64(seed), k, i, trace.heading_rad[0, k, i])
            want = (int(lat), int(lon), int(heading_to_cdeg(hdg)))
            assert seen.get(k) == want, f"MAV {i} state {k}: tlog {seen.get(k)} != batch {want}"
        assert max(seen) == m["end_step"]
        # What the vehicle sensed is what the batch sensed.
        ds = {}
        for msg in tlog_messages(rec / f"mav{i}.tlog", ["DISTANCE_SENSOR"]):
            ds[(step_of_time_ms(msg.time_boot_ms), msg.id)] = msg.current_distance
        for k in range(m["end_step"]):
            if trace.reason[0, k, i] == FLYING:
                assert tuple(ds[(k, s)] for s in range(3)) == tuple(trace.ranges_cm[0, k, i]), (
                    f"MAV {i} step {k}"
                )
    assert (rec / "flight.rrd").stat().st_size > 0
    assert np.isfinite(got["target"]["position_m"]).all()
    # The arbiter's trace: with signals, what it heard of the autopilots (it listens, never
    # relays) is what the batch world's MAVs sent; without, the keys of a trace before signals.
    n_sig, steps = impair.get("signals", 0), ref["steps"]
    with np.load(rec / "logs" / "trace.npz") as z:
        assert ("signal" in z.files) == bool(n_sig)
        if n_sig:
            assert np.array_equal(z["signal"][:steps], trace.signal[0, :steps])
    return rec, trace
