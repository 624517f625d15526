"""Fitness formulas (1), (2), (3), the per-episode measures and the team summary, on hand-built
episode statistics whose expected values are worked out by hand in the comments."""

import numpy as np
import pytest

from evolve import config
from evolve.fitness import (
    FITNESS,
    episode_measures,
    fitness,
    fitness_cooperative,
    fitness_for,
    fitness_generalization,
    fitness_individual,
    team_summary,
)
from evolve.stats import EpisodeStats
from sitl.params import (
    BUILDING,
    CAPTURED,
    COLLISION,
    EDGE,
    END_REASON_NAMES,
    ENERGY,
    FLYING,
    LOST,
    TAG,
    TAGGED,
    UNTAGGED,
)

DIAG = 1000.0  # map diagonal used by every case below (alpha of a test without a tag)
F = (FLYING, None, 500.0)  # a MAV still flying, 500 energy left


def tag(distance_m: float, energy: float) -> tuple:
    return (TAG, distance_m, energy)


def dead(reason: int, energy: float = 0.0) -> tuple:
    return (reason, None, energy)


def make_stats(
    episodes: list[tuple[int, list[tuple]]], start_m=None, end_m=None, end_step=None
) -> EpisodeStats:
    """episodes: (target_state, [(end_reason, tag_distance or None, energy_left)] * 4), team-major.
    start_m / end_m: optional [E, 4] MAV-target distances at the start / end (default 400 / 400).
    Episode e runs 10 * (e + 1) steps; end_step: optional [E, 4] steps flown (default: every MAV
    flew to the episode's last step)."""
    e, n = len(episodes), len(episodes[0][1])
    steps = np.arange(1, e + 1, dtype=np.int32) * 10
    reason = np.array([[m[0] for m in mavs] for _, mavs in episodes], dtype=np.int8)
    tag_d = np.array([[np.nan if m[1] is None else m[1] for m in mavs] for _, mavs in episodes])
    energy = np.array([[m[2] for m in mavs] for _, mavs in episodes], dtype=np.float64)
    return EpisodeStats(
        end_reason=reason,
        end_step=np.repeat(steps[:, None], n, axis=1) if end_step is None else np.asarray(end_step, np.int32),
        end_pos_m=np.zeros((e, n, 2)),
        energy_left=energy,
        tag_distance_m=tag_d,
        start_distance_m=np.full((e, n), 400.0) if start_m is None else np.asarray(start_m, dtype=np.float64),
        end_distance_m=np.full((e, n), 400.0) if end_m is None else np.asarray(end_m, dtype=np.float64),
        target_state=np.array([s for s, _ in episodes], dtype=np.int8),
        target_pos_m=np.zeros((e, 2)),
        steps=steps,
        diagonal_m=DIAG,
    )


# Two teams x 4 tests (individual tags: the first tag within 2.2 m captures).
TWO_TEAMS = [
    # team 0
    (CAPTURED, [tag(1.5, 3000.0), F, F, F]),  # t0: alpha 1.5, beta 3000, phi 3, captured
    (UNTAGGED, [dead(EDGE), tag(40.0, 2000.0), tag(10.0, 2500.0), dead(BUILDING)]),  # t1: alpha 10, beta 2500
    (UNTAGGED, [dead(ENERGY), dead(COLLISION), dead(COLLISION), dead(LOST)]),  # t2: no tag: 1000, 0
    (CAPTURED, [F, dead(COLLISION), dead(COLLISION), tag(2.0, 4000.0)]),  # t3: alpha 2, beta 4000, phi 1
    # team 1
    (CAPTURED, [F, F, tag(0.5, 4500.0), F]),  # t0: alpha 0.5, beta 4500, phi 3, captured
    (CAPTURED, [tag(2.2, 1000.0), dead(EDGE), F, F]),  # t1: alpha 2.2 (on the radius: counts), phi 2
    (UNTAGGED, [tag(56.0, 100.0), tag(60.0, 200.0), dead(BUILDING), dead(BUILDING)]),  # t2: 56, 100
    (UNTAGGED, [dead(ENERGY), tag(3.0, 3500.0), dead(ENERGY), dead(ENERGY)]),  # t3: alpha 3, beta 3500
]

