"""The transfer study (``evolve.study.transfer``), ``mav-gs transfer`` and the shipped experiment it
is made for (``evolve/experiments/beyond/maps-fixed.toml``), on a tiny run that the test evolves on
two maps (downtown and defense; population 20, 2 tests, 2 generations): a map's success is the
team flown on it independently; "seen" is decided by a map's content, not its name; the command
writes its two files and never the run directory; bad input and a Ctrl-C are one line and leave
nothing behind."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from autopilot.genome_file import load_genome
from evolve import run_dir as rd
from evolve.config import list_beyond_experiments, load_experiment, map_worlds, with_overrides
from evolve.generation import build_parts
from evolve.seeds import inside_tests
from evolve.study import transfer as tr
from evolve.study.stats import wilson
from evolve.trainer import Trainer
from ground_station import transfer_cmd
from ground_station.cli import main
from maps.generate import CityParams, city_text
from maps.loader import MAPS_DIR, load_map
from sitl.params import CAPTURED
from tests.conftest import tree_digests


@pytest.fixture(scope="module")
def run(tmp_path_factory) -> Path:
    cfg = with_overrides(
        load_experiment("prelim-downtown"),
        maps=["downtown", "defense"],
        population=20,
        parents=4,
        copies=5,
        tests=2,
        generations=2,
    )
    out = tmp_path_factory.mktemp("transfer") / "two-maps-s3"
    Trainer(cfg, 3, out, handle_sigint=False).run()
    assert (out / rd.BEST_FILE).is_file()
    return out


def test_a_maps_success_is_the_team_flown_there_independently(run):
    res = tr.fly_run(run, ["oldtown", "plain"], episodes=12)
    cfg, seed = rd.read_run_config(run), rd.run_seed_of(run)
    base = build_parts(cfg, seed).evaluator
    genome = load_genome(run / rd.BEST_FILE).genome[None, :]
    seeds = tr.transfer_seeds(12)
    assert seeds.size == 12 and int(np.sum(seeds % 2 == 0)) == 6  # half the targets inside
    for row, name in zip(res["maps"], ["oldtown", "plain"], strict=True):
        world = base.world.replace(map=name)
        assert world.load_map().name == name
        from evolve.evaluator import BatchEvaluator

        stats, _ = BatchEvaluator(world, n_hidden=cfg.network.hidden, controller=base.controller).evaluate(
            genome, seeds
        )
        k = int(np.sum(stats.target_state == CAPTURED))
        assert (row["map"], row["captured"], row["episodes"]) == (name, k, 12)
        assert row["wilson95_pct"] == list(wilson(k, 12))
    assert tr.transfer_seeds(5).size == 6  # rounded up to whole pairs


def test_world_keys_set_by_the_study_are_flown(run):
    """--set gps_noise_m=20: the team flown in the run's world with that key changed, and nothing else."""
    from evolve.evaluator import BatchEvaluator

    res = tr.fly_run(run, ["downtown"], episodes=12, world={"gps_noise_m": 20.0})
    cfg, seed = rd.read_run_config(run), rd.run_seed_of(run)
    base = build_parts(cfg, seed).evaluator
    world = base.world.replace(gps_noise_m=20.0)
    genome = load_genome(run / rd.BEST_FILE).genome[None, :]
    stats, _ = BatchEvaluator(world, n_hidden=cfg.network.hidden, controller=base.controller).evaluate(
        genome, tr.transfer_seeds(12)
    )
    assert res["maps"][0]["captured"] == int(np.sum(stats.target_state == CAPTURED))
    assert res["maps"][0]["seen"] is True  # the keys change the world, not which maps were trained on


def test_seen_is_decided_by_content_not_by_name(run, tmp_path):
    copy = tmp_path / "renamed.geojson"
    shutil.copyfile(MAPS_DIR / "defense.geojson", copy)
    res = tr.fly_run(run, ["downtown", str(copy), "oldtown"], episodes=2)
    assert [r["seen"] for r in res["maps"]] == [True, True, False]
    assert res["trained_on"] == sorted({load_map(n).content_sha256 for n in ("downtown", "defense")})


