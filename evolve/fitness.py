"""The paper's fitness formulas (1), (2) and (3), and the per-team summary that history.csv records.

Fitness is higher-is-better, everywhere in this project.

Every function reads an ``EpisodeStats`` (``evolve/stats.py``) of E = T * tests episodes ordered
team-major (episode ``e = team * tests + test``) and returns float64 arrays over episodes [E] or
teams [T]; all of it is vectorized over episodes and MAVs.

Per-episode measures (``docs/MODEL.md``, "Episode statistics"):
  captured   the target's final state is CAPTURED
  hit        some MAV tagged within TAG_RADIUS_M (2.2 m; ``<=``)
  approached some MAV tagged within APPROACH_RADIUS_M (56 m; ``<=``)
  alpha      the smallest tag distance, m; the map diagonal when no MAV tagged
  beta       with ``[fitness] beta_of = "capturer"`` (the default of fitness (2), the paper's words
             "the energy retained by the MAV that had eventually neutralized the target"): energy
             left of the MAV whose tag captured the target; 0.0 in a test without a capture.
             With ``beta_of = "closest_tag"`` (the default of (1) and (3), and the reading of (2)
             before the paper's text was quoted, kept as the '-beta-closest' variants):
             energy left of the MAV that tagged closest; when no MAV tagged, 0.0 (default,
             ``[fitness] beta_without_tag = "zero"``) or the team's mean energy left at the
             end of its flights (``"team_energy"``, an alternative reading kept to study B and C:
             see results/short/REPRODUCTION.md); with ``[fitness] beta_approached_only = true``
             a closest tag farther than APPROACH_RADIUS_M counts for beta as no tag (another
             reading kept to study B and C: the paper's beta may be meant for tags that approached)
  phi        MAVs whose flight had not ended (end_reason FLYING) when the episode ended
  v          mean over the team's MAVs of (start distance - end distance), m

The capturing MAV: the episode ends in the step of the capture (docs/MODEL.md, phase 7), so the
capturing tag is one of the hits (tags within TAG_RADIUS_M) of the episode's last step. Every MAV
that tagged in that step flew the same number of steps and so has the same energy left (energy
falls by ENERGY_PER_STEP a step from ENERGY_START, the same for every MAV), so beta does not depend
on which of them the world counted as the capturing one; the first tagger of a capture made in two
steps tagged earlier and has more energy left, and it is not the one beta reads.

Choices where the paper is silent (listed in docs/model-choices.md):
  * No MAV tagged: alpha = map diagonal (the worst possible distance), beta = 0.0; such tests
    stay in the averages, so a team that never tags is penalized, not skipped.
  * Two MAVs tied for the closest tag: beta is the energy of the lower MAV id.
  * Fitness (2)'s beta ("the average amount of energy retained by the MAV that had eventually
    neutralized the target") is averaged over all the team's tests, a test without a capture
    adding 0, not over the captured tests only: averaged over captures only, one fast capture
    would outscore the same capture plus five slower ones, so capturing more could lower the
    fitness; over all tests beta rewards both capturing and capturing early.
  * "Average" in alpha and beta is the mean over the team's tests; sigma and phi are sums over
    the tests (phi is "summed, at most 12 over 4 tests"). The paper's (1) averages beta, and (2)
    and (3) say "as in (1)", so beta is the mean over tests in all three; alpha and v are means
    over tests in (3) too.
  * (2)'s gamma, eta and lambda count tests independently: a captured test is also hit and
    approached and scores all three terms (this is what lets Table II's best reach 1285.8).
  * v counts every MAV of the team, dead or flying, each with its own end position.
"""

import functools
from collections.abc import Callable

import numpy as np

from evolve.config import BETA_OF, BETA_WITHOUT_TAG, DEFAULT_BETA_OF
from evolve.stats import EpisodeStats
from maps.plugins import PluginError, import_user_module
from sitl.params import APPROACH_RADIUS_M, CAPTURED, END_REASON_NAMES, FLYING, TAG, TAG_RADIUS_M

OMEGA = 50.0  # the weight omega of formula (2)
PHI_WEIGHT = 10.0  # the weight of phi (MAVs flying at the end) in formulas (1), (2) and (3)
BETA_DIVISOR = 50.0  # beta/50 in formulas (1) and (2); (3) takes beta/10

FitnessFn = Callable[[EpisodeStats, int], np.ndarray]


