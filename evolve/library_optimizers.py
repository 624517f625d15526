"""Optimizers from well-kept libraries behind the ask/tell contract of ``evolve.optimizers``.

Thin adapters, no copies of the algorithms: CMA-ES full and separable (pycma, a core
dependency), OpenAI-ES and CMA-ME (pyribs, the optional extra ``qd``). Each adapter writes only
how to make the library's optimizer object, ask it and tell it; the base class ``Optimizer``
keeps the bookkeeping (best so far, generation counter, NaN fitness = worst, +inf refused).
Fitness is higher-is-better, as everywhere; the adapters hand pycma its cost (-fitness).

State. ``OptState.population`` is what the library asked for; ``OptState.library_state`` is the
library's object pickled right after that ask, and ``OptState.library`` the library and version
that pickled it (e.g. "cma 4.6.0"). ``tell`` unpickles a fresh object (so it is pure: the state
it is given is never changed), tells it the population's fitness, asks for the next population
and pickles the object again. A checkpoint therefore resumes bit for bit; a checkpoint pickled by
another library version is refused with one line (``OptimizerStateError``), since a pickled
object of another version may load and then behave differently. Pickles run code when loaded:
load checkpoints you made, as with any pickle.

Randomness. Each library object gets its own generator, seeded from the run's generator
``np.random.default_rng([run_seed, 0, STREAM_INIT])``; it is pickled with the object, so every
later draw follows from the run seed. pycma draws from numpy's global RNG unless given ``randn``:
it is given ``_Normal``, a picklable wrapper of that generator, and no ``seed`` (pycma seeds the
global RNG only when ``randn`` is its default). Nothing here touches numpy's global RNG (tested).

-inf fitness (NaN) is told to a library as a value below every finite fitness of its generation
(pycma and pyribs rank; an infinite objective would spoil pyribs' archive statistics).
"""

from __future__ import annotations

import importlib.util
import pickle
import warnings
from importlib import metadata
from typing import Any, ClassVar

import numpy as np

from evolve.opt_state import OptState
from evolve.optimizer_params import OPTIMIZER_EXTRAS, CMAESParams, CMAMEParams, OpenAIESParams
from evolve.optimizers import STREAM_INIT, Optimizer

PICKLE_PROTOCOL = 4  # fixed, so that a newer Python's default does not change the bytes


def library_version(dist: str) -> str:
    """``"<dist> <version>"`` of an installed library: what a state's ``library`` records."""
    return f"{dist} {metadata.version(dist)}"


class LibraryMissingError(ValueError):
    """An optimizer whose library is not installed; the CLI prints it as one line."""

    user_facing = True


def require(dist: str, module: str, optimizer: str) -> None:
    """Refuse, in one line, an optimizer whose library is not installed (an optional extra)."""
    if importlib.util.find_spec(module) is None:
        extra = OPTIMIZER_EXTRAS.get(optimizer)
        how = f'pip install -e ".[{extra}]"' if extra else f"pip install {dist}"
        raise LibraryMissingError(f"optimizer '{optimizer}' needs the library {dist}: {how}")


def finite_told(fitness: np.ndarray) -> np.ndarray:
    """Ranked fitness (pop,) with -inf replaced by a value below every finite one (0 if none is)."""
    finite = np.isfinite(fitness)
    if finite.all():
        return fitness.copy()
    floor = float(fitness[finite].min()) - 1.0 - abs(float(fitness[finite].min())) if finite.any() else 0.0
    return np.where(finite, fitness, floor)


class _Normal:
    """pycma's ``randn(*shape)`` from a numpy Generator (picklable, so it travels with the object)."""

    def __init__(self, rng: np.random.Generator) -> None:
        self.rng = rng

    def __call__(self, *shape: int) -> np.ndarray:
        return self.rng.standard_normal(shape)


