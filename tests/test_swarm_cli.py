"""Bad input on the command line of the swarm's programs: a clear one-line error, exit status 2,
no traceback, and no process left running. And the autopilot's isolation from the world model."""

from __future__ import annotations

import subprocess
import sys

import pytest

from tests.conftest import REPO, homing_genome, save_test_genome

pytestmark = pytest.mark.swarm


def _run(module: str, args: list[str], timeout: float = 60) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", module, *args],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=timeout,
        start_new_session=True,
    )


@pytest.fixture(scope="module")
def genomes(tmp_path_factory):
    d = tmp_path_factory.mktemp("genomes")
    return {
        "ind": save_test_genome(d / "ind.npz", homing_genome(False), False),
        "coop": save_test_genome(d / "coop.npz", homing_genome(True), True),
        "junk": _junk(d / "junk.npz"),
        "lost map": _lost_map(d / "lost-map.npz"),
    }


def _lost_map(path):
    """A genome whose recorded scenario names a map this machine does not have."""
    from autopilot.genome_file import GenomeFile, save_genome
    from autopilot.network import layout_for

    lay = layout_for(False)
    return save_genome(
        path, GenomeFile(genome=homing_genome(False), layout=lay, scenario={"map": "atlantis"})
    )


def _junk(path):
    path.write_bytes(b"not a zip file at all")
    return path


def _assert_clean_error(r: subprocess.CompletedProcess, *needles: str) -> None:
    assert r.returncode == 2, (r.returncode, r.stderr)
    assert "Traceback" not in r.stderr
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1, r.stderr
    for n in needles:
        assert n in lines[0], lines[0]


@pytest.mark.parametrize(
    "case",
    [
        "unknown map",
        "missing genome",
        "not a genome",
        "recorded map not found",
        "wrong layout cooperative",
        "bad count",
        "bad seed",
        "clearance without evader",
        "clearance out of range",
    ],
)
def test_mav_swarm_up_refuses_bad_input(case, genomes, tmp_path):
    base = ["up", "--base-port", "0", "--record", str(tmp_path / "rec")]
    args = {
        "unknown map": ["--genome", str(genomes["ind"]), "--map", "atlantis"],
        "missing genome": ["--genome", str(tmp_path / "nope.npz")],
        "not a genome": ["--genome", str(genomes["junk"])],
        "recorded map not found": ["--genome", str(genomes["lost map"])],
        "wrong layout cooperative": ["--genome", str(genomes["ind"]), "--cooperative"],
        "bad count": ["--genome", str(genomes["ind"]), "--count", "0"],
        "bad seed": ["--genome", str(genomes["ind"]), "--seed", "-3"],
        "clearance without evader": ["--genome", str(genomes["ind"]), "--evader-clearance-m", "5"],
        "clearance out of range": [
            "--genome",
            str(genomes["ind"]),
            "--target",
            "evader",
            "--evader-clearance-m",
            "12",
        ],
    }[case]
    needle = {
        "unknown map": "atlantis",
        "missing genome": "nope.npz",
        "not a genome": "junk.npz",
        "recorded map not found": "lost-map.npz: its recorded map 'atlantis' cannot be loaded here",
        "wrong layout cooperative": "layout",
        "bad count": "--count",
        "bad seed": "--seed",
        "clearance without evader": "--evader-clearance-m needs --target evader",
        "clearance out of range": "--evader-clearance-m: evader clearance must be in [0, 10] m",
    }[case]
    r = _run("sitl.swarm", base + args)
    _assert_clean_error(r, "mav-swarm: error:", needle)
    assert not (tmp_path / "rec" / "outcome.json").exists()


def test_mav_swarm_refuses_taken_ports_and_bad_key(genomes, tmp_path):
    import socket

    from sitl.mavlink_io import ports_for
    from sitl.swarm import pick_base_port

    base = pick_base_port(4)
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", ports_for(base, 2).gs))  # the ground station's port of vehicle 2
    try:
        r = _run(
            "sitl.swarm",
            [
                "up",
                "--genome",
                str(genomes["ind"]),
                "--base-port",
                str(base),
                "--record",
                str(tmp_path / "rec"),
            ],
        )
    finally:
        s.close()
    _assert_clean_error(r, "mav-swarm: error:", str(ports_for(base, 2).gs))
    (tmp_path / "empty.key").write_bytes(b"")
    _assert_clean_error(
        _run(
            "sitl.swarm",
            [
                "up",
                "--genome",
                str(genomes["ind"]),
                "--base-port",
                "0",
                "--signing-key",
                str(tmp_path / "empty.key"),
            ],
        ),
        "--signing-key",
    )
    _assert_clean_error(
        _run(
            "sitl.swarm",
            [
                "up",
                "--genome",
                str(genomes["ind"]),
                "--base-port",
                "0",
                "--lost-timeout",
                "1",
                "--command-timeout",
                "2",
            ],
        ),
        "--lost-timeout",
    )


