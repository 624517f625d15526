"""A genome carries its scenario: the trainer records the world settings in best.npz
(``GenomeFile.scenario``, ``WorldSettings.to_record``), ``mav-gs replay`` and ``mav-swarm up`` fly
it when no flag is given (one line on stderr says so), a flag over a recorded value warns, a map
whose digest differs from the recorded one warns naming both, files from before load and fly
the flags' defaults, and outcome.json records the scenario flown."""

from __future__ import annotations

import argparse
import hashlib
import json
from pathlib import Path

import numpy as np
import pytest

from autopilot.genome_file import GenomeError, GenomeFile, load_genome, save_genome
from autopilot.network import MODEL_VERSION, layout_for
from evolve import run_dir as rd
from evolve.config import load_experiment, with_overrides, world_settings
from evolve.trainer import Trainer
from ground_station.cli import main as gs_main
from sitl.scenario_args import ScenarioError, add_scenario_args, scenario_with_genome
from sitl.settings import WorldSettings
from tests.conftest import REPO

# The scenario of the found bug: an evader experiment on plain with a 30-degree beam.
EVADER_PLAIN = dict(
    map="plain", target="evader", evader_speed_divisor=4.0, evader_clearance_m=5.0, sonar_beam_deg=30.0
)
EVADER_FLAGS = [
    "--map",
    "plain",
    "--target",
    "evader",
    "--evader-speed-divisor",
    "4",
    "--evader-clearance-m",
    "5",
    "--sonar-beam-deg",
    "30",
]


def _args(argv: list[str]) -> argparse.Namespace:
    p = argparse.ArgumentParser()
    add_scenario_args(p, from_genome=True)
    return p.parse_args(argv)


def _resolve(argv: list[str], recorded: dict | None, tag_trigger: str = "level", cooperative: bool = False):
    return scenario_with_genome(
        _args(argv), recorded, source="g.npz", tag_trigger=tag_trigger, cooperative=cooperative
    )


@pytest.fixture(scope="module")
def evolved(tmp_path_factory) -> Path:
    """best.npz of a tiny evolution of an evader / plain / 30-degree-beam experiment."""
    cfg = with_overrides(
        load_experiment("prelim-plain"),
        name="tiny-evader",
        population=20,
        parents=4,
        copies=5,
        generations=2,
        tests=2,
        checkpoint_every=0,
        flights_every=0,
        **EVADER_PLAIN,
    )
    out = tmp_path_factory.mktemp("run") / "run"
    assert Trainer(cfg, 0, out, handle_sigint=False).run().finished
    return out / rd.BEST_FILE


def _replay(argv: list[str], capsys) -> tuple[dict, list[str]]:
    capsys.readouterr()
    assert gs_main(["replay", *argv, "--json"]) == 0
    got = capsys.readouterr()
    return json.loads(got.out), got.err.splitlines()


def _old_format_copy(src: Path, dest: Path) -> Path:
    gf = load_genome(src)
    gf.scenario = None
    return save_genome(dest, gf)


# ---------------------------------------------------------------------------- the settings' record
def test_the_record_round_trips_and_names_the_map_content():
    w = WorldSettings(**EVADER_PLAIN)
    rec = w.to_record()
    assert rec["map_sha256"] == w.load_map().content_sha256
    assert json.loads(json.dumps(rec, allow_nan=False)) == rec
    assert WorldSettings.from_record(rec) == w
    older = {k: v for k, v in rec.items() if k not in ("sonar_beam_deg", "evader_clearance_m")}
    assert WorldSettings.from_record(older) == w.replace(sonar_beam_deg=0.0, evader_clearance_m=0.0)
    with pytest.raises(ValueError, match="scenario key 'wind_m_s' is not one this mavswarm knows"):
        WorldSettings.from_record({**rec, "wind_m_s": 3.0})


# ---------------------------------------------------------------------------- the trainer writes it
def test_the_trainer_records_the_experiment_s_world_in_best_npz(evolved):
    gf = load_genome(evolved)
    cfg_world = WorldSettings(**EVADER_PLAIN)
    assert gf.scenario == cfg_world.to_record()
    assert world_settings(load_experiment("prelim-plain")).map == "plain"  # the base experiment's own map


# ---------------------------------------------------------------------------- replay flies it
def test_a_genome_replayed_without_flags_flies_its_own_scenario(evolved, tmp_path, capsys):
    """The bug as found: no flags used to mean downtown, a fixed target and rays."""
    out, err = _replay([str(evolved), "--seed", "1"], capsys)
    assert out["scenario"] == load_genome(evolved).scenario
    assert out["map"] == "plain"
    sha = out["scenario"]["map_sha256"]
    assert err == [
        f"mav-gs replay: scenario from {evolved}: map plain (sha256 {sha[:8]}…), evader speed/4, "
        "clearance 5 m, beam 30°"
    ]
    # The same flight as the scenario's flags give a genome that records none.
    old = _old_format_copy(evolved, tmp_path / "old.npz")
    explicit, _ = _replay([str(old), "--seed", "1", *EVADER_FLAGS], capsys)
    assert explicit == out
    # ... and not the flight of the flags' defaults.
    default, err = _replay([str(old), "--seed", "1"], capsys)
    assert default["scenario"]["map"] == "downtown" and default["scenario"]["target"] == "fixed"
    assert default["mavs"] != out["mavs"]
    assert len(err) == 1 and "not recorded" in err[0] and "map downtown" in err[0]