def test_pooling_and_the_wilson_rule_for_reached(run):
    a = tr.fly_run(run, ["oldtown", "downtown"], episodes=4)
    s = tr.summarize([a, a], target_pct=0.0)["prelim-downtown"]
    k = a["maps"][0]["captured"]
    assert s["runs"] == 2 and s["maps"][0]["captured"] == 2 * k and s["maps"][0]["episodes"] == 8
    assert s["maps"][0]["success_pct_t95_half"] == 0.0  # the same run twice
    assert s["maps"][0]["reached"] is True  # any lower bound meets 0 %
    assert s["unseen_pooled"]["episodes"] == 8  # oldtown only: downtown was trained on
    assert tr.reached((80.0, 90.0), 80.0) and not tr.reached((79.9, 99.0), 80.0)
    again = tr.fly_run(run, ["downtown", "oldtown"], episodes=4)
    assert again["maps"][::-1] == a["maps"]  # deterministic, whatever the order of the maps


def test_the_command_writes_its_two_files_and_leaves_the_run_as_it_was(run, tmp_path, monkeypatch):
    before = tree_digests(run)
    monkeypatch.chdir(tmp_path)
    shutil.copyfile(MAPS_DIR / "oldtown.geojson", tmp_path / "old.geojson")
    args = ["transfer", str(run.parent), "--maps", "old.geojson", "plain", "--out", "out", "--episodes", "2"]
    assert main([*args, "--quiet"]) == 0
    assert tree_digests(run) == before
    data = json.loads((tmp_path / "out" / "transfer.json").read_text())
    assert [r["map"] for r in data["runs"][0]["maps"]] == ["old.geojson", "plain"]  # as the user named them
    assert data["provenance"]["command"].startswith("mav-gs transfer ")
    md = (tmp_path / "out" / "TRANSFER.md").read_text()
    assert "| `old.geojson` | unseen |" in md and "every unseen map, pooled" in md
    (tmp_path / "out" / "TRANSFER.md").unlink()
    assert main(["transfer", "--out", "out", "--render-only"]) == 0
    assert (tmp_path / "out" / "TRANSFER.md").read_text() == md


def test_bad_input_is_one_line_naming_it_and_writes_nothing(run, tmp_path, capsys):
    bad = tmp_path / "bad.geojson"
    bad.write_text("{not json")
    out = str(tmp_path / "o")
    for argv, words in (
        ([str(run), "--maps", "nowhere"], "nowhere"),
        ([str(run), "--maps", str(bad)], str(bad)),
        ([str(run), "--maps", "plain", "plain"], "given twice"),
        ([str(run)], "no --maps"),
        ([str(run), "--maps", "plain", "--team", "best-ever", "--episodes", "0"], "--episodes"),
        ([str(run), "--maps", "plain", "--target-pct", "120"], "--target-pct"),
        ([str(run), "--maps", "plain", "--set", "generations=3"], "--set generations"),
        ([str(run), "--maps", "plain", "--set", "maps=['plain']"], "--set maps"),
        ([str(run), "--maps", "plain", "--set", "gps_noise_m=-1"], "gps_noise_m"),
        ([str(tmp_path / "nope"), "--maps", "plain"], "no such run directory"),
    ):
        capsys.readouterr()
        assert main(["transfer", *argv, "--out", out]) == 2
        err = capsys.readouterr().err.strip()
        assert err.count("\n") == 0 and words in err, err
    assert not (tmp_path / "o").exists()


def test_ctrl_c_is_one_line_and_writes_nothing(run, tmp_path, capsys, monkeypatch):
    def interrupt(done, total, text):
        raise KeyboardInterrupt

    monkeypatch.setattr(transfer_cmd, "_progress", interrupt)
    capsys.readouterr()
    assert (
        main(["transfer", str(run), "--maps", "plain", "--out", str(tmp_path / "o"), "--episodes", "2"])
        == 130
    )
    assert capsys.readouterr().err.strip() == "mav-gs: interrupted"
    assert not (tmp_path / "o").exists()


def test_the_shipped_several_maps_experiment_is_what_docs_beyond_says():
    assert [n for n, _ in list_beyond_experiments()] == ["maps-fixed"]
    cfg = load_experiment("maps-fixed")
    maps = [w.map for w in map_worlds(cfg)]
    assert len(maps) == 6 and cfg.budget.tests % (2 * len(maps)) == 0  # each map as often inside as out
    assert inside_tests(cfg.budget.tests) == cfg.budget.tests // 2
    digests = set()
    for m in maps:
        if m.endswith(".geojson"):  # the generated cities: exactly what their recorded parameters make
            path = Path(m)
            params = json.loads(path.read_text())["properties"]["generator"]
            assert path.read_text(encoding="utf-8") == city_text(CityParams(**params)), path
        digests.add(load_map(m).content_sha256)
    assert load_map("oldtown").content_sha256 not in digests  # the hand-made map stays unseen