# Start 400 m from the target everywhere; end distances chosen so that v per test is known.
END_M = [
    [100, 200, 300, 400],  # team 0 t0: v = mean(300, 200, 100, 0) = 150
    [400, 400, 400, 400],  # t1: v = 0
    [500, 500, 500, 500],  # t2: v = -100
    [0, 0, 0, 0],  # t3: v = 400
    *([[400] * 4] * 4),  # team 1: v = 0 in every test
]


def test_episode_measures_by_hand():
    m = episode_measures(make_stats(TWO_TEAMS, end_m=END_M))
    np.testing.assert_array_equal(m["captured"], [1, 0, 0, 1, 1, 1, 0, 0])
    np.testing.assert_array_equal(m["hit"], [1, 0, 0, 1, 1, 1, 0, 0])  # tag <= 2.2 m
    np.testing.assert_array_equal(m["approached"], [1, 1, 0, 1, 1, 1, 1, 1])  # tag <= 56 m
    np.testing.assert_array_equal(m["tagged"], [1, 1, 0, 1, 1, 1, 1, 1])
    np.testing.assert_array_equal(m["alpha"], [1.5, 10.0, DIAG, 2.0, 0.5, 2.2, 56.0, 3.0])
    np.testing.assert_array_equal(m["beta"], [3000, 2500, 0, 4000, 4500, 1000, 100, 3500])
    np.testing.assert_array_equal(m["phi"], [3, 0, 0, 1, 3, 2, 0, 0])
    np.testing.assert_array_equal(m["v"], [150, 0, -100, 400, 0, 0, 0, 0])


def test_no_tag_alpha_is_diagonal_beta_zero_and_phi_counts_only_flying():
    """A test without a tag scores alpha = map diagonal and beta = 0, whatever energy the MAVs
    kept; phi counts MAVs with end_reason FLYING only (a tag, a crash or an empty tank is not)."""
    stats = make_stats(
        [
            (UNTAGGED, [F, F, dead(EDGE, 4900.0), dead(BUILDING, 4000.0)]),  # no tag; 2 flying
            (CAPTURED, [tag(1.0, 10.0), dead(COLLISION, 3000.0), dead(ENERGY, 1.0), F]),  # 1 flying
        ]
    )
    m = episode_measures(stats)
    assert m["alpha"][0] == DIAG and m["beta"][0] == 0.0
    assert list(m["phi"]) == [2, 1]
    assert m["beta"][1] == 10.0  # energy of the tagging MAV, not of the others


def test_beta_without_tag_team_energy_variant():
    """The variant: a test without a tag scores beta = the team's mean energy left at the end of
    its flights; tests with a tag are unchanged, and so is every other measure."""
    stats = make_stats(
        [
            (UNTAGGED, [F, F, dead(EDGE, 4900.0), dead(BUILDING, 4000.0)]),
            (CAPTURED, [tag(1.0, 10.0), dead(COLLISION, 3000.0), dead(ENERGY, 1.0), F]),
        ]
    )
    flying_energy = stats.energy_left[0, 0]  # what the helper gives a MAV still flying
    base, alt = episode_measures(stats), episode_measures(stats, "team_energy")
    assert alt["beta"][0] == (2 * flying_energy + 4900.0 + 4000.0) / 4 and base["beta"][0] == 0.0
    assert alt["beta"][1] == base["beta"][1] == 10.0
    for k in base:
        if k != "beta":
            np.testing.assert_array_equal(alt[k], base[k])
    with pytest.raises(ValueError, match="beta_without_tag"):
        episode_measures(stats, "half")


