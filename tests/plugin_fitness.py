"""A fitness function defined only in tests/: ``tests.plugin_fitness:closing``, the team's mean
closing distance (start distance to the target minus end distance, m, over its MAVs and tests).
It proves the fitness interface (``evolve.fitness.register_fitness``): an experiment selects it
with ``[fitness] kind = "tests.plugin_fitness:closing"`` and evolves with it, with no edit to
``evolve/``."""

import numpy as np

from evolve.fitness import episode_measures, register_fitness
from evolve.stats import EpisodeStats


@register_fitness
def closing(stats: EpisodeStats, tests: int) -> np.ndarray:
    v = episode_measures(stats)["v"]  # [E] mean closing distance of each episode's MAVs, m
    return v.reshape(-1, int(tests)).mean(axis=1)