def capturer_energy(stats: EpisodeStats) -> np.ndarray:
    """[E] energy left of the MAV whose tag captured the target; 0.0 where the target was not
    captured (module docstring: the capturing tag is a hit of the episode's last step)."""
    captured = stats.target_state == CAPTURED
    last_hit = (
        (stats.end_reason == TAG)
        & (stats.end_step == stats.steps[:, None])
        & (np.nan_to_num(stats.tag_distance_m, nan=np.inf) <= TAG_RADIUS_M)
    )
    if np.any(captured & ~last_hit.any(axis=1)):
        raise ValueError("EpisodeStats: a captured episode without a hit in its last step")
    first = np.argmax(last_hit, axis=1)  # the lowest MAV id among them (their energies are equal)
    energy = np.take_along_axis(stats.energy_left, first[:, None], axis=1)[:, 0]
    return np.where(captured, energy, 0.0)


def episode_measures(
    stats: EpisodeStats,
    beta_without_tag: str = "zero",
    beta_approached_only: bool = False,
    beta_of: str = "closest_tag",
) -> dict[str, np.ndarray]:
    """The per-episode measures of the module docstring, each an [E] array:
    captured/hit/approached/tagged (bool), alpha (m), beta (energy units), phi (int64), v (m).
    ``beta_of``: "closest_tag" (with ``beta_without_tag`` and ``beta_approached_only``) or
    "capturer" (which takes neither)."""
    if beta_of not in BETA_OF:
        raise ValueError(f"beta_of must be one of {BETA_OF}, got {beta_of!r}")
    if beta_of == "capturer" and (beta_without_tag != "zero" or beta_approached_only):
        raise ValueError(
            "beta_without_tag and beta_approached_only read the closest tagger's beta; "
            "they need beta_of='closest_tag'"
        )
    tag_d = stats.tag_distance_m  # [E, N], NaN where the MAV did not tag
    did_tag = np.isfinite(tag_d)
    tag_d_or_inf = np.where(did_tag, tag_d, np.inf)
    tagged = did_tag.any(axis=1)
    closest = np.argmin(tag_d_or_inf, axis=1)  # lowest MAV id among ties; 0 when none tagged
    alpha = np.where(tagged, np.min(tag_d_or_inf, axis=1), stats.diagonal_m)
    beta_closest = np.take_along_axis(stats.energy_left, closest[:, None], axis=1)[:, 0]
    if beta_without_tag == "zero":
        beta_none = np.zeros(tagged.shape)
    elif beta_without_tag == "team_energy":
        beta_none = stats.energy_left.mean(axis=1)
    else:
        raise ValueError(f"beta_without_tag must be one of {BETA_WITHOUT_TAG}, got {beta_without_tag!r}")
    beta_tagged = tagged & (alpha <= APPROACH_RADIUS_M) if beta_approached_only else tagged
    beta = capturer_energy(stats) if beta_of == "capturer" else np.where(beta_tagged, beta_closest, beta_none)
    return {
        "captured": stats.target_state == CAPTURED,
        "hit": np.any(tag_d_or_inf <= TAG_RADIUS_M, axis=1),
        "approached": np.any(tag_d_or_inf <= APPROACH_RADIUS_M, axis=1),
        "tagged": tagged,
        "alpha": alpha.astype(np.float64),
        "beta": beta.astype(np.float64),
        "phi": np.count_nonzero(stats.end_reason == FLYING, axis=1).astype(np.int64),
        "v": np.mean(stats.start_distance_m - stats.end_distance_m, axis=1),
    }