def test_beta_approached_only_variant():
    """beta_approached_only: the closest tag counts for beta only within 56 m (approached); a
    test whose closest tag is farther scores beta as a test without a tag (0, or the team's
    energy with team_energy). Alpha and every other measure are unchanged; fitness (2) of a team
    that tags at once, far from the target, loses its beta/50."""
    stats = make_stats(
        [
            (UNTAGGED, [tag(300.0, 4997.86), tag(420.0, 4997.86), tag(500.0, 4997.86), tag(610.0, 4997.86)]),
            (UNTAGGED, [tag(56.0, 4000.0), tag(70.0, 3000.0), F, F]),  # closest at 56 m: approached
            (CAPTURED, [tag(1.0, 10.0), tag(2.0, 20.0), F, F]),
            (UNTAGGED, [tag(57.0, 4100.0), F, F, dead(BUILDING, 2000.0)]),  # closest just beyond 56 m
        ]
    )
    base = episode_measures(stats)
    alt = episode_measures(stats, beta_approached_only=True)
    np.testing.assert_array_equal(base["beta"], [4997.86, 4000.0, 10.0, 4100.0])
    np.testing.assert_array_equal(alt["beta"], [0.0, 4000.0, 10.0, 0.0])
    team = episode_measures(stats, "team_energy", beta_approached_only=True)
    assert team["beta"][0] == 4997.86 and team["beta"][3] == np.mean(stats.energy_left[3])
    for k in base:
        if k != "beta":
            np.testing.assert_array_equal(alt[k], base[k])
    at_once = make_stats([(UNTAGGED, [tag(300.0 + 10 * i, 4997.86) for i in range(4)])] * 12)
    closest = fitness_for("cooperative", beta_of="closest_tag")
    assert closest(at_once, 12)[0] == pytest.approx(4997.86 / 50.0)
    assert fitness_for("cooperative", beta_approached_only=True, beta_of="closest_tag")(at_once, 12)[0] == 0.0
    plain = closest(stats, 4)[0]
    assert fitness_for("cooperative", beta_approached_only=True, beta_of="closest_tag")(stats, 4)[
        0
    ] == pytest.approx(plain - (4997.86 + 4100.0) / 4 / 50.0)
    with pytest.raises(ValueError, match="beta_of='closest_tag'"):
        fitness_for("cooperative", beta_approached_only=True)(stats, 4)


@pytest.mark.parametrize("kind", sorted(config.FITNESS_KINDS))  # the paper's three
def test_fitness_for_applies_the_beta_choice(kind):
    """Default: the plain formula. team_energy: the same formula plus (Δ mean beta) / divisor for
    the tests without a tag (divisor 50 in (1) and (2), 10 in (3))."""
    stats = make_stats(
        [
            (UNTAGGED, [F, F, dead(EDGE, 4900.0), dead(BUILDING, 4000.0)]),  # no tag
            (CAPTURED, [tag(1.0, 10.0), dead(COLLISION, 3000.0), dead(ENERGY, 1.0), F]),
        ]
        * 2
    )  # two teams of two tests
    assert fitness_for(kind) is FITNESS[kind]
    plain = fitness_for(kind, beta_of="closest_tag")(stats, 2)
    alt = fitness_for(kind, "team_energy", beta_of="closest_tag")(stats, 2)
    db = (
        (episode_measures(stats, "team_energy")["beta"] - episode_measures(stats)["beta"])
        .reshape(2, 2)
        .mean(axis=1)
    )
    divisor = 10.0 if kind == "generalization" else 50.0
    assert db[0] > 1000.0  # the test without a tag: beta 0 -> the team's mean energy
    np.testing.assert_allclose(alt - plain, db / divisor, rtol=1e-12)
    with pytest.raises(ValueError, match="beta_without_tag"):
        fitness_for(kind, "half")


def test_beta_is_the_closest_taggers_energy_ties_to_lower_id():
    stats = make_stats([(UNTAGGED, [tag(9.0, 1.0), tag(5.0, 2.0), tag(5.0, 3.0), tag(7.0, 4.0)])])
    m = episode_measures(stats)
    assert m["alpha"][0] == 5.0 and m["beta"][0] == 2.0


def test_fitness_individual_formula_1_by_hand():
    f = fitness_individual(make_stats(TWO_TEAMS), tests=4)
    # team 0: -mean(alpha) = -(1.5 + 10 + 1000 + 2)/4 = -253.375
    #         mean(beta)/50 = (3000 + 2500 + 0 + 4000)/4/50 = 2375/50 = 47.5
    #         50 sigma = 50 * 2 = 100;  10 phi = 10 * (3 + 0 + 0 + 1) = 40
    #         f = -253.375 + 47.5 + 100 + 40 = -65.875
    # team 1: -(0.5 + 2.2 + 56 + 3)/4 = -15.425;  (4500 + 1000 + 100 + 3500)/4/50 = 45.5
    #         50 * 2 = 100;  10 * (3 + 2 + 0 + 0) = 50;  f = -15.425 + 45.5 + 150 = 180.075
    np.testing.assert_allclose(f, [-65.875, 180.075], rtol=1e-13)
    assert f.shape == (2,) and f.dtype == np.float64