class LibraryOptimizer(Optimizer):
    """The state keeping shared by the adapters (module docstring); subclasses write ``_make``,
    ``_ask`` and ``_tell`` over the library's object."""

    dist: ClassVar[str]  # the library's distribution name (metadata.version)
    module: ClassVar[str]  # its import name
    name: ClassVar[str]  # the ``[optimizer] name`` that selects it

    def __init__(self, params: Any, genome_length: int, neuron_slices: np.ndarray, run_seed: int) -> None:
        require(self.dist, self.module, self.name)
        super().__init__(params, genome_length, neuron_slices, run_seed)
        self._library = library_version(self.dist)

    @property
    def library(self) -> str:
        return self._library

    def library_seed(self) -> int:
        """The library's own seed, drawn from the run's generator (module docstring)."""
        return int(self.rng(0, STREAM_INIT).integers(0, 2**63))

    def init(self) -> OptState:
        obj = self._make()
        population = self._checked(self._ask(obj))
        return OptState(
            population=population,
            fitness=np.full(self.pop_size, -np.inf),
            generation=0,
            best_genome=np.full(self.genome_length, np.nan),
            best_fitness=-np.inf,
            nan_count=0,
            library=self.library,
            library_state=self._dump(obj),
        )

    def _advance(
        self, state: OptState, fitness: np.ndarray, descriptors: np.ndarray | None
    ) -> tuple[np.ndarray, np.ndarray]:
        obj = self._load(state.library_state)
        self._tell(obj, state.population, finite_told(fitness), descriptors)
        return self._checked(self._ask(obj)), self._dump(obj)

    def _checked(self, population: Any) -> np.ndarray:
        pop = np.array(population, dtype=np.float64)
        if pop.shape != (self.pop_size, self.genome_length):
            raise RuntimeError(
                f"{self.library} asked for {pop.shape} genomes, expected ({self.pop_size}, {self.genome_length})"
            )
        return pop

    def _dump(self, obj: Any) -> np.ndarray:
        return np.frombuffer(pickle.dumps(obj, protocol=PICKLE_PROTOCOL), dtype=np.uint8).copy()

    def _load(self, library_state: np.ndarray) -> Any:
        return pickle.loads(np.asarray(library_state, dtype=np.uint8).tobytes())

    def _make(self) -> Any:
        raise NotImplementedError

    def _ask(self, obj: Any) -> Any:
        raise NotImplementedError

    def _tell(
        self, obj: Any, population: np.ndarray, fitness: np.ndarray, descriptors: np.ndarray | None
    ) -> None:
        raise NotImplementedError


def _import_cma() -> Any:
    with warnings.catch_warnings():  # "Could not import matplotlib": cma's plots are not used here
        warnings.simplefilter("ignore")
        import cma
    return cma


class CMAES(LibraryOptimizer):
    """CMA-ES with full covariance (pycma ``CMAEvolutionStrategy``), mean 0, step sigma0.

    Termination criteria are not used: the run's budget decides when it ends, and pycma keeps
    sampling after it would have stopped. pycma's wall-clock timer and data logger are left out
    of the pickle (they hold times, which would make two identical runs' states differ) and made
    fresh on load; neither takes part in ask or tell.
    """

    params_class = CMAESParams
    params: CMAESParams
    dist, module, name = "cma", "cma", "cma_es"
    diagonal: ClassVar[bool] = False

    def _make(self) -> Any:
        cma = _import_cma()
        options = {
            "popsize": self.pop_size,
            "CMA_diagonal": self.diagonal,
            "randn": _Normal(np.random.default_rng(self.library_seed())),
            "seed": np.nan,  # never seed numpy's global RNG (pycma skips seeding for nan)
            "verbose": -9,
            "verb_log": 0,  # no outcmaes/ files
            "verb_disp": 0,
        }
        return cma.CMAEvolutionStrategy(np.zeros(self.genome_length), self.params.sigma0, options)

    def _ask(self, obj: Any) -> Any:
        return obj.ask()

    def _tell(
        self, obj: Any, population: np.ndarray, fitness: np.ndarray, descriptors: np.ndarray | None
    ) -> None:
        obj.tell(list(population), list(-fitness))  # pycma minimises a cost

    def _dump(self, obj: Any) -> np.ndarray:
        timer, logger = getattr(obj, "timer", None), obj.logger
        obj.timer = obj.logger = None
        try:
            return super()._dump(obj)
        finally:
            obj.timer, obj.logger = timer, logger

    def _load(self, library_state: np.ndarray) -> Any:
        obj = super()._load(library_state)
        cma = _import_cma()
        obj.timer = cma.utilities.utils.ElapsedWCTime()
        obj.logger = cma.CMADataLogger(obj.opts["verb_filenameprefix"], modulo=0)
        return obj