def _per_team(values: np.ndarray, tests: int) -> np.ndarray:
    """[E, ...] -> [T, tests, ...], refusing an episode count that is not a whole number of teams."""
    tests = int(tests)
    if tests < 1 or values.shape[0] % tests != 0:
        raise ValueError(f"{values.shape[0]} episodes are not a whole number of teams of {tests} tests")
    return values.reshape(values.shape[0] // tests, tests, *values.shape[1:])


def _team_terms(
    stats: EpisodeStats,
    tests: int,
    beta_without_tag: str,
    beta_approached_only: bool = False,
    beta_of: str = "closest_tag",
) -> dict[str, np.ndarray]:
    """Each episode measure as a [T, tests] float64 array."""
    return {
        k: _per_team(v.astype(np.float64), tests)
        for k, v in episode_measures(stats, beta_without_tag, beta_approached_only, beta_of).items()
    }


def fitness_individual(
    stats: EpisodeStats,
    tests: int,
    *,
    beta_without_tag: str = "zero",
    beta_approached_only: bool = False,
    beta_of: str = DEFAULT_BETA_OF["individual"],
) -> np.ndarray:
    """Formula (1), per team [T]: f = -mean(alpha) + mean(beta)/50 + 50*sigma + 10*phi,
    sigma = tests that captured the target, phi = flying MAVs summed over the tests."""
    m = _team_terms(stats, tests, beta_without_tag, beta_approached_only, beta_of)
    return (
        -m["alpha"].mean(axis=1)
        + m["beta"].mean(axis=1) / BETA_DIVISOR
        + 50.0 * m["captured"].sum(axis=1)
        + PHI_WEIGHT * m["phi"].sum(axis=1)
    )


def fitness_cooperative(
    stats: EpisodeStats,
    tests: int,
    *,
    beta_without_tag: str = "zero",
    beta_approached_only: bool = False,
    beta_of: str = DEFAULT_BETA_OF["cooperative"],
) -> np.ndarray:
    """Formula (2), per team [T]: f = gamma*w/4 + eta*w/2 + lambda*w + 10*phi + mean(beta)/50, w = 50;
    gamma, eta, lambda = tests with the target approached, hit, captured; phi summed over tests;
    beta (by default the capturing MAV's energy, 0 in a test without a capture) averaged over
    all the tests."""
    m = _team_terms(stats, tests, beta_without_tag, beta_approached_only, beta_of)
    return (
        m["approached"].sum(axis=1) * (OMEGA / 4.0)
        + m["hit"].sum(axis=1) * (OMEGA / 2.0)
        + m["captured"].sum(axis=1) * OMEGA
        + PHI_WEIGHT * m["phi"].sum(axis=1)
        + m["beta"].mean(axis=1) / BETA_DIVISOR
    )


def fitness_generalization(
    stats: EpisodeStats,
    tests: int,
    *,
    beta_without_tag: str = "zero",
    beta_approached_only: bool = False,
    beta_of: str = DEFAULT_BETA_OF["generalization"],
) -> np.ndarray:
    """Formula (3), per team [T]: f = mean(v)/8 - mean(alpha) + mean(beta)/10 + 50*sigma + 10*phi;
    v, alpha, beta averaged over tests, sigma (captures) and phi (flying MAVs) summed."""
    m = _team_terms(stats, tests, beta_without_tag, beta_approached_only, beta_of)
    return (
        m["v"].mean(axis=1) / 8.0
        - m["alpha"].mean(axis=1)
        + m["beta"].mean(axis=1) / 10.0
        + 50.0 * m["captured"].sum(axis=1)
        + PHI_WEIGHT * m["phi"].sum(axis=1)
    )


# The registry: the paper's three formulas by their names, and every user fitness by
# ``module:function`` (``register_fitness``). ``[fitness] kind`` of an experiment names one.
FITNESS: dict[str, FitnessFn] = {
    "individual": fitness_individual,
    "cooperative": fitness_cooperative,
    "generalization": fitness_generalization,
}


def register_fitness(fn: FitnessFn) -> FitnessFn:
    """Decorator: make ``fn`` a fitness function that an experiment selects with
    ``[fitness] kind = "module:function"`` (its ``__module__`` and ``__qualname__``), from a module
    of the user's own, with no edit here. ``fn(stats, tests)`` gets the ``EpisodeStats`` of T teams
    × ``tests`` episodes, team-major, and returns T float64 scores, higher is better (NaN counts as
    the worst; ``episode_measures`` gives the paper's per-episode measures to build on)."""
    name = f"{fn.__module__}:{fn.__qualname__}"
    if name in FITNESS and FITNESS[name] is not fn:
        raise ValueError(f"fitness {name!r} is registered already")
    FITNESS[name] = fn
    return fn


def fitness_function(kind: str) -> FitnessFn:
    """The registered fitness ``kind``: one of the paper's, or ``module:function`` (its module is
    imported here so that it registers itself)."""
    if kind not in FITNESS and ":" in kind:
        import_user_module(kind, f"fitness {kind!r}")
    if kind not in FITNESS:
        known = ", ".join(k for k in FITNESS if ":" not in k)
        raise PluginError(
            f"unknown fitness kind {kind!r} (the paper's: {known}; or module:function registered with "
            "evolve.fitness.register_fitness)"
        )
    return _checked(kind, FITNESS[kind]) if ":" in kind else FITNESS[kind]


def _checked(kind: str, fn: FitnessFn) -> FitnessFn:
    """A user fitness whose result is checked: one float per team."""

    @functools.wraps(fn)
    def checked(stats: EpisodeStats, tests: int) -> np.ndarray:
        out = np.asarray(fn(stats, tests), dtype=np.float64)
        teams = stats.steps.shape[0] // int(tests)
        if out.shape != (teams,):
            raise ValueError(
                f"fitness {kind!r} returned shape {out.shape}; expected ({teams},), one per team"
            )
        return out

    return checked


def fitness_for(
    kind: str, beta_without_tag: str = "zero", beta_approached_only: bool = False, beta_of: str | None = None
) -> FitnessFn:
    """The fitness function of an experiment's ``[fitness]`` section (``beta_of`` None: the
    kind's default, ``evolve.config.DEFAULT_BETA_OF``). The beta readings are parameters of the
    paper's formulas only; a user fitness takes none."""
    fn = fitness_function(kind)
    if kind not in DEFAULT_BETA_OF:
        if beta_without_tag != "zero" or beta_approached_only or beta_of not in (None, "closest_tag"):
            raise ValueError(f"fitness {kind!r}: the beta readings apply to the paper's formulas only")
        return fn
    beta_of = DEFAULT_BETA_OF[kind] if beta_of is None else beta_of
    if beta_without_tag == "zero" and not beta_approached_only and beta_of == DEFAULT_BETA_OF[kind]:
        return fn
    if beta_without_tag not in BETA_WITHOUT_TAG:
        raise ValueError(f"beta_without_tag must be one of {BETA_WITHOUT_TAG}, got {beta_without_tag!r}")
    if beta_of not in BETA_OF:
        raise ValueError(f"beta_of must be one of {BETA_OF}, got {beta_of!r}")
    return functools.partial(
        fn,
        beta_without_tag=beta_without_tag,
        beta_approached_only=bool(beta_approached_only),
        beta_of=beta_of,
    )


def fitness(kind: str, stats: EpisodeStats, tests: int) -> np.ndarray:
    """``FITNESS[kind](stats, tests)``, with a clear error for an unknown kind."""
    return fitness_for(kind)(stats, tests)


def team_summary(stats: EpisodeStats, tests: int) -> dict[str, np.ndarray]:
    """Per-team statistics over its tests, each a float64 [T] array (history.csv columns):

    success_pct, hit_pct, approach_pct, tagged_pct   % of tests captured / hit / approached / with a tag
    tag_distance_mean_m, tag_distance_min_m          closest-tag distance (alpha), mean and min over
                                                     the tests in which some MAV tagged; NaN if none did
    alpha_mean_m                                     mean alpha as fitness sees it (diagonal if no tag)
    energy_left_mean                                 mean beta (energy of the closest tagger; 0 if none)
    flying_mean                                      mean phi per test
    closing_mean_m                                   mean v per test
    steps_mean                                       mean episode length, steps
    end_<reason>_pct                                 % of the team's MAV flights that ended by each
                                                     reason of sitl.params (flying, tag, edge, ...)
    """
    m = _team_terms(stats, tests, "zero")  # the summary keeps the default beta (0 without a tag)
    tagged = m["tagged"] > 0.5
    n_tagged = tagged.sum(axis=1)
    some = n_tagged > 0
    alpha_sum = np.where(tagged, m["alpha"], 0.0).sum(axis=1)
    alpha_min = np.where(tagged, m["alpha"], np.inf).min(axis=1)
    out = {
        "success_pct": 100.0 * m["captured"].mean(axis=1),
        "hit_pct": 100.0 * m["hit"].mean(axis=1),
        "approach_pct": 100.0 * m["approached"].mean(axis=1),
        "tagged_pct": 100.0 * m["tagged"].mean(axis=1),
        "tag_distance_mean_m": np.where(some, alpha_sum / np.maximum(n_tagged, 1), np.nan),
        "tag_distance_min_m": np.where(some, alpha_min, np.nan),
        "alpha_mean_m": m["alpha"].mean(axis=1),
        "energy_left_mean": m["beta"].mean(axis=1),
        "flying_mean": m["phi"].mean(axis=1),
        "closing_mean_m": m["v"].mean(axis=1),
        "steps_mean": _per_team(stats.steps.astype(np.float64), tests).mean(axis=1),
    }
    reasons = _per_team(stats.end_reason, tests)  # [T, tests, N]
    for code, name in enumerate(END_REASON_NAMES):
        out[f"end_{name}_pct"] = 100.0 * (reasons == code).mean(axis=(1, 2))
    return out