def test_outcome_json_of_a_record_carries_the_scenario(evolved, tmp_path, capsys):
    rec = tmp_path / "rec"
    capsys.readouterr()
    assert gs_main(["replay", str(evolved), "--seed", "2", "--record", str(rec)]) == 0
    outcome = json.loads((rec / "outcome.json").read_text())
    assert outcome["scenario"] == load_genome(evolved).scenario
    assert WorldSettings.from_record(outcome["scenario"]) == WorldSettings(**EVADER_PLAIN)


def test_a_flag_over_a_recorded_value_warns_and_wins(evolved, capsys):
    out, err = _replay([str(evolved), "--seed", "1", "--map", "downtown", "--sonar-beam-deg", "30"], capsys)
    assert out["scenario"]["map"] == "downtown" and out["scenario"]["sonar_beam_deg"] == 30.0
    assert out["scenario"]["target"] == "evader"  # the keys not given stay the recorded ones
    assert err[1:] == [
        f"mav-gs replay: warning: --map downtown overrides the map plain recorded in {evolved}"
    ]
    assert err[0].startswith(f"mav-gs replay: scenario from {evolved} and flags: map downtown")


# ---------------------------------------------------------------------------- resolution rules
def test_a_fixed_target_over_a_recorded_evader_drops_the_evader_keys():
    rec = WorldSettings(**EVADER_PLAIN).to_record()
    gs = _resolve(["--target", "fixed"], rec)
    assert gs.scenario.world == WorldSettings(map="plain", sonar_beam_deg=30.0)
    assert gs.warnings == ["warning: --target fixed overrides the target evader recorded in g.npz"]
    same = _resolve(["--map", "plain", "--target", "evader", "--evader-speed-divisor", "4"], rec)
    assert same.warnings == [] and same.scenario.world == WorldSettings(**EVADER_PLAIN)


def test_a_map_whose_content_differs_from_the_recorded_digest_warns_naming_both():
    rec = {**WorldSettings(map="plain").to_record(), "map_sha256": "ab" * 32}
    gs = _resolve([], rec)
    now = gs.scenario.map_data.content_sha256
    assert gs.warnings == [
        f"warning: map 'plain' found here has sha256 {now}, but g.npz was evolved on sha256 {'ab' * 32}; "
        "flying the map found here"
    ]
    assert gs.line.startswith("scenario from g.npz: map plain")  # no flag overrides anything
    assert _resolve(["--map", "plain"], rec).warnings == gs.warnings  # the same name given: the same map
    assert _resolve(["--map", "downtown"], rec).warnings == [
        "warning: --map downtown overrides the map plain recorded in g.npz"
    ]


def test_a_recorded_map_that_is_not_found_is_one_error_naming_the_genome():
    rec = {**WorldSettings(map="plain").to_record(), "map": "atlantis"}
    with pytest.raises(
        ScenarioError, match=r"^g\.npz: its recorded map 'atlantis' cannot be loaded here .*; give --map$"
    ):
        _resolve([], rec)
    assert _resolve(["--map", "plain"], rec).scenario.world.map == "plain"


def test_the_genome_s_tag_trigger_and_layout_are_recorded_values_too():
    """A file without a scenario still knows these two: its tag trigger and its layout."""
    gs = _resolve([], None, tag_trigger="rising", cooperative=True)
    assert gs.scenario.world == WorldSettings(cooperative=True, tag_trigger="rising")
    rec = WorldSettings(tag_trigger="rising").to_record()
    assert _resolve(["--tag-trigger", "level"], rec, tag_trigger="rising").warnings == [
        "warning: --tag-trigger level overrides the tag_trigger rising recorded in g.npz"
    ]


# ---------------------------------------------------------------------------- genome files
def test_a_genome_file_without_a_scenario_is_byte_identical_to_before_and_loads(tmp_path):
    lay = layout_for(False)
    gf = GenomeFile(genome=np.linspace(-1, 1, lay.genome_length), layout=lay, experiment="x")
    path = save_genome(tmp_path / "g.npz", gf)
    with np.load(path) as z:
        assert "scenario" not in z.files
    assert load_genome(path).scenario is None
    # A committed best.npz of before: loads as "not recorded", its bytes those its summary names.
    run = REPO / "results" / "paper" / "B-evader" / "s1"
    best = run / rd.BEST_FILE
    assert load_genome(best).scenario is None
    summary = json.loads((run / "summary.json").read_text())
    assert hashlib.sha256(best.read_bytes()).hexdigest() == summary["best_sha256"]


