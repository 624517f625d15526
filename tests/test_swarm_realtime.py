"""Real-time mode: steps are paced by the wall clock (STEP_S / speedup each), late commands are
held and counted, and the outcome says so. Only lower bounds on time are asserted (pacing can
make a flight slower than the clock, never faster); when no step was late, the flight is the
lockstep one, so it must equal the batch evaluator's."""

from __future__ import annotations

from maps.loader import load_map
from sitl.params import STEP_S
from tests.test_swarm_support import (
    SwarmRun,
    batch_reference,
    homing_genome,
    read_outcome,
    save_test_genome,
    strip_swarm_extras,
)

PLAIN = load_map("plain")


def test_realtime_paces_steps_and_counts_late_ones(tmp_path):
    genome = homing_genome(False, noise=0.5, seed=1, diagonal_m=PLAIN.diagonal_m)
    ref, _ = batch_reference(PLAIN, genome, seed=1, cooperative=False, evader_divisor=None)
    gpath = save_test_genome(tmp_path / "g.npz", genome, False)
    speedup = 20.0
    out_path = tmp_path / "outcome.json"
    run = SwarmRun(["--count", "4", "--genome", str(gpath), "--map", "plain", "--seed", "1", "--base-port", "0",
                    "--realtime", "--speedup", str(speedup), "--outcome", str(out_path)], tmp_path / "swarm.log")
    try:
        rc, _ = run.wait(timeout=150)
    finally:
        run.kill()
    assert rc == 0, run.stderr()
    got = read_outcome(out_path)
    assert got["clock"] == "realtime"
    assert isinstance(got["late_steps"], int) and 0 <= got["late_steps"] <= got["steps"]
    assert got["wall_s"] >= 0.95 * (got["steps"] - 1) * STEP_S / speedup  # never faster than the clock
    assert "late steps" in run.stderr()
    if got["late_steps"] == 0:
        assert strip_swarm_extras(got) == ref
