"""An optimizer's checkpointable state: ``OptState`` (arrays and ints only, plus a library
optimizer's pickled object) and its exact round trip to and from arrays (``state_to_dict``,
``state_from_dict``) that checkpoints are saved as; ``OptimizerStateError`` for a state this
optimizer cannot continue.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np


@dataclass(eq=False)
class OptState:
    """Everything an optimizer carries between generations; a complete checkpoint.

    population:   (pop, G) float64, the genomes of `generation` (what ask returns).
    fitness:      (pop,) float64, the last tell's fitness as ranked (NaN -> -inf); it belongs to
                  the population of generation - 1. All -inf before the first tell.
    generation:   number of tells so far.
    best_genome:  (G,) float64, the genome with the highest fitness of any tell; all NaN before
                  a finite fitness has been seen. With noisy fitness this is the best single
                  score, not necessarily the best genome: re-evaluate it before trusting it.
    best_fitness: its fitness; -inf until a finite fitness has been seen.
    nan_count:    NaN fitness values received over all tells.
    library:      "" for the GAs of this module; for an optimizer from a library
                  (``evolve.library_optimizers``) the library and version that wrote
                  ``library_state``, e.g. "cma 4.6.0".
    library_state: (B,) uint8, the library's own optimizer object, pickled after it asked for
                  ``population`` (empty for the GAs). See docs/optimizers.md, "Checkpoints".
    """

    population: np.ndarray
    fitness: np.ndarray
    generation: int
    best_genome: np.ndarray
    best_fitness: float
    nan_count: int
    library: str = ""
    library_state: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.uint8))


_ARRAY_FIELDS = ("population", "fitness", "best_genome")
_SCALAR_FIELDS = {"generation": np.int64, "best_fitness": np.float64, "nan_count": np.int64}
# Written only for a library optimizer, so that the GAs' checkpoints keep their keys and bytes.
_LIBRARY_FIELDS = ("library", "library_state")


class OptimizerStateError(ValueError):
    """A checkpointed state that this optimizer cannot continue (another library or version)."""

    user_facing = True


def state_to_dict(state: OptState) -> dict[str, np.ndarray]:
    """The state as arrays only, for `np.savez(path, **state_to_dict(state))`; copies, not views."""
    d = {name: np.array(getattr(state, name), dtype=np.float64) for name in _ARRAY_FIELDS}
    for name, dtype in _SCALAR_FIELDS.items():
        d[name] = np.array(getattr(state, name), dtype=dtype)
    if state.library:
        d["library"] = np.array(state.library)
        d["library_state"] = np.array(state.library_state, dtype=np.uint8)
    return d


def state_from_dict(d: Mapping[str, np.ndarray]) -> OptState:
    """Inverse of `state_to_dict` (accepts the NpzFile from np.load); bit-exact round trip.

    Refuses missing or unknown keys, naming them, and inconsistent shapes.
    """
    expected = set(_ARRAY_FIELDS) | set(_SCALAR_FIELDS)
    keys = set(d.keys())
    if keys & set(_LIBRARY_FIELDS):
        expected |= set(_LIBRARY_FIELDS)
    if keys != expected:
        raise ValueError(
            f"optimizer state: missing keys {sorted(expected - keys)}, unknown keys {sorted(keys - expected)}"
        )
    population = np.array(d["population"], dtype=np.float64)
    fitness = np.array(d["fitness"], dtype=np.float64)
    best_genome = np.array(d["best_genome"], dtype=np.float64)
    if (
        population.ndim != 2
        or fitness.shape != population.shape[:1]
        or best_genome.shape != population.shape[1:]
    ):
        raise ValueError(
            f"optimizer state: inconsistent shapes population {population.shape}, "
            f"fitness {fitness.shape}, best_genome {best_genome.shape}"
        )
    library = {}
    if "library" in d:
        library = {
            "library": str(d["library"]),
            "library_state": np.array(d["library_state"], dtype=np.uint8).reshape(-1),
        }
    return OptState(
        population=population,
        fitness=fitness,
        generation=int(d["generation"]),
        best_genome=best_genome,
        best_fitness=float(d["best_fitness"]),
        nan_count=int(d["nan_count"]),
        **library,
    )
