"""Genetic algorithms with an ask/tell interface (after evosax): the paper's baseline and experiment C.

This module owns the optimizers that evolve network genomes: the `Optimizer` base class (its
bookkeeping), `PaperGA` (the paper's baseline GA), `VariantC` (experiment C's roulette,
neuron-wise crossover and immigrants) and their hyper-parameters (frozen dataclasses). Their
checkpointable state (`OptState`) is ``evolve.opt_state``'s, the small pure operator functions
they are built from ``evolve.ga_operators``'. It knows nothing of the world, the network or the
fitness formulas: a genome is a float64 vector of length G laid out neuron-major
(docs/MODEL.md, "Network"), and the layout reaches the optimizer only as `neuron_slices`.

**Fitness is higher-is-better** throughout. A NaN fitness counts as the worst possible score
(-inf) and is counted in `OptState.nan_count`; +inf is refused with a ValueError (it is a bug in
a fitness function, not a score).

Loop::

    opt = PaperGA(PaperGAParams(), genome_length, neuron_slices, run_seed)
    state = opt.init()
    while ...:
        genomes = opt.ask(state)                  # (pop, G) float64, the population of state.generation
        state = opt.tell(state, fitness(genomes))  # (pop,) -> population of generation + 1

Randomness: no generator is passed in or kept. Every draw is made by
`np.random.default_rng([run_seed, generation, stream])` with one stream per operator (the
STREAM_* constants): the initial population uses (run_seed, 0, STREAM_INIT), and `tell` at
generation g uses (run_seed, g, STREAM_SELECT / STREAM_CROSSOVER / STREAM_MUTATE /
STREAM_IMMIGRANTS). So `OptState` (arrays and ints only) is a complete checkpoint: a run
resumed from `state_from_dict(state_to_dict(s))` continues bit for bit without saving generator
state, and no generator feeds two operators.

Optimizers from libraries (CMA-ES, OpenAI-ES, CMA-ME: ``evolve.library_optimizers``) subclass
`Optimizer` too; their `OptState` also carries the library's own object, pickled
(``library_state``), and which library version wrote it (``library``). A quality-diversity
optimizer (``descriptor_count`` > 0) takes behaviour descriptors in `tell` as well.
"""

from __future__ import annotations

import abc
from dataclasses import dataclass
from typing import ClassVar, Protocol

import numpy as np

from evolve.ga_operators import (
    gene_mutation,
    neuron_crossover,
    neuron_mutation,
    rank_order,
    roulette_expected_values,
    roulette_select,
    sanitize_fitness,
    uniform_genomes,
    validate_neuron_slices,
)
from evolve.opt_state import OptimizerStateError, OptState

# Random streams: the third word of every seed, one per operator (see the module docstring).
STREAM_INIT = 0
STREAM_SELECT = 1
STREAM_CROSSOVER = 2
STREAM_MUTATE = 3
STREAM_IMMIGRANTS = 4


class _Params(Protocol):
    """What the base class reads from any algorithm's params."""

    @property
    def pop_size(self) -> int: ...

    @property
    def init_range(self) -> float: ...


