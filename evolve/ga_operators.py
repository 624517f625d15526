"""The genetic operators of ``evolve.optimizers``' GAs, as small pure functions (after evosax): the
genome layout (``neuron_slices``: each neuron's slice of the neuron-major genome, docs/MODEL.md
"Network"), fitness as ranked (NaN -> -inf, +inf refused), ranking, uniform initial genomes,
gene and neuron mutation, neuron-wise crossover and sigma-scaled roulette selection. Those that
draw take their generator explicitly; none keeps state.
"""

from __future__ import annotations

import numpy as np


# ----------------------------------------------------------------------------------------------
# Genome layout
# ----------------------------------------------------------------------------------------------
def neuron_slices_for(n_in: int, n_hidden: int, n_out: int = 2) -> np.ndarray:
    """(start, stop) of each non-input neuron's genes in a neuron-major genome, shape (K, 2) int64.

    K = n_hidden + n_out. Hidden neuron j owns [bias_j, w_j1 .. w_j n_in] (n_in + 1 genes), then
    output k owns [bias_k, v_k1 .. v_k n_hidden] (n_hidden + 1 genes): 7-15-2 gives 15 slices of 8
    then 2 of 16 (152 genes), 9-18-2 gives 18 of 10 then 2 of 19 (218 genes).
    """
    if n_in < 1 or n_hidden < 1 or n_out < 1:
        raise ValueError(f"layer sizes must be >= 1, got {n_in}-{n_hidden}-{n_out}")
    lengths = np.array([n_in + 1] * n_hidden + [n_hidden + 1] * n_out, dtype=np.int64)
    stops = np.cumsum(lengths)
    return np.stack([stops - lengths, stops], axis=1)


def validate_neuron_slices(neuron_slices: np.ndarray, genome_length: int) -> np.ndarray:
    """Return `neuron_slices` as (K, 2) int64 after checking it tiles [0, genome_length) in order."""
    s = np.asarray(neuron_slices)
    if s.ndim != 2 or s.shape[1] != 2 or s.shape[0] < 1:
        raise ValueError(f"neuron_slices must have shape (K, 2) with K >= 1, got {s.shape}")
    if not np.issubdtype(s.dtype, np.integer):
        raise ValueError(f"neuron_slices must be integers, got dtype {s.dtype}")
    s = s.astype(np.int64)
    if s[0, 0] != 0 or s[-1, 1] != genome_length:
        raise ValueError(f"neuron_slices must cover [0, {genome_length}), got [{s[0, 0]}, {s[-1, 1]})")
    if np.any(s[:, 1] <= s[:, 0]) or np.any(s[1:, 0] != s[:-1, 1]):
        raise ValueError("neuron_slices must be non-empty, in order and contiguous")
    return s


def _gene_to_neuron(neuron_slices: np.ndarray) -> np.ndarray:
    """Neuron index of every gene, shape (G,): lets neuron-level masks expand to genes without loops."""
    return np.repeat(np.arange(len(neuron_slices)), neuron_slices[:, 1] - neuron_slices[:, 0])


# ----------------------------------------------------------------------------------------------
# Operators: small pure functions; the ones that draw take the generator explicitly.
# ----------------------------------------------------------------------------------------------
def sanitize_fitness(fitness: np.ndarray, pop_size: int) -> tuple[np.ndarray, int]:
    """Fitness as ranked, shape (pop_size,) float64, with NaN -> -inf; and the number of NaNs."""
    f = np.array(fitness, dtype=np.float64)  # a copy: the caller's array is never modified
    if f.shape != (pop_size,):
        raise ValueError(f"fitness must have shape ({pop_size},), got {f.shape}")
    if np.any(f == np.inf):
        raise ValueError("fitness contains +inf; fitness must be finite, -inf or NaN")
    nan = np.isnan(f)
    f[nan] = -np.inf
    return f, int(nan.sum())


def rank_order(fitness: np.ndarray) -> np.ndarray:
    """Indices from best to worst, shape (pop,); ties go to the lower index (stable sort)."""
    return np.argsort(-fitness, kind="stable")


def uniform_genomes(rng: np.random.Generator, n: int, genome_length: int, init_range: float) -> np.ndarray:
    """n fresh genomes, genes i.i.d. U[-init_range, init_range), shape (n, G) float64."""
    return rng.uniform(-init_range, init_range, size=(n, genome_length))


