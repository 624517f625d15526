"""Fitness (2) as the paper writes it: beta is the energy left of the MAV whose tag captured the
target ("the MAV that had eventually neutralized the target"), 0 in a test without a capture,
averaged over all the team's tests; the earlier reading (the closest tagger's energy) beside it.

The episodes are flown by the world model itself (``sitl.world.Episode`` with scripted steering,
and the batch evaluator with a hand-built genome); the expected energies are worked out from the
steps flown, not read back from the code under test."""

from __future__ import annotations

import math

import numpy as np
import pytest

from evolve.config import ConfigError, load_experiment, loads_experiment, to_toml, with_overrides
from evolve.evaluator import BatchEvaluator
from evolve.fitness import capturer_energy, episode_measures, fitness_cooperative, fitness_for
from evolve.stats import EpisodeStats
from maps.loader import load_map
from sitl.params import CAPTURED, ENERGY_PER_STEP, ENERGY_START, STEP_LENGTH_M, TAG, TAGGED
from tests.test_world_rules import episode, make_map

L = STEP_LENGTH_M
NORTH = 0.0
OMEGA = 50.0


def energy_after(steps: int) -> float:
    e = ENERGY_START
    for _ in range(steps):
        e = e - ENERGY_PER_STEP
    return e


def stats_of(episodes, diagonal_m: float = 1000.0) -> EpisodeStats:
    """One EpisodeStats of finished ``Episode`` objects, in order (start distances unused: 0)."""
    n = episodes[0].x_m.shape[0]
    return EpisodeStats(
        end_reason=np.stack([ep.reason for ep in episodes]),
        end_step=np.stack([ep.end_step for ep in episodes]),
        end_pos_m=np.stack([np.c_[ep.x_m, ep.y_m] for ep in episodes]),
        energy_left=np.stack([ep.energy for ep in episodes]),
        tag_distance_m=np.stack([ep.tag_distance_m for ep in episodes]),
        start_distance_m=np.zeros((len(episodes), n)),
        end_distance_m=np.zeros((len(episodes), n)),
        target_state=np.array([ep.state for ep in episodes]),
        target_pos_m=np.array([(ep.tx_m, ep.ty_m) for ep in episodes]),
        steps=np.array([ep.k for ep in episodes]),
        diagonal_m=diagonal_m,
    )


def two_step_capture(first_m: float = 0.5, second_m: float = 1.0, gap: int = 10):
    """MAV 0 tags in step 0, ``first_m`` from the target (tagged); MAV 1 flies north and tags in
    step ``gap``, ``second_m`` from it (captured); MAV 2 flies on, far away."""
    tx, ty = 100.0, 100.0
    starts = [(tx - first_m, ty - L, NORTH), (tx + second_m, ty - (gap + 1) * L, NORTH), (20.0, 20.0, NORTH)]
    ep = episode(make_map(200, 200), starts, target=(tx, ty), cooperative=True)
    ep.step([0.0] * 3, [True, False, False])
    assert ep.state == TAGGED
    for _ in range(1, gap):
        ep.step([0.0] * 3, [False] * 3)
    ep.step([0.0] * 3, [False, True, False])
    assert ep.over and ep.state == CAPTURED and ep.k == gap + 1
    return ep


def test_capture_beta_is_the_capturing_mavs_energy_not_the_first_taggers():
    ep = two_step_capture()
    stats = stats_of([ep])
    assert ep.tag_distance_m[0] == pytest.approx(0.5, abs=1e-9) and ep.tag_distance_m[1] == pytest.approx(
        1.0, abs=1e-9
    )
    # the first tagger flew 1 step, the capturing one 11; the closest tag is the first (0.5 m)
    assert capturer_energy(stats)[0] == energy_after(11) == ep.energy[1]
    assert episode_measures(stats, beta_of="capturer")["beta"][0] == energy_after(11)
    assert episode_measures(stats, beta_of="closest_tag")["beta"][0] == energy_after(1)
    # one test: 12.5 + 25 + 50 (approached, hit, captured) + 10 phi (MAV 2 flies) + beta/50
    f = fitness_cooperative(stats, 1)[0]
    assert f == pytest.approx(OMEGA / 4 + OMEGA / 2 + OMEGA + 10.0 + energy_after(11) / 50.0, rel=1e-12)
    assert fitness_cooperative(stats, 1, beta_of="closest_tag")[0] - f == pytest.approx(
        (energy_after(1) - energy_after(11)) / 50.0, rel=1e-9
    )


def test_two_tags_in_one_step_capture_beta_of_that_step():
    tx, ty = 100.0, 100.0
    ep = episode(
        make_map(200, 200),
        [(tx - 1.05, ty - L, NORTH), (tx + 1.05, ty - L, NORTH), (20.0, 20.0, NORTH)],
        target=(tx, ty),
        cooperative=True,
    )
    ep.step([0.0] * 3, [True, True, False])
    assert ep.state == CAPTURED and list(ep.reason[:2]) == [TAG, TAG]
    assert capturer_energy(stats_of([ep]))[0] == energy_after(1)


def test_a_hit_that_does_not_capture_adds_nothing_to_beta():
    """A first tag whose window runs out, and then every MAV ends: no capture, beta 0 (the earlier
    reading gives the hitter's energy)."""
    tx, ty = 100.0, 100.0
    ep = episode(
        make_map(200, 200),
        [(tx - 0.5, ty - L, NORTH), (150.0, 150.0, NORTH)],
        target=(tx, ty),
        cooperative=True,
    )
    ep.step([0.0, 0.0], [True, False])
    ep.step([0.0, 0.0], [False, True])  # the other one tags far away
    assert ep.over and ep.state == TAGGED
    stats = stats_of([ep])
    assert episode_measures(stats, beta_of="capturer")["beta"][0] == 0.0
    assert episode_measures(stats, beta_of="closest_tag")["beta"][0] == energy_after(1)