class Optimizer(abc.ABC):
    """Bookkeeping shared by every algorithm; subclasses write `_next_population` only.

    Construct with (params, genome_length, neuron_slices, run_seed); run_seed is a non-negative
    int. `ask` and `tell` are pure: neither modifies the state it is given.

    descriptor_count: how many behaviour descriptors per genome `tell` needs (a quality-diversity
    method: `tell(state, fitness, descriptors)` with descriptors (pop, descriptor_count)); 0 for
    the others, which ignore them.
    """

    params_class: ClassVar[type]
    params: _Params
    descriptor_count: ClassVar[int] = 0

    def __init__(self, params: _Params, genome_length: int, neuron_slices: np.ndarray, run_seed: int) -> None:
        if not isinstance(params, self.params_class):
            raise TypeError(
                f"{type(self).__name__} needs {self.params_class.__name__}, got {type(params).__name__}"
            )
        if genome_length < 1:
            raise ValueError(f"genome_length must be >= 1, got {genome_length}")
        if int(run_seed) != run_seed or run_seed < 0:
            raise ValueError(f"run_seed must be a non-negative integer, got {run_seed!r}")
        self.params = params
        self.genome_length = int(genome_length)
        self.neuron_slices = validate_neuron_slices(neuron_slices, self.genome_length)
        self.run_seed = int(run_seed)

    @property
    def pop_size(self) -> int:
        return self.params.pop_size

    def rng(self, generation: int, stream: int) -> np.random.Generator:
        """The generator of one operator at one generation (see the module docstring)."""
        return np.random.default_rng([self.run_seed, generation, stream])

    def init(self) -> OptState:
        """State of generation 0: U[-init_range, init_range) genomes, nothing told yet."""
        population = uniform_genomes(
            self.rng(0, STREAM_INIT), self.pop_size, self.genome_length, self.params.init_range
        )
        return OptState(
            population=population,
            fitness=np.full(self.pop_size, -np.inf),
            generation=0,
            best_genome=np.full(self.genome_length, np.nan),
            best_fitness=-np.inf,
            nan_count=0,
        )

    def ask(self, state: OptState) -> np.ndarray:
        """Genomes to evaluate, shape (pop, G) float64: a copy of the population of state.generation."""
        self._check_state(state)
        return state.population.copy()

    def tell(self, state: OptState, fitness: np.ndarray, descriptors: np.ndarray | None = None) -> OptState:
        """Take the fitness of ask(state), shape (pop,); return the state of generation + 1.

        descriptors: (pop, descriptor_count) float64 behaviour descriptors of ask(state), needed
        only when ``descriptor_count`` > 0 (ignored otherwise).
        """
        self._check_state(state)
        f, n_nan = sanitize_fitness(fitness, self.pop_size)
        if self.descriptor_count:
            descriptors = np.array(descriptors, dtype=np.float64) if descriptors is not None else None
            if descriptors is None or descriptors.shape != (self.pop_size, self.descriptor_count):
                got = "none" if descriptors is None else f"shape {descriptors.shape}"
                raise ValueError(
                    f"{type(self).__name__}.tell needs descriptors of shape "
                    f"({self.pop_size}, {self.descriptor_count}), got {got}"
                )
        best_genome, best_fitness = state.best_genome, state.best_fitness
        i_best = int(np.argmax(f))  # first index of the maximum: ties go to the lower index
        if f[i_best] > best_fitness:
            best_genome, best_fitness = state.population[i_best].copy(), float(f[i_best])
        population, library_state = self._advance(state, f, descriptors)
        return OptState(
            population=population,
            fitness=f,
            generation=state.generation + 1,
            best_genome=best_genome.copy(),
            best_fitness=best_fitness,
            nan_count=state.nan_count + n_nan,
            library=state.library,
            library_state=library_state,
        )

    def _advance(
        self, state: OptState, fitness: np.ndarray, descriptors: np.ndarray | None
    ) -> tuple[np.ndarray, np.ndarray]:
        """(population of generation + 1, library state); the GAs keep no library state."""
        return self._next_population(state.population, fitness, state.generation), state.library_state

    def _next_population(self, population: np.ndarray, fitness: np.ndarray, generation: int) -> np.ndarray:
        """Population of generation + 1, shape (pop, G), from the ranked fitness (pop,), no NaN."""
        raise NotImplementedError(f"{type(self).__name__} writes _next_population or _advance")

    @property
    def library(self) -> str:
        """What a state's ``library`` must say (OptState): "" for the GAs of this module."""
        return ""

    def _check_state(self, state: OptState) -> None:
        if state.population.shape != (self.pop_size, self.genome_length):
            raise ValueError(
                f"state population has shape {state.population.shape}, "
                f"this optimizer expects ({self.pop_size}, {self.genome_length})"
            )
        if state.library != self.library:
            wrote = f"'{state.library}'" if state.library else "this project's own GA"
            now = f"'{self.library}'" if self.library else "this project's own GA"
            raise OptimizerStateError(
                f"the optimizer state (checkpoint) was written by {wrote}; this optimizer is {now}: "
                "resume with the library version the run was started with, or start the run over"
            )


@dataclass(frozen=True)
class PaperGAParams:
    """The paper's baseline GA: truncation selection, copies, per-gene mutation.

    pop_size = n_parents * copies. Each gene of a copy mutates with probability p_mutation by
    U[-mutation_range, +mutation_range); initial genes U[-init_range, +init_range). With elitism
    the best individual's first copy is not mutated.
    """

    pop_size: int = 100
    n_parents: int = 20
    copies: int = 5
    p_mutation: float = 0.25
    mutation_range: float = 0.5
    init_range: float = 1.0
    elitism: bool = True

    def __post_init__(self) -> None:
        if self.n_parents < 1 or self.copies < 1:
            raise ValueError(f"n_parents and copies must be >= 1, got {self.n_parents}, {self.copies}")
        if self.n_parents * self.copies != self.pop_size:
            raise ValueError(
                f"n_parents * copies must equal pop_size: {self.n_parents} * {self.copies} "
                f"= {self.n_parents * self.copies} != {self.pop_size}"
            )
        if not 0.0 <= self.p_mutation <= 1.0:
            raise ValueError(f"p_mutation must be in [0, 1], got {self.p_mutation}")
        if self.mutation_range < 0.0 or self.init_range <= 0.0:
            raise ValueError(
                f"need mutation_range >= 0 and init_range > 0, got {self.mutation_range}, {self.init_range}"
            )


