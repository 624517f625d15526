"""The controller interface: what the batch evaluator and ``mav-autopilot`` need of a policy.

A controller turns each flying MAV's inputs (``autopilot.inputs``: 7, or 9 when cooperative) into
two outputs in [0, 1], steering and tag (``autopilot.network.decide``), and may carry a memory of
its own per MAV from step to step (a recurrent net's hidden state). It is a part: the evaluator's
episode kernel calls only the three generic functions below, so a new controller needs no edit
of ``sitl`` or ``evolve`` — a class of ``Controller`` and numba implementations of the three,
registered with ``numba.extending.overload`` for its own spec type:

  alloc(spec, n_mavs, n_rows) -> state   its arrays for one episode: weights, scratch, memory
                                         (called where numba may allocate: once per episode)
  prepare(spec, genome, state)           unpack a genome into ``state`` and clear the memory
                                         (start of an episode)
  step(spec, state, n_rows, row_mav, inp, out0, out1)
                                         one step for a block of rows: row r holds the inputs of
                                         MAV ``row_mav[r]`` (inp (n_rows', n_in)); write its outputs
                                         to out0[r], out1[r] and update that MAV's memory. A block
                                         is the flying MAVs of one episode today; the signature
                                         already allows rows of several episodes of one team, so
                                         that SIMD lanes across episodes need no new interface.
                                         ``inp`` and the outputs have ``padded_rows(n_mavs)`` rows.

A controller with signal outputs (``world.signals`` = K >= 1, ``autopilot.signals``) has
``n_out`` = 2 + K, sets ``SIGNALS = True``, names K in its spec's field ``n_sig`` and implements a
fourth function:

  read_signals(spec, state, row, out)    out[0 .. K-1] = row ``row``'s signal outputs of the last
                                         ``step`` (each in [0, 1])

A controller without signals needs none: for a spec without ``n_sig`` it does nothing.

``prepare`` and ``step`` run inside the evaluator's kernels, which numba compiles without
reference counting (``maps.jit``): they must not allocate (no new arrays, no array-to-array slice
copies: write loops); ``alloc`` may.

``spec`` is a NamedTuple of the controller's constants (sizes). Its *type* selects the
implementation, so numba compiles (and caches on disk) one episode kernel per controller; the
type's name carries a digest of the module that defines the controller (``spec_type``), so an
edited controller never runs from a stale cache. ``Policy`` runs the same three functions for one
MAV in the autopilot process.

Controllers are found by name (``controller_class``): the built-in ones (``feedforward``, the
paper's network; ``elman``) and any ``module:Class`` whose module registers one. Genome files and
experiment files name their controller; ``mav-autopilot`` flies whatever the genome file names.

Caching: kernels of the built-in controllers go to numba's disk cache. A plugin's are compiled
afresh in every process (``uncached``): numba's cache index of a kernel holds every compiled
signature, and one whose type lives in a module another process cannot import would make that
index unreadable for every user of the kernel.
"""

from __future__ import annotations

import hashlib
import sys
import types
from collections import namedtuple
from pathlib import Path
from typing import ClassVar

import numba as nb
import numpy as np
from numba.extending import overload

from maps.constants import SIGNALS_MAX
from maps.jit import allocating_kernel
from maps.plugins import PluginError, import_user_module

TEAM_LANES = 4  # rows a step may take side by side (the feed-forward net sums four MAVs at once)


def alloc(spec, n_mavs, n_rows):
    raise NotImplementedError("a controller implements alloc with numba.extending.overload for its spec type")


def prepare(spec, genome, state):
    raise NotImplementedError(
        "a controller implements prepare with numba.extending.overload for its spec type"
    )


def step(spec, state, n_rows, row_mav, inp, out0, out1):
    raise NotImplementedError("a controller implements step with numba.extending.overload for its spec type")


def read_signals(spec, state, row, out):
    raise NotImplementedError(
        "a controller with signals implements read_signals with numba.extending.overload for its spec type"
    )


@overload(read_signals, inline="always")
def _no_signals(spec, state, row, out):
    # Registered first, so tried first: it claims only the specs of controllers without signals.
    if isinstance(spec, nb.types.BaseNamedTuple) and "n_sig" not in spec.instance_class._fields:

        def impl(spec, state, row, out):
            pass

        return impl


