"""A fitness function of the user's own (``tests/plugin_fitness.py``) selected by name in an
experiment, with no edit to ``evolve/``: the trainer scores with it, evolution climbs it, and
bad names and readings are refused in one line."""

from __future__ import annotations

import numpy as np
import pytest

from evolve import run_dir as rd
from evolve.config import ConfigError, load_experiment, with_overrides
from evolve.fitness import fitness_for, fitness_individual
from evolve.trainer import Trainer, build_parts, evaluate_generation
from tests.plugin_fitness import closing

KIND = "tests.plugin_fitness:closing"


def _cfg(**kw):
    return with_overrides(
        load_experiment("prelim-plain"),
        name="plugin-fitness",
        population=20,
        parents=4,
        copies=5,
        tests=2,
        checkpoint_every=0,
        flights_every=0,
        kind=KIND,
        **kw,
    )


def test_the_trainer_scores_with_the_named_user_fitness():
    parts = build_parts(_cfg(generations=1), 3)
    res = evaluate_generation(parts, parts.optimizer.init())
    expected = closing(res.stats, 2)
    np.testing.assert_array_equal(res.fitness, expected)
    assert not np.array_equal(res.fitness, fitness_individual(res.stats, 2))  # not the paper's (1)


def test_evolution_climbs_a_user_fitness(tmp_path):
    """12 generations of 20 teams: the best mean closing distance grows. Measured when written:
    generation 0's best 18.4 m and the best ever by generation 11 539.4 m with run seed 3 (seeds
    0-2: 99.2 -> 551.0, 39.0 -> 537.9, 159.4 -> 503.6 m). Asserted: a gain of 200 m."""
    res = Trainer(_cfg(generations=12), 3, tmp_path / "run", handle_sigint=False).run()
    assert res.finished
    rows = rd.read_history(tmp_path / "run" / rd.HISTORY_FILE)
    assert rows[-1]["fitness_best_so_far"] > rows[0]["fitness_max"] + 200.0, (rows[0], rows[-1])
    assert rows[-1]["fitness_mean"] > rows[0]["fitness_mean"]
    assert (tmp_path / "run" / "config.toml").read_text().count(KIND) == 1  # the run records it


@pytest.mark.parametrize(
    "kind, expect",
    [
        ("closing", "fitness.kind"),
        ("no_such_module_xyz:f", "there is no module no_such_module_xyz"),
        ("tests.plugin_fitness:nothing", "unknown fitness kind 'tests.plugin_fitness:nothing'"),
    ],
)
def test_bad_fitness_names_are_one_clear_line(kind, expect):
    with pytest.raises((ConfigError, ValueError), match=expect):
        build_parts(with_overrides(_cfg(generations=1), kind=kind), 0)


def test_the_beta_readings_are_refused_for_a_user_fitness():
    with pytest.raises(ConfigError, match="take.? none|takes none"):
        _cfg(generations=1, beta_without_tag="team_energy")
    with pytest.raises(ValueError, match="paper's formulas only"):
        fitness_for(KIND, beta_of="capturer")


def test_a_fitness_that_does_not_import_leaves_no_run_directory(tmp_path):
    cfg = with_overrides(_cfg(generations=1), kind="no_such_module_xyz:f")
    with pytest.raises(
        ConfigError, match="'fitness.kind': fitness 'no_such_module_xyz:f': there is no module"
    ):
        Trainer(cfg, 0, tmp_path / "run", handle_sigint=False).run()
    assert not (tmp_path / "run").exists()