def test_tagging_at_once_far_away_earns_nothing_from_beta_under_the_papers_reading():
    """Every MAV tags in step 0, mostly hundreds of metres from the target, in 12 tests: the earlier
    reading scores beta/50 = 99.96 for it, the paper's reading nothing from beta (what is left is
    12.5 for each test in which a tag happened to land within 56 m)."""
    downtown = load_map("downtown")
    n_in, n_hidden = 9, 18
    g = np.zeros(n_hidden * (n_in + 1) + 2 * (n_hidden + 1))
    g[n_hidden * (n_in + 1) + n_hidden + 1] = 1e9  # the tag output's bias: always high
    stats, _ = BatchEvaluator(downtown, cooperative=True, n_hidden=n_hidden).evaluate(g[None], np.arange(12))
    assert (stats.end_reason == TAG).all() and (stats.steps == 1).all()
    approached = int(np.sum(stats.tag_distance_m.min(axis=1) <= 56.0))
    assert approached < 3 and (stats.tag_distance_m > 2.2).all()  # no hit, no capture
    paper = fitness_for("cooperative")(stats, 12)[0]
    earlier = fitness_for("cooperative", beta_of="closest_tag")(stats, 12)[0]
    assert paper == OMEGA / 4 * approached
    assert earlier - paper == pytest.approx(energy_after(1) / 50.0, rel=1e-12) and earlier - paper > 99.9


def test_beta_is_averaged_over_all_the_tests():
    """One captured test among four: mean beta = capturer's energy / 4 (not / 1)."""
    capture = two_step_capture()
    misses = []
    for x in (30.0, 60.0, 90.0):  # every MAV ends at the west edge of the map, no tag
        misses.append(
            episode(
                make_map(200, 200),
                [(x, 50.0, 3 * math.pi / 2)] * 1 + [(x, 150.0, 3 * math.pi / 2)] * 2,
                target=(100.0, 100.0),
                cooperative=True,
            )
        )
    for ep in misses:
        while not ep.over:
            ep.step([0.0] * 3, [False] * 3)
    stats = stats_of([capture, *misses])
    assert list(stats.target_state) == [CAPTURED, 0, 0, 0]
    m = episode_measures(stats, beta_of="capturer")
    assert m["beta"].mean() == energy_after(11) / 4
    f = fitness_cooperative(stats, 4)[0]
    assert f == pytest.approx(OMEGA / 4 + OMEGA / 2 + OMEGA + 10.0 + energy_after(11) / 4 / 50.0, rel=1e-12)


def test_capturer_energy_refuses_a_capture_without_a_capturing_hit():
    ep = two_step_capture()
    stats = stats_of([ep])
    bad = EpisodeStats(
        **{**{k: getattr(stats, k) for k in stats.__dataclass_fields__}, "end_step": np.array([[1, 5, 11]])}
    )
    with pytest.raises(ValueError, match="captured episode without a hit in its last step"):
        capturer_energy(bad)


# -------------------------------------------------------------------------------- the config key
def test_fitness_2_experiments_default_to_the_papers_beta_and_the_variants_keep_the_earlier():
    for name in ("B-fixed", "B-evader", "C-unscaled", "C-scaled"):
        assert load_experiment(name).fitness.beta_of == "capturer"
        assert load_experiment(f"{name}-beta-closest").fitness.beta_of == "closest_tag"
    for name in ("A1", "prelim-plain", "D-defense"):  # (1) and (3): the closest tagger
        assert load_experiment(name).fitness.beta_of == "closest_tag"
    # a user's own file with fitness (2) and no beta_of gets the paper's reading
    mine = loads_experiment(
        '[world]\ncooperative = true\n[network]\nhidden = 18\n[fitness]\nkind = "cooperative"\n',
        source="mine.toml",
        default_name="mine",
    )
    assert mine.fitness.beta_of == "capturer"
    # switching the kind by override follows the new kind's default
    assert (
        with_overrides(load_experiment("A1"), kind="cooperative", cooperative=True).fitness.beta_of
        == "capturer"
    )
    assert with_overrides(load_experiment("B-fixed"), kind="individual").fitness.beta_of == "closest_tag"


def test_a_record_without_the_key_reads_as_the_earlier_reading_and_digests_stay():
    """Every run's config.toml written before the key existed lacks it: read as a record it is the
    earlier reading (closest tagger), and to_toml of that reading writes no key, so the text and its
    digest are unchanged; the paper's reading is written."""
    old = load_experiment("B-fixed-beta-closest")
    text = to_toml(old)
    assert "beta_of" not in text
    assert loads_experiment(text, source="config.toml").fitness.beta_of == "closest_tag"  # a record
    new = load_experiment("B-fixed")
    assert '\nbeta_of = "capturer"' in to_toml(new)
    assert loads_experiment(to_toml(new), source="config.toml") == new


@pytest.mark.parametrize("key", ['beta_without_tag = "team_energy"', "beta_approached_only = true"])
def test_closest_tag_readings_are_refused_with_the_capturer(key):
    text = f'[world]\ncooperative = true\n[network]\nhidden = 18\n[fitness]\nkind = "cooperative"\n{key}\n'
    with pytest.raises(
        ConfigError, match=r"mine\.toml: 'fitness\.beta_.*needs fitness\.beta_of = 'closest_tag'"
    ):
        loads_experiment(text, source="mine.toml", default_name="mine")
    assert loads_experiment(text + 'beta_of = "closest_tag"\n', source="mine.toml", default_name="mine")
