"""Evolving on several maps (``[world] maps``, ``evolve.generation.evaluate_on_maps``): test j of a
generation flies on map j mod M with the seed it has without maps, the merged statistics are each
map's own batch put back in team-major order (per-episode map diagonals), a config without the key
writes the same bytes as before it existed, bad values are refused naming the key, and a run on
two maps (one a generated city given by path, copied into the run directory) killed between
checkpoints resumes byte-identical."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from evolve import run_dir as rd
from evolve.config import (
    ConfigError,
    list_experiments,
    load_experiment,
    loads_experiment,
    map_worlds,
    to_toml,
    with_overrides,
)
from evolve.evaluator import BatchEvaluator
from evolve.generation import build_parts, evaluate_on_maps
from evolve.replay import resolve_replay
from evolve.seeds import episode_seeds
from evolve.stats import _FIELDS
from evolve.trainer import Trainer
from maps.generate import CityParams, city_text


def test_a_config_without_maps_writes_no_maps_key():
    """Every shipped experiment's record is unchanged: the key is left out at its default."""
    for name, _ in list_experiments():
        cfg = load_experiment(name)
        assert cfg.world.maps == ()
        assert "\nmaps = " not in to_toml(cfg)
        assert [w.map for w in map_worlds(cfg)] == [cfg.world.map]


def test_maps_round_trip_through_the_record(tmp_path):
    cfg = with_overrides(load_experiment("prelim-downtown"), maps=["downtown", "defense"])
    text = to_toml(cfg)
    assert 'maps = ["downtown", "defense"]' in text
    again = loads_experiment(text, base_dir=tmp_path)
    assert again == cfg and again.world.maps == ("downtown", "defense")
    assert [w.map for w in map_worlds(again)] == ["downtown", "defense"]


@pytest.mark.parametrize(
    "world,tests,phrase",
    [
        ('maps = ["downtown"]', 4, "2 to 64 maps"),
        ('maps = "downtown"', 4, "must be an array of non-empty strings"),
        ('maps = ["downtown", ""]', 4, "must be an array of non-empty strings"),
        ('map = "plain"\nmaps = ["downtown", "defense"]', 4, "'world.map' = 'plain' with 'world.maps'"),
        ('maps = ["downtown", "defense", "plain"]', 2, "fewer than the 3 maps"),
    ],
)
def test_bad_maps_are_refused_naming_the_key(world, tests, phrase):
    text = f'name = "x"\n[world]\n{world}\n[budget]\ntests = {tests}\n'
    with pytest.raises(ConfigError, match="world.maps|world.map") as exc:
        loads_experiment(text, source="x.toml")
    assert phrase in str(exc.value) and str(exc.value).startswith("x.toml: ")


def test_test_j_flies_on_map_j_mod_m_as_its_own_batch_would():
    """Each merged episode is, field for field, the one its map's evaluator gives alone."""
    evaluators = (BatchEvaluator(_world("downtown")), BatchEvaluator(_world("defense")))
    rng = np.random.default_rng(3)
    genomes = rng.uniform(-1, 1, (3, evaluators[0].layout.genome_length))
    seeds = episode_seeds(11, 0, 5)
    merged = evaluate_on_maps(evaluators, genomes, seeds)
    assert merged.n_episodes == 3 * 5
    for j in range(5):
        ev = evaluators[j % 2]
        alone, _ = ev.evaluate(genomes, seeds[j : j + 1])
        for team in range(3):
            e = team * 5 + j
            for name in _FIELDS:
                np.testing.assert_array_equal(getattr(merged, name)[e], getattr(alone, name)[team])
            assert merged.diagonal_m[e] == ev.grid.diagonal_m
    assert len(set(merged.diagonal_m.tolist())) == 2


def _world(name: str):
    from sitl.settings import WorldSettings

    return WorldSettings(map=name)


def _two_map_cfg(city_path):
    return with_overrides(
        load_experiment("prelim-downtown"),
        name="two-maps",
        maps=["defense", str(city_path)],
        population=20,
        parents=4,
        copies=5,
        generations=6,
        tests=4,
        checkpoint_every=2,
        flights_every=0,
    )


class Crash(Exception):
    pass


def test_a_two_map_run_killed_between_checkpoints_resumes_byte_identical(tmp_path):
    city = tmp_path / "city-1.geojson"
    city.write_text(city_text(CityParams(seed=1)))
    cfg = _two_map_cfg(city)
    ref = tmp_path / "ref"
    Trainer(cfg, 5, ref, handle_sigint=False).run()

    def crash_at_4(result):
        if result.generation == 4:
            raise Crash

    out = tmp_path / "run"
    with pytest.raises(Crash):
        Trainer(cfg, 5, out, handle_sigint=False, on_result=crash_at_4).run()
    assert rd.checkpoint_generations(out) == [2, 4] and len(rd.read_history(out / rd.HISTORY_FILE)) == 5
    city.unlink()  # the run carries its own copy of the city
    res = Trainer(rd.read_run_config(out), 5, out, handle_sigint=False, resume=True).run()
    assert res.finished and res.resumed_from == 4  # generation 4 computed again
    for name in (rd.HISTORY_FILE, rd.BEST_FILE, rd.BEST_EVER_FILE):
        assert (out / name).read_bytes() == (ref / name).read_bytes(), name

    saved = rd.read_run_config(out)
    assert saved.world.maps == ("defense", "map-1.geojson")
    assert (out / "map-1.geojson").read_text() == city_text(CityParams(seed=1))
    meta = json.loads((out / rd.RUN_FILE).read_text())
    assert [m["name"] for m in meta["maps"]] == ["defense", "city-1"]
    assert [m["file"] for m in meta["maps"]] == [None, "map-1.geojson"]
    # Replay flies test T on its map.
    assert resolve_replay(out, 4, 1).world.map == str(out.absolute() / "map-1.geojson")
    assert resolve_replay(out, 4, 2).world.map == "defense"


def test_a_different_second_map_is_refused_on_resume(tmp_path):
    city = tmp_path / "city-1.geojson"
    city.write_text(city_text(CityParams(seed=1)))
    cfg = dataclasses.replace(
        _two_map_cfg(city), budget=dataclasses.replace(_two_map_cfg(city).budget, generations=2)
    )
    out = tmp_path / "run"
    Trainer(cfg, 5, out, handle_sigint=False, stop_after=1).run()
    (out / "map-1.geojson").write_text(city_text(CityParams(seed=2)))
    with pytest.raises(rd.RunDirError, match=r"world.maps\[1\]"):
        Trainer(rd.read_run_config(out), 5, out, handle_sigint=False, resume=True).run()
    assert len(build_parts(rd.read_run_config(out), 5).evaluators) == 2