def test_a_scenario_that_contradicts_the_genome_is_refused(tmp_path):
    lay = layout_for(False)
    g = np.zeros(lay.genome_length)
    rec = WorldSettings(map="plain").to_record()
    with pytest.raises(
        GenomeError, match=r"g\.npz: field 'scenario' has tag_trigger 'rising', the genome 'level'"
    ):
        save_genome(
            tmp_path / "g.npz", GenomeFile(genome=g, layout=lay, scenario={**rec, "tag_trigger": "rising"})
        )
    with pytest.raises(
        GenomeError, match=r"g\.npz: field 'scenario' has cooperative True, but the layout is 7-15-2"
    ):
        save_genome(
            tmp_path / "g.npz", GenomeFile(genome=g, layout=lay, scenario={**rec, "cooperative": True})
        )
    with pytest.raises(GenomeError, match=r"g\.npz: scenario holds a NaN"):
        save_genome(
            tmp_path / "g.npz", GenomeFile(genome=g, layout=lay, scenario={**rec, "sonar_beam_deg": np.nan})
        )
    assert list(tmp_path.iterdir()) == []
    np.savez(
        tmp_path / "bad.npz",
        format=np.array("mavswarm-genome"),
        genome=g,
        layout=np.array([7, 15, 2]),
        model_version=np.array(MODEL_VERSION),
        scenario=np.array("[1, 2]"),
    )
    with pytest.raises(
        GenomeError, match=r"bad\.npz: field 'scenario' must be a string holding a JSON object"
    ):
        load_genome(tmp_path / "bad.npz")


# ---------------------------------------------------------------------------- the swarm flies it
@pytest.mark.swarm
def test_mav_swarm_up_defaults_to_the_genome_s_scenario(tmp_path):
    """No scenario flag and no --count: the target process, the vehicles and the autopilots get
    the recorded scenario and team (the outcome the target process writes holds it whole, tag
    trigger and team size included)."""
    from tests.conftest import SwarmRun, homing_genome, wait_no_processes

    world = WorldSettings(**EVADER_PLAIN, tag_trigger="rising", team_size=2)  # no --count: 2 MAVs fly
    lay = layout_for(False)
    g = save_genome(
        tmp_path / "g.npz",
        GenomeFile(
            genome=homing_genome(False, noise=0.5, seed=1, diagonal_m=world.load_map().diagonal_m),
            layout=lay,
            tag_trigger="rising",
            scenario=world.to_record(),
        ),
    )
    out = tmp_path / "outcome.json"
    run = SwarmRun(
        ["--genome", str(g), "--lockstep", "--max-steps", "20", "--base-port", "0"]
        + ["--outcome", str(out), "--command-timeout", "20", "--lost-timeout", "40"],
        tmp_path / "swarm.log",
    )
    try:
        rc, _ = run.wait(timeout=150)
    finally:
        run.kill()
    assert rc == 0, run.stderr()
    outcome = json.loads(out.read_text())
    assert outcome["scenario"] == world.to_record() and outcome["map"] == "plain"
    assert len(outcome["mavs"]) == 2  # the team the genome was evolved for
    assert f"mav-swarm: scenario from {g}: map plain (sha256 " in run.stderr()
    assert not wait_no_processes(str(g))


# ---------------------------------------------------------------------------- a tool attached later
def test_exported_credentials_carry_the_swarm_s_scenario_and_seed(tmp_path):
    from sitl.credentials import make_swarm_credentials, read_credentials_file
    from sitl.swarm import _export_credentials

    rec = WorldSettings(**EVADER_PLAIN, team_size=2).to_record()
    creds = make_swarm_credentials(2)
    _export_credentials(tmp_path / "c", creds, "mavswarm/x", 15000, 15009, 2, scenario=rec, seed=7)
    swarm = read_credentials_file(tmp_path / "c" / "gs.json").swarm
    assert swarm["scenario"] == rec and swarm["seed"] == 7


def test_fly_records_the_swarm_s_scenario_unless_a_world_flag_replaces_it():
    """``mav-gs fly --credentials gs.json`` records what the swarm flies (the scenario and seed
    its credentials carry); a world flag given instead is the flags' scenario, with a warning."""
    from ground_station.fly_cmd import register
    from sitl.scenario_args import swarm_world

    parser = argparse.ArgumentParser()
    register(parser.add_subparsers())
    rec = WorldSettings(**EVADER_PLAIN, team_size=2).to_record()
    args = parser.parse_args(["fly", "--credentials", "gs.json"])
    assert args.seed is None  # not given: the swarm's
    world, warnings = swarm_world(args, rec, source="gs.json")
    assert world.to_record() == rec and warnings == []
    args = parser.parse_args(["fly", "--credentials", "gs.json", "--sonar-beam-deg", "10"])
    world, warnings = swarm_world(args, rec, source="gs.json")
    assert (world.map, world.target, world.sonar_beam_deg) == ("downtown", "fixed", 10.0)
    assert len(warnings) == 1 and "--sonar-beam-deg given" in warnings[0] and "gs.json" in warnings[0]
    world, warnings = swarm_world(parser.parse_args(["fly"]), None, source="-")
    assert world == WorldSettings(map="downtown") and warnings == []