def test_mav_sitl_and_autopilot_refuse_bad_input(genomes, tmp_path):
    _assert_clean_error(
        _run("sitl.vehicle", ["--instance", "0", "--map", "atlantis", "--base-port", "0"]),
        "mav-sitl: error:",
        "atlantis",
    )
    _assert_clean_error(_run("sitl.vehicle", ["--instance", "5", "--count", "4"]), "--instance")
    _assert_clean_error(_run("sitl.vehicle", ["--instance", "0", "--peer", "10.1.2.3:5000"]), "127.0.0.1")
    _assert_clean_error(_run("sitl.vehicle", ["--instance", "0", "--sonar-dropout-p", "0.1"]), "--seed")
    _assert_clean_error(_run("sitl.vehicle", ["--instance", "0", "--gps-noise-m", "-1"]), "gps_noise_m")
    _assert_clean_error(_run("sitl.vehicle", ["--instance", "0", "--command-link-loss-p", "0.1"]), "--seed")
    _assert_clean_error(
        _run("sitl.vehicle", ["--instance", "0", "--sensor-link-delay-steps", "51"]),
        "sensor_link_delay_steps",
    )
    _assert_clean_error(
        _run("autopilot.main", ["--instance", "0", "--genome", str(tmp_path / "x.npz")]),
        "mav-autopilot: error:",
        "x.npz",
    )
    _assert_clean_error(
        _run("autopilot.main", ["--instance", "0", "--genome", str(genomes["coop"])]), "layout"
    )
    _assert_clean_error(
        _run("ground_station.cli", ["fly", "--count", "0", "--record", str(tmp_path / "r")]),
        "mav-gs: error:",
        "--count",
    )


def test_autopilot_never_imports_the_world_model():
    """Neither ``mav-autopilot`` nor, once it has loaded the kernels, the fork server of the
    autopilots (``sitl.forkserver``, of which every forked autopilot is a copy) holds the world
    model or evolution."""
    bad = (
        "sorted(m for m in sys.modules if m in ('sitl.world', 'sitl.geometry', 'sitl.scenario', "
        "'sitl.rng', 'sitl.arbiter', 'sitl.vehicle') or m == 'evolve' or m.startswith('evolve.'))"
    )
    code = (
        f"import sys, autopilot.main, autopilot.link; print(','.join({bad})); "
        f"from sitl.forkserver import preload; preload('autopilot'); print(','.join({bad}))"
    )
    r = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    assert r.stdout.split("\n")[:2] == ["", ""], f"autopilot imports the world model or evolve: {r.stdout}"


@pytest.mark.parametrize("timeout_s", ["1", "0.5"])
def test_mav_swarm_up_with_signals_refuses_a_command_timeout_within_the_signal_wait(timeout_s, tmp_path):
    """docs/signals.md "Faults": the teammates' one wait for a silent autopilot's signal
    (``SIGNAL_WAIT_S``) must stay below the failsafe's ``--command-timeout``."""
    from sitl.signal_msg import SIGNAL_WAIT_S
    from tests.conftest import with_signal

    assert float(timeout_s) <= SIGNAL_WAIT_S
    sig = save_test_genome(
        tmp_path / "sig.npz", with_signal(homing_genome(False), False, 5), False, signals=1
    )
    up = ["up", "--genome", str(sig), "--base-port", "0", "--record", str(tmp_path / "rec")]
    r = _run("sitl.swarm", up + ["--command-timeout", timeout_s])
    _assert_clean_error(
        r, "mav-swarm: error:", "--signals 1", "--command-timeout", f"got {float(timeout_s):g}"
    )
    assert not (tmp_path / "rec" / "outcome.json").exists()


def test_mav_swarm_up_signal_wait_check_passes_above_it_and_without_signals(genomes, tmp_path):
    """Just above the signal wait, or without signals, the check lets a short --command-timeout
    through: the next check (an empty signing key) is the one that refuses."""
    from tests.conftest import with_signal

    (tmp_path / "empty.key").write_bytes(b"")
    sig = save_test_genome(
        tmp_path / "sig.npz", with_signal(homing_genome(False), False, 5), False, signals=1
    )
    for genome, timeout_s in ((sig, "1.5"), (genomes["ind"], "0.5")):
        r = _run(
            "sitl.swarm",
            ["up", "--genome", str(genome), "--base-port", "0", "--command-timeout", timeout_s]
            + ["--lost-timeout", "5", "--signing-key", str(tmp_path / "empty.key")],
        )
        _assert_clean_error(r, "mav-swarm: error:", "--signing-key")