def is_built_in(spec) -> bool:
    """Whether ``spec`` (an instance) belongs to a built-in controller, whose kernels are cached."""
    return type(spec).__module__ in BUILT_IN.values()


def uncached(dispatcher, **replace):
    """A copy of the numba ``dispatcher`` compiled without the disk cache, its globals named in
    ``replace`` swapped for other dispatchers (the uncached copies of the kernels it calls)."""
    f = dispatcher.py_func
    glb = dict(f.__globals__)
    glb.update(replace)
    copy = types.FunctionType(f.__code__, glb, f.__name__, f.__defaults__, f.__closure__)
    opts = {
        k: v for k, v in dispatcher.targetoptions.items() if k not in ("cache", "nopython")
    }  # njit sets nopython
    return nb.njit(**opts)(copy)


def padded_rows(n_mavs: int) -> int:
    """Rows of the input and output arrays of ``step`` for a team of ``n_mavs``: a multiple of
    TEAM_LANES (rows past the flying MAVs hold finite numbers and their outputs are unused)."""
    return -(-int(n_mavs) // TEAM_LANES) * TEAM_LANES


def spec_type(name: str, fields: tuple[str, ...], module_name: str) -> type:
    """The NamedTuple class of a controller's spec, defined in module ``module_name`` (pass
    ``__name__``). Its numba type selects the implementation; its name ends with a digest of that
    module's source, so that an edited controller module compiles anew instead of loading a
    cached kernel of its old code. It is also bound in the module under that name: numba's disk
    cache finds a kernel's argument types again by module and name."""
    module = sys.modules[module_name]
    digest = hashlib.sha256(Path(module.__file__).read_bytes()).hexdigest()[:12]
    cls = namedtuple(f"{name}_{digest}", fields, module=module_name)
    setattr(module, cls.__name__, cls)
    return cls


def is_spec(spec, cls: type) -> bool:
    """Whether the numba type ``spec`` is that of NamedTuple class ``cls`` (in an overload)."""
    return isinstance(spec, nb.types.BaseNamedTuple) and spec.instance_class is cls


class Controller:
    """A controller's description for Python callers: name, sizes, genome layout, spec.

    n_in       inputs (7, or 9 when cooperative; plus one per signal channel)
    n_hidden   hidden neurons
    n_out      outputs (2: steering, tag; plus one per signal channel when ``SIGNALS``)
    A subclass sets ``name`` and defines ``genome_length``, ``neuron_slices`` and ``spec``."""

    name: ClassVar[str] = ""
    SIGNALS: ClassVar[bool] = False  # whether it may have signal outputs (module docstring)

    def __init__(self, n_in: int, n_hidden: int, n_out: int = 2):
        top = 2 + SIGNALS_MAX if self.SIGNALS else 2
        if not 2 <= int(n_out) <= top:
            raise ValueError(
                f"controller {self.name} has 2 outputs (steering, tag)"
                + (f" and at most {SIGNALS_MAX} signals" if self.SIGNALS else " and no signal outputs")
                + f", got {n_out} outputs"
            )
        self.n_in, self.n_hidden, self.n_out = int(n_in), int(n_hidden), int(n_out)

    @property
    def n_signals(self) -> int:
        """Signal outputs (``n_out`` - 2)."""
        return self.n_out - 2

    @property
    def genome_length(self) -> int:
        raise NotImplementedError

    def neuron_slices(self) -> np.ndarray:
        """(neurons, 2) int64 rows of [start, stop) into the genome, one per non-input neuron
        (the unit of experiment C's crossover and mutation)."""
        raise NotImplementedError

    @property
    def spec(self):
        raise NotImplementedError

    def describe(self) -> str:
        return f"{self.name} {self.n_in}-{self.n_hidden}-{self.n_out}"

    def __eq__(self, other: object) -> bool:
        return type(other) is type(self) and (self.n_in, self.n_hidden, self.n_out) == (
            other.n_in,
            other.n_hidden,
            other.n_out,
        )

    def __hash__(self) -> int:
        return hash((type(self).__name__, self.n_in, self.n_hidden, self.n_out))


_REGISTRY: dict[str, type[Controller]] = {}
BUILT_IN = {"feedforward": "autopilot.network", "elman": "autopilot.elman"}  # name -> module


def register(cls: type[Controller]) -> type[Controller]:
    """Class decorator: make a controller known by its ``name``."""
    if not cls.name:
        raise ValueError(f"{cls.__name__} has no name")
    _REGISTRY[cls.name] = cls
    return cls


def controller_class(name: str) -> type[Controller]:
    """The controller called ``name``: a built-in one, or ``module:Class`` (imported here: the
    plugin mechanism by which a user's own controller reaches the evaluator and the autopilot)."""
    if name in _REGISTRY:
        return _REGISTRY[name]
    module = BUILT_IN.get(name)
    if module is None and ":" in name:
        module = name.split(":", 1)[0]
    if module is None:
        raise PluginError(f"unknown controller {name!r} (built in: {', '.join(BUILT_IN)}; or module:Class)")
    import_user_module(f"{module}:", f"controller {name!r}")  # maps.plugins: the one dynamic import
    if name not in _REGISTRY:
        raise PluginError(f"controller {name!r}: {module} registers no controller of that name")
    return _REGISTRY[name]


def make_controller(name: str, n_in: int, n_hidden: int, n_out: int = 2) -> Controller:
    return controller_class(name)(n_in, n_hidden, n_out)


@allocating_kernel
def _alloc_one(spec, n_rows):
    return alloc(spec, 1, n_rows)


@allocating_kernel
def _prepare_one(spec, genome, state):
    prepare(spec, genome, state)


@allocating_kernel
def _step_one(spec, state, row_mav, inp, out0, out1):
    step(spec, state, 1, row_mav, inp, out0, out1)


@allocating_kernel
def _read_signals_one(spec, state, out):
    read_signals(spec, state, 0, out)


_PLUGIN_HELPERS: tuple | None = None


def _helpers(spec) -> tuple:
    """(alloc, prepare, step, read_signals) for one MAV: the cached kernels, or uncached copies for a plugin."""
    global _PLUGIN_HELPERS
    if is_built_in(spec):
        return _alloc_one, _prepare_one, _step_one, _read_signals_one
    if _PLUGIN_HELPERS is None:
        _PLUGIN_HELPERS = tuple(uncached(f) for f in (_alloc_one, _prepare_one, _step_one, _read_signals_one))
    return _PLUGIN_HELPERS


class Policy:
    """One MAV's controller in the autopilot process (and in tests): the genome prepared once,
    the memory carried from call to call, by the same numba functions as the batch evaluator."""

    def __init__(self, controller: Controller, genome: np.ndarray):
        genome = np.ascontiguousarray(genome, dtype=np.float64)
        if genome.shape != (controller.genome_length,):
            raise ValueError(
                f"genome has {genome.size} genes; {controller.describe()} needs {controller.genome_length}"
            )
        self.controller = controller
        self.spec = controller.spec
        rows = padded_rows(1)
        alloc_one, prepare_one, self._step, self._read_signals = _helpers(self.spec)
        self.state = alloc_one(self.spec, rows)
        prepare_one(self.spec, genome, self.state)
        self._inp = np.zeros((rows, controller.n_in))
        self._o0 = np.zeros(rows)
        self._o1 = np.zeros(rows)
        self._row_mav = np.zeros(rows, dtype=np.int64)
        self._sig = np.zeros(controller.n_signals)

    def outputs(self, x: np.ndarray) -> tuple[float, float]:
        """(steering, tag) outputs for this step's inputs; the memory moves on by one step."""
        self._inp[0, :] = x
        self._step(self.spec, self.state, self._row_mav, self._inp, self._o0, self._o1)
        return float(self._o0[0]), float(self._o1[0])

    def signals(self) -> np.ndarray:
        """(K,) the signal outputs of the last ``outputs`` call (before wire precision)."""
        if self._sig.size:
            self._read_signals(self.spec, self.state, self._sig)
        return self._sig.copy()