class PaperGA(Optimizer):
    """The paper's baseline: the best n_parents (ties by index) each make `copies` mutated copies.

    Layout of the next population: parent of rank r fills rows r*copies .. r*copies + copies - 1;
    with elitism row 0 is the best individual, bit-identical.
    """

    params_class = PaperGAParams
    params: PaperGAParams

    def _next_population(self, population: np.ndarray, fitness: np.ndarray, generation: int) -> np.ndarray:
        p = self.params
        parents = rank_order(fitness)[: p.n_parents]
        children = np.repeat(population[parents], p.copies, axis=0)
        first = 1 if p.elitism else 0
        children[first:] = gene_mutation(
            self.rng(generation, STREAM_MUTATE), children[first:], p.p_mutation, p.mutation_range
        )
        return children


@dataclass(frozen=True)
class VariantCParams:
    """Experiment C: elitism, roulette pairs, neuron-wise crossover and mutation, immigrants.

    pop_size = n_elite + n_pairs + n_immigrants (1 + 94 + 5 = 100). Every child gets
    n_mutated_neurons distinct neurons shifted by U[-mutation_range, +mutation_range) per gene.
    sigma_scaling picks the scaled roulette; sigma_floor is its lowest expected value.
    """

    pop_size: int = 100
    n_elite: int = 1
    n_pairs: int = 94
    n_immigrants: int = 5
    n_mutated_neurons: int = 3
    mutation_range: float = 0.5
    init_range: float = 1.0
    sigma_scaling: bool = False
    sigma_floor: float = 0.1

    def __post_init__(self) -> None:
        if min(self.n_elite, self.n_pairs, self.n_immigrants) < 0:
            raise ValueError(
                f"n_elite, n_pairs, n_immigrants must be >= 0, got {self.n_elite}, {self.n_pairs}, {self.n_immigrants}"
            )
        if self.n_elite + self.n_pairs + self.n_immigrants != self.pop_size:
            raise ValueError(
                f"n_elite + n_pairs + n_immigrants must equal pop_size: {self.n_elite} + {self.n_pairs} + "
                f"{self.n_immigrants} = {self.n_elite + self.n_pairs + self.n_immigrants} != {self.pop_size}"
            )
        if self.n_mutated_neurons < 0:
            raise ValueError(f"n_mutated_neurons must be >= 0, got {self.n_mutated_neurons}")
        if self.mutation_range < 0.0 or self.init_range <= 0.0:
            raise ValueError(
                f"need mutation_range >= 0 and init_range > 0, got {self.mutation_range}, {self.init_range}"
            )
        if self.sigma_floor <= 0.0:
            raise ValueError(f"sigma_floor must be > 0, got {self.sigma_floor}")


class VariantC(Optimizer):
    """Experiment C's operators (the paper's section "other genetic operators").

    Next population: rows [0, n_elite) the best individuals unchanged (ties by index); then
    n_pairs children, each from a roulette pair by neuron-wise crossover, then neuron mutation;
    then n_immigrants fresh U[-init_range, init_range) genomes.

    Choices where the paper is silent:
    - Negative fitness: the roulette needs non-negative weights, so if any fitness is negative
      all are shifted by the minimum (the worst gets expected value 0). Non-negative fitness is
      used unshifted, which is exactly the paper's f / mean f (experiment C's fitness (2) is never
      negative). Sigma scaling is shift-invariant and needs no shift. See
      `roulette_expected_values`.
    - The two parents of a pair are independent spins, so a pair may be one individual twice
      (its child is then a mutated clone); refusing that would bend the stated expected values.
    - Every draw is with replacement from the whole current population, the elite included.
    """

    params_class = VariantCParams
    params: VariantCParams

    def __init__(
        self, params: VariantCParams, genome_length: int, neuron_slices: np.ndarray, run_seed: int
    ) -> None:
        super().__init__(params, genome_length, neuron_slices, run_seed)
        if self.params.n_mutated_neurons > len(self.neuron_slices):
            raise ValueError(
                f"n_mutated_neurons = {self.params.n_mutated_neurons} exceeds the "
                f"{len(self.neuron_slices)} neurons of neuron_slices"
            )

    def _next_population(self, population: np.ndarray, fitness: np.ndarray, generation: int) -> np.ndarray:
        p = self.params
        elite = population[rank_order(fitness)[: p.n_elite]]
        ev = roulette_expected_values(fitness, p.sigma_scaling, p.sigma_floor)
        pairs = roulette_select(self.rng(generation, STREAM_SELECT), ev, (p.n_pairs, 2))
        children = neuron_crossover(
            self.rng(generation, STREAM_CROSSOVER),
            population[pairs[:, 0]],
            population[pairs[:, 1]],
            self.neuron_slices,
        )
        children = neuron_mutation(
            self.rng(generation, STREAM_MUTATE),
            children,
            self.neuron_slices,
            p.n_mutated_neurons,
            p.mutation_range,
        )
        immigrants = uniform_genomes(
            self.rng(generation, STREAM_IMMIGRANTS), p.n_immigrants, self.genome_length, p.init_range
        )
        return np.concatenate([elite, children, immigrants], axis=0)


# Name -> optimizer class, for configs ("optimizer = 'paper_ga'"); each class names its params.
OPTIMIZERS: dict[str, type[Optimizer]] = {"paper_ga": PaperGA, "variant_c": VariantC}
