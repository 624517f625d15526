"""Behaviour descriptors of teams, for quality-diversity optimizers (``cma_me``).

A descriptor says *how* a team behaves, not how well; a quality-diversity archive keeps the best
team of each kind. Two, both computed from the evaluator's per-episode statistics
(``evolve.stats.EpisodeStats``) and both fractions of the map's diagonal, so in [0, 1] on every
map:

- ``final_distance``: the team's mean distance from the target at the end of an episode (over
  its MAVs and its tests): near 0 for a team that closes in, larger for one that wanders off or
  dies early.
- ``team_spread``: the mean distance between two MAVs of the team at the end of an episode
  (over the MAV pairs and the tests): near 0 for a team that flies as a pack, larger for one
  that spreads out to search.
"""

from __future__ import annotations

import numpy as np

from evolve.stats import EpisodeStats

DESCRIPTORS = ("final_distance", "team_spread")


def team_descriptors(stats: EpisodeStats, tests: int) -> np.ndarray:
    """(T, 2) float64 descriptors (``DESCRIPTORS`` order) of the T = E / tests teams of ``stats``
    (episodes team-major, as the trainer evaluates them), each in [0, 1]."""
    e, n = stats.n_episodes, stats.n_mavs
    if tests < 1 or e % tests:
        raise ValueError(f"{e} episodes are not a whole number of teams of {tests} tests")
    final = stats.end_distance_m.mean(axis=1) / stats.diagonal_m  # (E,)
    pos = stats.end_pos_m  # (E, N, 2)
    if n > 1:
        gaps = np.linalg.norm(pos[:, :, None, :] - pos[:, None, :, :], axis=-1)  # (E, N, N)
        spread = gaps.sum(axis=(1, 2)) / (n * (n - 1)) / stats.diagonal_m
    else:
        spread = np.zeros(e)
    out = np.stack([final, spread], axis=1).reshape(e // tests, tests, 2).mean(axis=1)
    return np.clip(out, 0.0, 1.0)
