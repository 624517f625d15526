"""Hyper-parameters of the optimizers taken from libraries, and the names an experiment selects.

An experiment file's ``[optimizer]`` table (``evolve.config``) names one of ``OPTIMIZER_PARAMS``
and sets its hyper-parameters; without the table the run uses the paper's GA of ``[ga]``. The
population (teams per generation) is always ``ga.population``, so that every count of episodes
(population x tests) reads the same for every optimizer. This module is light on purpose: it
imports no library, so a config can be checked where pycma or pyribs is not installed; the
adapters are ``evolve.library_optimizers``.

Each params class is a frozen dataclass whose first field ``pop_size`` is set from
``ga.population``; every other field is a TOML key, with its type, doc and limits in the
field's ``metadata["toml"]`` (read by ``evolve.config``, which checks them like every other key).
``__post_init__`` checks what spans keys (a mirror-sampled batch must be even).
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields
from typing import Any


def _toml(default: Any, kind: type, doc: str, **limits: Any) -> Any:
    return field(default=default, metadata={"toml": {"kind": kind, "doc": doc, **limits}})


def _check_pop(pop_size: int, least: int) -> None:
    if pop_size < least:
        raise ValueError(f"population must be >= {least} for this optimizer, got {pop_size}")


@dataclass(frozen=True)
class CMAESParams:
    """CMA-ES (pycma): mean x0 = 0, initial step size sigma0; population = lambda (pycma's
    default for 218 genes is 20). ``cma_es`` adapts the full covariance, ``sep_cma_es`` only its
    diagonal (pycma's ``CMA_diagonal``), which costs O(G) instead of O(G^2) per sample."""

    pop_size: int = 20
    sigma0: float = _toml(
        1.0,
        float,
        "initial step size (standard deviation of every gene's first samples)",
        lo=0.0,
        lo_open=True,
        hi=100.0,
        hi_why="genes must stay finite",
    )

    def __post_init__(self) -> None:
        _check_pop(self.pop_size, 4)


@dataclass(frozen=True)
class OpenAIESParams:
    """OpenAI-ES (pyribs ``OpenAIEvolutionStrategy``, after Salimans et al. 2017): mirrored
    Gaussian perturbations of width sigma0 around theta = 0, rank-centred fitness, an Adam step."""

    pop_size: int = 20
    sigma0: float = _toml(
        0.5,
        float,
        "perturbation width (standard deviation)",
        lo=0.0,
        lo_open=True,
        hi=100.0,
        hi_why="genes must stay finite",
    )
    learning_rate: float = _toml(0.5, float, "Adam step size", lo=0.0, lo_open=True, hi=10.0)
    l2_coeff: float = _toml(0.0, float, "weight decay of the Adam step", lo=0.0, hi=1.0)

    def __post_init__(self) -> None:
        _check_pop(self.pop_size, 2)
        if self.pop_size % 2:
            raise ValueError(
                f"population must be even for openai_es (mirrored pairs of samples), got {self.pop_size}"
            )


@dataclass(frozen=True)
class CMAMEParams:
    """CMA-ME (pyribs: a ``GridArchive`` over two behaviour descriptors, one
    ``EvolutionStrategyEmitter`` with the improvement ranker "2imp" and CMA-ES, restarting when no
    solution improves the archive). Descriptors: ``evolve.descriptors``, each in [0, 1], the grid
    ``cells`` x ``cells``."""

    pop_size: int = 20
    sigma0: float = _toml(
        0.5,
        float,
        "the emitter's initial step size",
        lo=0.0,
        lo_open=True,
        hi=100.0,
        hi_why="genes must stay finite",
    )
    cells: int = _toml(10, int, "archive cells per descriptor axis", lo=1, hi=100, hi_why="archive memory")

    def __post_init__(self) -> None:
        _check_pop(self.pop_size, 4)


# Name in ``[optimizer] name = ...`` -> its params class.
OPTIMIZER_PARAMS: dict[str, type] = {
    "cma_es": CMAESParams,
    "sep_cma_es": CMAESParams,
    "openai_es": OpenAIESParams,
    "cma_me": CMAMEParams,
}
# Optional extras an optimizer needs beyond the core dependencies (pyproject.toml).
OPTIMIZER_EXTRAS: dict[str, str] = {"openai_es": "qd", "cma_me": "qd"}


def toml_fields(params_class: type) -> list[Any]:
    """The dataclass fields of ``params_class`` that are TOML keys (all but ``pop_size``), in order."""
    return [f for f in fields(params_class) if "toml" in f.metadata]
