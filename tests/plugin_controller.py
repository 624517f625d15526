"""Two controllers defined only in tests/, on one spec type. They prove the controller interface
(``autopilot.controller``): the batch evaluator and ``mav-autopilot`` fly them with no edit to
``sitl/`` or ``evolve/``, found by name from an experiment or genome file.

``tests.plugin_controller:Perceptron``: a perceptron (no hidden layer) with a one-step memory of
its own tag output. Genome: [bias_0, w_01 .. w_0I, bias_1, w_11 .. w_1I, m] (2 (I + 1) + 1 genes).
Step of MAV i:
  o_0 = s(bias_0 + w_01 x_1 + ... + w_0I x_I)
  o_1 = s(bias_1 + w_11 x_1 + ... + w_1I x_I + m o_1(t-1)),  o_1(-1) = 0
with s the paper's rational sigmoid.

``tests.plugin_controller:Counter``: a scripted controller that sends its step count and listens
to its teammates (``autopilot.signals``), to check the channel by hand. It has no genes that
matter (genome: one unused gene). Step t of MAV i, with K signal channels:
  signal c sent:  min(t + i + 10 c, 255) / 255           (on the wire grid: the round trip keeps it)
  o_0 = 1/2 + heard_0 / 2 - heard_1 / 4                   (steering: heard_0 turns right, heard_1 left)
  o_1 = 0                                                 (never tags)
where heard_c is its input 7 + c (7 + c + 2 cooperative): what it hears on channel c.

Why one spec type (``TestSpec``, its ``kind`` field choosing the controller at run time): a
plugin's kernels are compiled afresh in every process, and the batch kernel inlines the whole
world, so each spec type costs the suite one compile of it (about a minute on 2 cores). The
state has the same types for both: (genes (G,), a per-MAV memory (N,), signals out (rows, K))."""

import numpy as np
from numba.extending import overload

from autopilot import controller as ctl

TestSpec = ctl.spec_type("TestSpec", ("n_in", "n_sig", "kind"), __name__)
PERCEPTRON, COUNTER = 0, 1


@ctl.register
class Perceptron(ctl.Controller):
    name = f"{__name__}:Perceptron"

    @property
    def genome_length(self) -> int:
        return 2 * (self.n_in + 1) + 1

    def neuron_slices(self) -> np.ndarray:
        a = self.n_in + 1
        return np.array([[0, a], [a, 2 * a + 1]], dtype=np.int64)

    @property
    def spec(self):
        return TestSpec(self.n_in, 0, PERCEPTRON)


def sent_value(step: int, mav: int, channel: int) -> float:
    """What a Counter MAV ``mav`` sends on ``channel`` at ``step`` (module docstring)."""
    return min(step + mav + 10 * channel, 255) / 255


def steering(heard: list[float]) -> float:
    """A Counter's o_0 for what the MAV hears on each channel (module docstring)."""
    h0 = heard[0] if heard else 0.0
    h1 = heard[1] if len(heard) > 1 else 0.0
    return 0.5 + 0.5 * h0 - 0.25 * h1


@ctl.register
class Counter(ctl.Controller):
    name = f"{__name__}:Counter"
    SIGNALS = True

    @property
    def genome_length(self) -> int:
        return 1

    def neuron_slices(self) -> np.ndarray:
        return np.array([[0, 1]], dtype=np.int64)

    @property
    def spec(self):
        return TestSpec(self.n_in, self.n_signals, COUNTER)


@overload(ctl.alloc)
def _alloc(spec, n_mavs, n_rows):
    if ctl.is_spec(spec, TestSpec):

        def impl(spec, n_mavs, n_rows):
            genes = 2 * (spec.n_in + 1) + 1 if spec.kind == PERCEPTRON else 1
            return (np.zeros(genes), np.zeros(n_mavs), np.zeros((n_rows, spec.n_sig)))

        return impl


@overload(ctl.prepare)
def _prepare(spec, genome, state):
    if ctl.is_spec(spec, TestSpec):

        def impl(spec, genome, state):
            if spec.kind == PERCEPTRON:
                for q in range(genome.shape[0]):  # a loop: prepare and step may not allocate
                    state[0][q] = genome[q]
            state[1][:] = 0.0

        return impl


@overload(ctl.step)
def _step(spec, state, n_rows, row_mav, inp, out0, out1):
    if ctl.is_spec(spec, TestSpec):

        def impl(spec, state, n_rows, row_mav, inp, out0, out1):
            if spec.kind == PERCEPTRON:
                g = state[0]
                n = spec.n_in
                for r in range(n_rows):
                    a0 = g[0]
                    a1 = g[n + 1]
                    for q in range(n):
                        a0 += g[1 + q] * inp[r, q]
                        a1 += g[n + 2 + q] * inp[r, q]
                    i = row_mav[r]
                    a1 += g[2 * n + 2] * state[1][i]
                    out0[r] = 0.5 + 0.5 * a0 / (1.0 + abs(a0))
                    o1 = 0.5 + 0.5 * a1 / (1.0 + abs(a1))
                    out1[r] = o1
                    state[1][i] = o1
            else:
                base = spec.n_in - spec.n_sig
                for r in range(n_rows):
                    i = row_mav[r]
                    h0 = inp[r, base] if spec.n_sig > 0 else 0.0
                    h1 = inp[r, base + 1] if spec.n_sig > 1 else 0.0
                    out0[r] = 0.5 + 0.5 * h0 - 0.25 * h1
                    out1[r] = 0.0
                    for c in range(spec.n_sig):
                        state[2][r, c] = min(state[1][i] + i + 10 * c, 255.0) / 255.0
                    state[1][i] += 1.0

        return impl


@overload(ctl.read_signals)
def _read_signals(spec, state, row, out):
    if ctl.is_spec(spec, TestSpec):

        def impl(spec, state, row, out):
            for c in range(spec.n_sig):
                out[c] = state[2][row, c]

        return impl
