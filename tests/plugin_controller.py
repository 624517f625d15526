"""A controller defined only in tests/: a perceptron (no hidden layer) with a one-step memory of
its own tag output, ``tests.plugin_controller:Perceptron``. It proves the controller interface
(``autopilot.controller``): the batch evaluator and ``mav-autopilot`` fly it with no edit to
``sitl/`` or ``evolve/``, found by name from an experiment or genome file.

Genome: [bias_0, w_01 .. w_0I, bias_1, w_11 .. w_1I, m] (2 (I + 1) + 1 genes). Step of MAV i:
  o_0 = s(bias_0 + w_01 x_1 + ... + w_0I x_I)
  o_1 = s(bias_1 + w_11 x_1 + ... + w_1I x_I + m o_1(t-1)),  o_1(-1) = 0
with s the paper's rational sigmoid."""

import numpy as np
from numba.extending import overload

from autopilot import controller as ctl

PerceptronSpec = ctl.spec_type("PerceptronSpec", ("n_in",), __name__)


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
        return PerceptronSpec(self.n_in)


@overload(ctl.alloc)
def _alloc(spec, n_mavs, n_rows):
    if ctl.is_spec(spec, PerceptronSpec):

        def impl(spec, n_mavs, n_rows):
            return (np.zeros(2 * (spec.n_in + 1) + 1), np.zeros(n_mavs))  # the genome, o_1(t-1) per MAV

        return impl


@overload(ctl.prepare)
def _prepare(spec, genome, state):
    if ctl.is_spec(spec, PerceptronSpec):

        def impl(spec, genome, state):
            for q in range(genome.shape[0]):  # a loop: prepare and step may not allocate
                state[0][q] = genome[q]
            state[1][:] = 0.0

        return impl


@overload(ctl.step)
def _step(spec, state, n_rows, row_mav, inp, out0, out1):
    if ctl.is_spec(spec, PerceptronSpec):

        def impl(spec, state, n_rows, row_mav, inp, out0, out1):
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

        return impl