class SepCMAES(CMAES):
    """Separable CMA-ES: pycma with ``CMA_diagonal`` (only the covariance's diagonal adapts)."""

    name = "sep_cma_es"
    diagonal = True


class OpenAIES(LibraryOptimizer):
    """OpenAI-ES (pyribs ``OpenAIEvolutionStrategy``): theta starts at 0; mirrored sampling."""

    params_class = OpenAIESParams
    params: OpenAIESParams
    dist, module, name = "ribs", "ribs", "openai_es"

    def _make(self) -> Any:
        from ribs.emitters.opt import OpenAIEvolutionStrategy

        p = self.params
        es = OpenAIEvolutionStrategy(
            p.sigma0,
            self.genome_length,
            batch_size=self.pop_size,
            seed=self.library_seed(),
            mirror_sampling=True,
            lr=p.learning_rate,
            l2_coeff=p.l2_coeff,
        )
        es.reset(np.zeros(self.genome_length))
        return es

    def _ask(self, obj: Any) -> Any:
        return obj.ask()

    def _tell(
        self, obj: Any, population: np.ndarray, fitness: np.ndarray, descriptors: np.ndarray | None
    ) -> None:
        order = np.argsort(-fitness, kind="stable")  # best first, ties by index
        obj.tell(order, fitness[order], self.pop_size)


class CMAME(LibraryOptimizer):
    """CMA-ME (pyribs): ``GridArchive`` cells x cells over descriptors in [0, 1]^2 (values outside
    are clipped to the edge cells), one ``EvolutionStrategyEmitter`` (ranker "2imp", CMA-ES,
    restart when no solution improves the archive) of batch ``pop_size`` from x0 = 0."""

    params_class = CMAMEParams
    params: CMAMEParams
    dist, module, name = "ribs", "ribs", "cma_me"
    descriptor_count = 2

    def _make(self) -> Any:
        from ribs.archives import GridArchive
        from ribs.emitters import EvolutionStrategyEmitter
        from ribs.schedulers import Scheduler

        seeds = np.random.default_rng(self.library_seed()).integers(0, 2**63, size=2)
        archive = GridArchive(
            solution_dim=self.genome_length,
            dims=(self.params.cells,) * self.descriptor_count,
            ranges=[(0.0, 1.0)] * self.descriptor_count,
            seed=int(seeds[0]),
        )
        emitter = EvolutionStrategyEmitter(
            archive,
            x0=np.zeros(self.genome_length),
            sigma0=self.params.sigma0,
            ranker="2imp",
            es="cma_es",
            batch_size=self.pop_size,
            seed=int(seeds[1]),
        )
        return Scheduler(archive, [emitter])

    def _ask(self, obj: Any) -> Any:
        return obj.ask()

    def _tell(
        self, obj: Any, population: np.ndarray, fitness: np.ndarray, descriptors: np.ndarray | None
    ) -> None:
        obj.tell(fitness, descriptors)


# Name in ``[optimizer] name = ...`` -> the adapter (its params class: evolve.optimizer_params).
LIBRARY_OPTIMIZERS: dict[str, type[LibraryOptimizer]] = {
    c.name: c for c in (CMAES, SepCMAES, OpenAIES, CMAME)
}


def make_library_optimizer(
    name: str,
    settings: dict[str, Any],
    pop_size: int,
    genome_length: int,
    neuron_slices: np.ndarray,
    run_seed: int,
) -> LibraryOptimizer:
    """The adapter ``name`` with hyper-parameters ``settings`` (the ``[optimizer]`` keys) and
    ``pop_size`` genomes per generation (``ga.population``)."""
    cls = LIBRARY_OPTIMIZERS[name]
    return cls(cls.params_class(pop_size=pop_size, **settings), genome_length, neuron_slices, run_seed)