def test_fitness_cooperative_formula_2_by_hand_on_two_teams():
    """The earlier reading (beta of the closest tagger); the paper's reading is tested below."""
    f = fitness_cooperative(make_stats(TWO_TEAMS), tests=4, beta_of="closest_tag")
    # team 0: gamma 3 (t0, t1, t3 approached), eta 2, lambda 2, phi 4, mean beta 2375
    #         3*12.5 + 2*25 + 2*50 + 10*4 + 2375/50 = 37.5 + 50 + 100 + 40 + 47.5 = 275
    # team 1: gamma 4 (56 m is on the approach radius), eta 2 (3 m is not a hit), lambda 2, phi 5,
    #         mean beta 2275: 4*12.5 + 2*25 + 2*50 + 50 + 45.5 = 295.5
    np.testing.assert_allclose(f, [275.0, 295.5], rtol=1e-13)


def test_fitness_cooperative_approach_hit_capture_combinations():
    """Each level adds its own term: a captured test is also hit and approached (87.5 in all)."""
    stats = make_stats(
        [
            (UNTAGGED, [tag(30.0, 1000.0), dead(EDGE), dead(EDGE), dead(EDGE)]),  # approached only
            (UNTAGGED, [tag(1.0, 2000.0), dead(EDGE), dead(ENERGY), dead(ENERGY)]),  # hit; window ran out
            (CAPTURED, [tag(2.0, 3000.0), tag(1.0, 2500.0), F, F]),  # captured by two tags; 2 flying
            (TAGGED, [tag(0.2, 4000.0), tag(80.0, 10.0), dead(BUILDING), F]),  # hit, still tagged; 1 flying
            (UNTAGGED, [tag(57.0, 5000.0), dead(EDGE), dead(EDGE), dead(EDGE)]),  # too far: nothing
        ]
    )
    f = fitness_cooperative(stats, tests=5, beta_of="closest_tag")
    # gamma = 4 (30, 1, 1, 0.2 m), eta = 3 (1, 1, 0.2 m), lambda = 1, phi = 0 + 0 + 2 + 1 + 0 = 3
    # beta per test = 1000, 2000, 2500 (closest tagger of t2 is the 1.0 m one), 4000, 5000 -> mean 2900
    # f = 4*12.5 + 3*25 + 1*50 + 10*3 + 2900/50 = 50 + 75 + 50 + 30 + 58 = 263
    np.testing.assert_allclose(f, [263.0], rtol=1e-13)
    # one test per team: each row's own score
    per_test = fitness_cooperative(stats, tests=1, beta_of="closest_tag")
    # t0: 12.5 + 1000/50 = 32.5; t1: 12.5 + 25 + 2000/50 = 77.5; t2: 12.5 + 25 + 50 + 20 + 2500/50 = 157.5
    # t3: 12.5 + 25 + 10 + 4000/50 = 127.5; t4: 5000/50 = 100
    np.testing.assert_allclose(per_test, [32.5, 77.5, 157.5, 127.5, 100.0], rtol=1e-13)


def test_fitness_generalization_formula_3_by_hand():
    f = fitness_generalization(make_stats(TWO_TEAMS, end_m=END_M), tests=4)
    # team 0: mean v = (150 + 0 - 100 + 400)/4 = 112.5 -> /8 = 14.0625
    #         -mean(alpha) = -253.375; mean(beta)/10 = 237.5; 50 sigma = 100; 10 phi = 40
    #         f = 14.0625 - 253.375 + 237.5 + 100 + 40 = 138.1875
    # team 1: v = 0; -15.425 + 2275/10 + 100 + 50 = 362.075
    np.testing.assert_allclose(f, [138.1875, 362.075], rtol=1e-13)


def test_registry_matches_config_kinds_and_dispatches():
    assert {k for k in FITNESS if ":" not in k} == set(config.FITNESS_KINDS)  # the rest: user ones
    stats = make_stats(TWO_TEAMS)
    for kind, fn in FITNESS.items():
        np.testing.assert_array_equal(fitness(kind, stats, 4), fn(stats, 4))
    with pytest.raises(ValueError, match="unknown fitness kind"):
        fitness("speed", stats, 4)