def gene_mutation(
    rng: np.random.Generator, genomes: np.ndarray, p_mutation: float, mutation_range: float
) -> np.ndarray:
    """Each gene independently, with probability p_mutation, shifted by U[-range, +range).

    genomes: (n, G). Returns a new (n, G) array; genes left alone are bit-identical (np.where,
    not `+ 0.0`, which would turn -0.0 into +0.0).
    """
    hit = rng.random(genomes.shape) < p_mutation
    shift = rng.uniform(-mutation_range, mutation_range, size=genomes.shape)
    return np.where(hit, genomes + shift, genomes)


def neuron_crossover(
    rng: np.random.Generator, parents_a: np.ndarray, parents_b: np.ndarray, neuron_slices: np.ndarray
) -> np.ndarray:
    """One child per pair: each neuron's slice (bias + incoming weights) from a or b, chosen 50/50.

    parents_a, parents_b: (n, G); neuron_slices: (K, 2). Returns (n, G): every slice of child i
    equals that slice of parents_a[i] or of parents_b[i].
    """
    from_a = rng.random((parents_a.shape[0], len(neuron_slices))) < 0.5
    return np.where(from_a[:, _gene_to_neuron(neuron_slices)], parents_a, parents_b)


def neuron_mutation(
    rng: np.random.Generator,
    genomes: np.ndarray,
    neuron_slices: np.ndarray,
    n_neurons: int,
    mutation_range: float,
) -> np.ndarray:
    """In each genome, n_neurons distinct random neurons get every gene shifted by U[-range, +range).

    genomes: (n, G); neuron_slices: (K, 2), n_neurons <= K. Returns a new (n, G) array; the other
    neurons' genes are bit-identical.
    """
    n, k = genomes.shape[0], len(neuron_slices)
    if not 0 <= n_neurons <= k:
        raise ValueError(f"n_neurons must be in [0, {k}], got {n_neurons}")
    # The first n_neurons of a random permutation per row: a uniform subset of distinct neurons.
    chosen = np.argsort(rng.random((n, k)), axis=1)[:, :n_neurons]
    neuron_hit = np.zeros((n, k), dtype=bool)
    np.put_along_axis(neuron_hit, chosen, True, axis=1)
    shift = rng.uniform(-mutation_range, mutation_range, size=genomes.shape)
    return np.where(neuron_hit[:, _gene_to_neuron(neuron_slices)], genomes + shift, genomes)


def roulette_expected_values(
    fitness: np.ndarray, sigma_scaling: bool = False, sigma_floor: float = 0.1
) -> np.ndarray:
    """Expected number of offspring of each individual per pop_size roulette spins, shape (pop,).

    fitness: (pop,) float64, no NaN (see `sanitize_fitness`); -inf allowed.
    Unscaled: ev = f / mean(f), the paper's rule. If any finite fitness is negative, f is first
    shifted by its minimum (f - min f), so the worst gets 0; non-negative fitness is used as is.
    Sigma scaling: ev = max(1 + (f - mean) / (2 sigma), sigma_floor), sigma the population std
    (ddof 0); sigma == 0 gives every finite individual ev = 1.
    The minimum, and sigma scaling's mean and sigma, are taken over finite fitness; a -inf
    individual gets the lowest value the scheme can give (0 unscaled, sigma_floor scaled). If every weight is 0 (all equal
    fitness at 0 after the shift, or all -inf) every individual gets ev = 1.
    """
    finite = np.isfinite(fitness)
    ev = np.zeros(fitness.shape, dtype=np.float64)
    if finite.any():
        f = fitness[finite]
        if sigma_scaling:
            sigma = f.std()
            if sigma > 0.0:
                ev[finite] = np.maximum(1.0 + (f - f.mean()) / (2.0 * sigma), sigma_floor)
            else:
                ev[finite] = 1.0
            ev[~finite] = sigma_floor
        else:
            ev[finite] = f - min(f.min(), 0.0)
            mean = ev.mean()  # over everyone, -inf at weight 0, so that ev sums to pop
            if mean > 0.0:
                ev /= mean
    if not np.any(ev > 0.0):
        ev[:] = 1.0
    return ev


def roulette_select(rng: np.random.Generator, weights: np.ndarray, size: int | tuple[int, ...]) -> np.ndarray:
    """Independent roulette spins: index i with probability weights[i] / sum(weights).

    weights: (pop,) non-negative with a positive sum. Returns int64 indices of shape `size`.
    A zero-weight individual is never drawn: the cdf is normalised so its last entry is exactly
    1.0, every u < 1, and searchsorted(side="right") skips flat steps of the cdf.
    """
    cdf = np.cumsum(weights, dtype=np.float64)
    cdf /= cdf[-1]
    return np.searchsorted(cdf, rng.random(size), side="right").astype(np.int64)
