"""The world settings (``sitl.settings.WorldSettings``): built once from an experiment file, the
scenario flags or a genome file, the same value whichever way, and handed whole to every consumer."""

import argparse
import dataclasses

import numpy as np
import pytest

from autopilot.network import TAG_TRIGGERS as NETWORK_TAG_TRIGGERS
from evolve.config import WorldConfig, load_experiment, with_overrides, world_settings
from maps.loader import load_map
from sitl.scenario_args import add_scenario_args, scenario_from_args
from sitl.settings import WorldSettings, world_keys
from sitl.settings_keys import TAG_TRIGGERS
from sitl.world_rules import WorldRules


def _parse(argv):
    p = argparse.ArgumentParser()
    add_scenario_args(p)
    return scenario_from_args(p.parse_args(argv))


def test_tag_triggers_agree_with_the_network():
    assert TAG_TRIGGERS == NETWORK_TAG_TRIGGERS


def test_the_world_table_is_the_settings_keys():
    """Every [world] key of an experiment file is a settings key of the same name and default,
    but ``maps`` (evolution's: which world each test flies in; one world has one map)."""
    keys = {f.name: f.default for f in world_keys() if f.metadata["toml"] is not None}
    table = {f.name: f.default for f in dataclasses.fields(WorldConfig)}
    assert table.pop("maps") == ()
    assert table == keys


@pytest.mark.parametrize(
    "argv",
    [
        [],
        ["--map", "plain", "--cooperative"],
        ["--target", "evader", "--evader-speed-divisor", "4", "--evader-clearance-m", "5"],
        ["--target", "evader", "--sonar-beam-deg", "30"],
    ],
)
def test_flags_round_trip_through_a_swarm_process_argv(argv):
    """What the launcher hands a vehicle or the arbiter (``to_argv``) reads back as the same settings."""
    sc = _parse(argv)
    again = _parse(sc.to_argv())
    assert again == sc and again.world == sc.world


def test_an_experiment_and_its_flags_give_the_same_settings():
    cfg = with_overrides(load_experiment("A2"), sonar_beam_deg=30.0, evader_clearance_m=5.0)
    w = world_settings(cfg)
    flags = _parse(
        [
            "--map",
            cfg.world.map,
            "--target",
            "evader",
            "--evader-speed-divisor",
            repr(cfg.world.evader_speed_divisor),
            "--sonar-beam-deg",
            "30",
            "--evader-clearance-m",
            "5",
        ]
    )
    assert flags.world == w
    assert w.rules() == WorldRules(
        cooperative=False,
        evader_speed_m=w.evader_speed_m,
        evader_clearance_m=5.0,
        beam_cos=w.rules().beam_cos,
        beam_sin=w.rules().beam_sin,
        tag_rising=False,
    )


def test_a_genome_fixes_the_tag_trigger():
    class Genome:
        tag_trigger = "rising"

    assert WorldSettings().with_genome(Genome()).rules().tag_rising


def test_keyword_construction_matches_the_evaluators_older_words():
    m = load_map("plain")
    assert WorldSettings.of(m, evader_divisor=3.0) == WorldSettings(
        map=m.name, target="evader", evader_speed_divisor=3.0
    )
    assert WorldSettings.of(m, evader_divisor=None).target == "fixed"
    with pytest.raises(ValueError, match="sonar beam"):
        WorldSettings(sonar_beam_deg=91.0)
    with pytest.raises(ValueError, match="tag_trigger"):
        WorldSettings(tag_trigger="edge")


def test_placement_cache_is_keyed_by_map_content():
    """Two loads of one map share a placer; a map built after another was freed (whose id may be
    reused) never gets the other's placements."""
    from sitl import scenario

    a = load_map("downtown")
    b = dataclasses.replace(a)  # same content, another object
    assert a.content_sha256 == b.content_sha256
    assert scenario.place_target(a, 7) == scenario.place_target(b, 7)
    other = dataclasses.replace(a, buildings=a.buildings[:-1])
    assert other.content_sha256 != a.content_sha256 and other.name == a.name
    assert scenario._PLACERS[a.content_sha256] is not scenario._placer(other)
    assert all(isinstance(k, str) for k in scenario._PLACERS)
    assert np.isfinite(scenario.place_target(a, 3)).all()