def test_episode_count_must_be_whole_teams():
    with pytest.raises(ValueError, match="whole number of teams"):
        fitness_individual(make_stats(TWO_TEAMS), tests=3)


def test_team_summary_by_hand():
    s = team_summary(make_stats(TWO_TEAMS, end_m=END_M), tests=4)
    np.testing.assert_allclose(s["success_pct"], [50.0, 50.0])
    np.testing.assert_allclose(s["hit_pct"], [50.0, 50.0])
    np.testing.assert_allclose(s["approach_pct"], [75.0, 100.0])
    np.testing.assert_allclose(s["tagged_pct"], [75.0, 100.0])
    # closest-tag distance over tests with a tag: team 0 (1.5 + 10 + 2)/3 = 4.5, min 1.5
    # team 1 (0.5 + 2.2 + 56 + 3)/4 = 15.425, min 0.5
    np.testing.assert_allclose(s["tag_distance_mean_m"], [4.5, 15.425], rtol=1e-13)
    np.testing.assert_allclose(s["tag_distance_min_m"], [1.5, 0.5])
    np.testing.assert_allclose(s["alpha_mean_m"], [253.375, 15.425], rtol=1e-13)
    np.testing.assert_allclose(s["energy_left_mean"], [2375.0, 2275.0])
    np.testing.assert_allclose(s["flying_mean"], [1.0, 1.25])
    np.testing.assert_allclose(s["closing_mean_m"], [112.5, 0.0])
    np.testing.assert_allclose(s["steps_mean"], [25.0, 65.0])  # steps 10..40 and 50..80
    # team 0's 16 flights: t0 tag F F F / t1 edge tag tag building / t2 energy coll coll lost /
    # t3 F coll coll tag -> flying 4, tag 4, edge 1, building 1, collision 4, energy 1, lost 1
    expected0 = {"flying": 4, "tag": 4, "edge": 1, "building": 1, "collision": 4, "energy": 1, "lost": 1}
    for name in END_REASON_NAMES:
        assert s[f"end_{name}_pct"][0] == pytest.approx(100.0 * expected0[name] / 16)
    assert sum(s[f"end_{name}_pct"][1] for name in END_REASON_NAMES) == pytest.approx(100.0)


def test_team_summary_nan_when_no_test_tagged():
    stats = make_stats([(UNTAGGED, [dead(EDGE)] * 4)] * 2)
    s = team_summary(stats, tests=2)
    assert np.isnan(s["tag_distance_mean_m"][0]) and np.isnan(s["tag_distance_min_m"][0])
    assert s["alpha_mean_m"][0] == DIAG and s["success_pct"][0] == 0.0


def test_vectorized_over_many_episodes_matches_per_team_slices():
    """Fitness of a big batch equals the fitness of each team evaluated alone (no cross-talk)."""
    rng = np.random.default_rng(7)
    teams, tests, n = 300, 4, 4
    e = teams * tests
    reason = rng.integers(0, LOST + 1, size=(e, n)).astype(np.int8)
    tag_d = np.where(reason == TAG, rng.uniform(0.0, 100.0, size=(e, n)), np.nan)
    stats = EpisodeStats(
        end_reason=reason,
        end_step=rng.integers(1, 2337, size=(e, n)),
        end_pos_m=rng.uniform(0, 700, size=(e, n, 2)),
        energy_left=rng.uniform(0, 5000, size=(e, n)),
        tag_distance_m=tag_d,
        start_distance_m=rng.uniform(0, 1000, size=(e, n)),
        end_distance_m=rng.uniform(0, 1000, size=(e, n)),
        target_state=rng.integers(0, 3, size=e),
        target_pos_m=rng.uniform(0, 700, size=(e, 2)),
        steps=rng.integers(1, 2337, size=e),
        diagonal_m=DIAG,
    )
    # As in the world: a captured episode ends in the step of its capturing hit.
    capture = rng.integers(0, n, size=e)
    stats.end_step[stats.target_state == CAPTURED, :] = 0
    for i in np.flatnonzero(stats.target_state == CAPTURED):
        stats.end_reason[i, capture[i]] = TAG
        stats.tag_distance_m[i, capture[i]] = 1.0
        stats.end_step[i, capture[i]] = stats.steps[i]
    for fn in FITNESS.values():
        whole = fn(stats, tests)
        for t in (0, 137, teams - 1):
            alone = fn(stats.take(np.arange(t * tests, (t + 1) * tests)), tests)
            assert alone[0] == whole[t]
    halves = EpisodeStats.concat([stats.take(np.arange(0, 600)), stats.take(np.arange(600, e))])
    np.testing.assert_array_equal(fitness_individual(halves, tests), fitness_individual(stats, tests))


