"""Team size as an experiment key (``[world] team_size``, ``WorldSettings.team_size``): teams of
1, 2, 8 and 16 MAVs evolve, their genome files record the size, ``mav-gs replay`` flies that
many, and ``mav-swarm up`` defaults ``--count`` to it, warning when ``--count`` says otherwise.
(The fast world = oracle at these sizes: ``tests/test_world_parity.py``, ``team-of-*`` cases.)"""

from __future__ import annotations

import argparse
import json

import numpy as np
import pytest

from autopilot.genome_file import GenomeFile, load_genome, save_genome
from autopilot.network import layout_for
from evolve import run_dir as rd
from evolve.config import ConfigError, load_experiment, to_toml, with_overrides, world_settings
from evolve.evaluator import BatchEvaluator
from evolve.trainer import Trainer
from ground_station.cli import main as gs_main
from sitl.outcome import outcome_from_stats
from sitl.scenario import place_target
from sitl.settings import WorldSettings
from sitl.swarm import _team_size


def _tiny(n: int):
    return with_overrides(
        load_experiment("prelim-plain"),
        name=f"team-of-{n}",
        population=8,
        parents=2,
        copies=4,
        generations=2,
        tests=2,
        checkpoint_every=0,
        flights_every=0,
        team_size=n,
    )


@pytest.mark.parametrize("n", [1, 2, 8, 16])
def test_a_team_of_n_evolves_records_its_size_and_replays_as_n(tmp_path, capsys, n):
    cfg = _tiny(n)
    assert Trainer(cfg, 0, tmp_path / "run", handle_sigint=False).run().finished
    gf = load_genome(tmp_path / "run" / rd.BEST_FILE)
    assert gf.scenario["team_size"] == n
    assert f"team_size = {n}" in (tmp_path / "run" / rd.CONFIG_FILE).read_text()
    capsys.readouterr()
    assert gs_main(["replay", str(tmp_path / "run" / rd.BEST_FILE), "--seed", "5", "--json"]) == 0
    got = json.loads(capsys.readouterr().out)
    assert len(got["mavs"]) == n and got["scenario"]["team_size"] == n
    world = world_settings(cfg)
    be = BatchEvaluator(world, n_hidden=cfg.network.hidden)
    assert be.team_size == n
    tgt = np.array([place_target(be.map_data, 5)])
    stats, _ = be.evaluate(gf.genome[None, :], [5], targets=tgt)
    want = outcome_from_stats(stats, 0, map_name="plain", seed=5, cooperative=False)
    assert [m["end_step"] for m in got["mavs"]] == [m["end_step"] for m in want["mavs"]]
    assert [m["end_position_m"] for m in got["mavs"]] == [m["end_position_m"] for m in want["mavs"]]


def test_the_default_team_leaves_every_record_as_it_was():
    cfg = load_experiment("prelim-plain")
    assert cfg.world.team_size == 4 and "team_size" not in to_toml(cfg)  # committed digests hold


@pytest.mark.parametrize("bad", [0, 129, 2.5, True])
def test_a_team_size_out_of_range_is_refused_by_name(bad):
    with pytest.raises(ConfigError, match="team_size"):
        with_overrides(load_experiment("prelim-plain"), team_size=bad)


def test_memory_bound_counts_the_mavs():
    with pytest.raises(ConfigError, match="population x budget.tests x world.team_size"):
        with_overrides(load_experiment("prelim-plain"), population=10_000, tests=1_000, team_size=8)


def _genome_for(tmp_path, n: int | None):
    """A genome file recording a team of ``n`` (None: a scenario from before team_size was recorded)."""
    rec = WorldSettings(map="plain", team_size=n or 4).to_record()
    if n is None:
        del rec["team_size"]
    lay = layout_for(False)
    return save_genome(tmp_path / "g.npz", GenomeFile(np.zeros(lay.genome_length), lay, scenario=rec))


@pytest.mark.parametrize(
    ("recorded", "count", "want", "warns"),
    [(8, None, 8, False), (8, 8, 8, False), (8, 3, 3, True), (None, None, 4, False), (None, 3, 3, False)],
)
def test_mav_swarm_up_count_defaults_to_the_genome_s_team(tmp_path, recorded, count, want, warns):
    g = _genome_for(tmp_path, recorded)
    gf = load_genome(g)
    args = argparse.Namespace(count=count, genome=str(g))
    evolved_for = WorldSettings.from_record(gf.scenario).team_size
    warnings = _team_size(args, gf.scenario, evolved_for)
    assert args.count == want
    assert bool(warnings) == warns
    if warns:
        assert warnings == [f"warning: --count 3 overrides the team of 8 MAVs that {g} was evolved for"]
