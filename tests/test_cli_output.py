"""What the commands say in small cases: a ``--target-at`` inside a building is refused in one
line, the replay summary words each tag by its outcome, and output cut off by a closed pipe ends
quietly with exit status 141 (``sitl.cli_errors``)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from autopilot.genome_file import GenomeFile, save_genome
from autopilot.network import layout_for
from ground_station.cli import main as gs_main
from maps.loader import load_map
from sitl.cli_errors import EXIT_BROKEN_PIPE
from sitl.params import TAG_RADIUS_M

REPO = Path(__file__).resolve().parents[1]
ENV = {**os.environ, "PYTHONPATH": os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")])}
# A user's stdout into a pipe is block-buffered: what is left is written at exit, where a closed
# pipe used to end in "Exception ignored ... BrokenPipeError" and exit status 120.
ENV.pop("PYTHONUNBUFFERED", None)


@pytest.fixture(scope="module")
def genome(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("genome") / "g.npz"
    assert gs_main(["genome", "random", "--seed", "1", "--out", str(path)]) == 0
    return path


def _inside_a_building(map_name: str) -> tuple[float, float]:
    p = load_map(map_name).buildings[0].representative_point()
    return float(p.x), float(p.y)


def test_target_at_inside_a_building_is_one_line(genome: Path, capsys: pytest.CaptureFixture[str]) -> None:
    capsys.readouterr()
    x, y = _inside_a_building("downtown")
    assert gs_main(["replay", str(genome), "--map", "downtown", "--target-at", f"{x},{y}"]) == 2
    err = capsys.readouterr().err
    assert err == f"mav-gs: error: --target-at {x},{y} is inside a building of map 'downtown'\n"


def test_target_at_off_the_map_and_in_free_space(genome: Path, capsys: pytest.CaptureFixture[str]) -> None:
    capsys.readouterr()
    assert gs_main(["replay", str(genome), "--map", "downtown", "--target-at", "900,100"]) == 2
    assert (
        capsys.readouterr().err
        == "mav-gs: error: --target-at 900.0,100.0 is outside map 'downtown' (710 x 760 m)\n"
    )
    assert gs_main(["replay", str(genome), "--map", "plain", "--target-at", "300,200", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["target"]["state"] in ("untagged", "captured")


def test_swarm_refuses_a_target_inside_a_building_before_starting_anything() -> None:
    """``mav-swarm up`` resolves the same scenario (``sitl.scenario_args``) before any process starts."""
    from sitl.scenario_args import ScenarioError, scenario_from_args
    from sitl.swarm import build_parser

    x, y = _inside_a_building("defense")
    args = build_parser().parse_args(
        ["up", "--genome", "g.npz", "--map", "defense", "--target-at", f"{x},{y}"]
    )
    with pytest.raises(ScenarioError, match=r"^--target-at .* is inside a building of map 'defense'$"):
        scenario_from_args(args)


def test_replay_summary_words_each_tag_by_its_outcome(
    genome: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """A tag within TAG_RADIUS_M reads 'hit the target', a farther one 'missed'; never 'tagged at'."""
    argv = ["replay", str(genome), "--map", "plain", "--seed", "3"]
    capsys.readouterr()
    assert gs_main([*argv, "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert gs_main(argv) == 0
    lines = capsys.readouterr().out.splitlines()
    assert "tagged at" not in "\n".join(lines)
    assert lines[0].endswith(
        f"{out['steps']} steps, target {out['target']['state']}, ending at "
        f"({out['target']['position_m'][0]:.1f}, {out['target']['position_m'][1]:.1f})"
    )
    misses = 0
    for m in out["mavs"]:
        line = next(li for li in lines if li.startswith(f"  MAV {m['id']}: "))
        d = m["tag_distance_m"]
        if d is None:
            assert "tag " not in line.split(",", 1)[1]
        elif d <= TAG_RADIUS_M:
            assert line.endswith(f"; hit the target: tag {d:.2f} m from it (tag radius {TAG_RADIUS_M:g} m)")
        else:
            misses += 1
            assert line.endswith(f"; missed: tag {d:.2f} m from the target (tag radius {TAG_RADIUS_M:g} m)")
    assert misses >= 1  # this random team fires its tags far from the target


def test_tag_words() -> None:
    from ground_station.replay_cmd import tag_words

    assert tag_words(TAG_RADIUS_M).startswith("hit the target: tag 2.20 m from it")
    assert tag_words(249.19) == f"missed: tag 249.19 m from the target (tag radius {TAG_RADIUS_M:g} m)"


def test_output_into_a_pipe_closed_early_ends_quietly(tmp_path: Path) -> None:
    """`mav-gs genome show g.npz | head -1`: the reader closes after one line while mav-gs still
    writes (its output is far longer than a pipe holds); stderr stays empty, exit status 141."""
    path = tmp_path / "long.npz"
    lay = layout_for(False)
    save_genome(
        path,
        GenomeFile(
            genome=np.zeros(lay.genome_length),
            layout=lay,
            experiment="long",
            provenance={"notes": [f"line {i}" for i in range(20_000)]},
        ),
    )
    writer = subprocess.Popen(
        [sys.executable, "-m", "ground_station.cli", "genome", "show", str(path)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        env=ENV,
        cwd=tmp_path,
    )
    first = writer.stdout.readline()
    writer.stdout.close()  # the reader is gone
    err = writer.stderr.read().decode()
    rc = writer.wait(timeout=120)
    assert first == b"{\n"
    assert err == "", err
    assert rc == EXIT_BROKEN_PIPE


def test_output_into_a_pipe_closed_at_once_ends_quietly(genome: Path, tmp_path: Path) -> None:
    """The short output of `genome show` is written when the command returns, after the reader
    has gone (`... | true`): the write fails inside mav-gs's net, not at the interpreter's exit."""
    writer = subprocess.Popen(
        [sys.executable, "-m", "ground_station.cli", "genome", "show", str(genome)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        env=ENV,
        cwd=tmp_path,
    )
    writer.stdout.close()
    err = writer.stderr.read().decode()
    rc = writer.wait(timeout=120)
    assert err == "", err
    assert rc == EXIT_BROKEN_PIPE


def test_swarm_programs_end_quietly_on_a_closed_pipe(capsys: pytest.CaptureFixture[str]) -> None:
    """``sitl.proc.run_main`` (mav-swarm, mav-sitl, mav-autopilot): the same status, nothing said."""
    import signal

    from sitl.proc import run_main

    saved = {sig: signal.getsignal(sig) for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)}
    try:

        def cut_off() -> int:
            raise BrokenPipeError(32, "Broken pipe")

        assert run_main("mav-swarm", cut_off) == EXIT_BROKEN_PIPE
        assert capsys.readouterr().err == ""
    finally:
        for sig, handler in saved.items():
            signal.signal(sig, handler)