def test_stats_refuse_bad_shapes_and_inconsistent_tags():
    good = make_stats(TWO_TEAMS)
    fields = {k: getattr(good, k) for k in good.__dataclass_fields__}
    with pytest.raises(ValueError, match="energy_left"):
        EpisodeStats(**{**fields, "energy_left": fields["energy_left"][:, :3]})
    with pytest.raises(ValueError, match="tag_distance_m"):
        EpisodeStats(**{**fields, "tag_distance_m": np.full_like(fields["tag_distance_m"], np.nan)})
    with pytest.raises(ValueError, match="diagonal_m"):
        EpisodeStats(**{**fields, "diagonal_m": 0.0})


def test_distance_readings_of_table1_by_hand() -> None:
    """The report's readings of Table I's distance columns, worked out by hand."""
    from evolve.study.measures import DISTANCE_READINGS, distance_readings

    stats = make_stats(
        [
            (CAPTURED, [tag(1.5, 3000.0), F, F, F]),  # closest 1.5; tags: 1.5
            (
                UNTAGGED,
                [dead(EDGE), tag(40.0, 2000.0), tag(10.0, 2500.0), dead(BUILDING)],
            ),  # closest 10; 40, 10
            (UNTAGGED, [dead(ENERGY), dead(COLLISION), dead(COLLISION), dead(LOST)]),  # no tag: alpha = DIAG
            (UNTAGGED, [tag(30.0, 100.0), F, F, F]),
        ],  # closest 30
        end_m=[
            [1.5, 100.0, 200.0, 300.0],
            [50.0, 40.0, 10.0, 70.0],
            [400.0, 500.0, 600.0, 700.0],
            [30.0, 10.0, 10.0, 10.0],
        ],
    )
    r = distance_readings(stats, tests=2)  # blocks: episodes (0, 1) and (2, 3)
    assert list(r) == [k for readings in DISTANCE_READINGS.values() for k, _ in readings]
    assert r["closest_tag_tagged_tests_m"] == pytest.approx((1.5 + 10.0 + 30.0) / 3)
    assert r["alpha_all_tests_m"] == pytest.approx((1.5 + 10.0 + DIAG + 30.0) / 4)
    assert r["every_tag_m"] == pytest.approx((1.5 + 40.0 + 10.0 + 30.0) / 4)
    assert r["end_every_mav_m"] == pytest.approx((601.5 + 170.0 + 2200.0 + 60.0) / 16)
    assert r["closest_tag_min_m"] == 1.5
    assert r["team_min_closest_tag_m"] == pytest.approx((1.5 + 30.0) / 2)
    none = distance_readings(make_stats([(UNTAGGED, [dead(EDGE), F, F, F])]), tests=1)
    assert none["closest_tag_tagged_tests_m"] is None and none["every_tag_m"] is None
    assert none["closest_tag_min_m"] is None and none["team_min_closest_tag_m"] is None
    assert none["alpha_all_tests_m"] == DIAG


def test_two_hits_pct_by_hand() -> None:
    from evolve.study.measures import two_hits_pct

    stats = make_stats(
        [
            (CAPTURED, [tag(1.5, 1.0), tag(2.2, 1.0), F, F]),  # two counted tags (2.2 m counts)
            (TAGGED, [tag(1.0, 1.0), tag(2.3, 1.0), F, F]),  # one: 2.3 m misses
            (UNTAGGED, [tag(0.5, 1.0), tag(0.7, 1.0), tag(0.9, 1.0), F]),  # three, too far apart
            (UNTAGGED, [F, F, F, F]),
        ]
    )
    assert two_hits_pct(stats) == 50.0
