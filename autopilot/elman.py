"""Controller ``elman``: an Elman-style recurrent network, the paper's inputs and outputs with a
hidden layer that also sees its own values of the previous step (``docs/MODEL.md``, "Network").

Genome layout, neuron-major (a neuron's bias and incoming weights are one contiguous slice):
  hidden neuron j (j = 0..H-1): [bias_j, w_j1 .. w_jI, u_j1 .. u_jH]   (I + 1 + H genes)
  output neuron k (k = 0, 1):   [bias_k, v_k1 .. v_kH]                  (H + 1 genes)
(9-18-2 has 542 genes, 7-15-2 has 377). Step t of MAV i, with h(-1) = 0 at the start of a flight:
  a_j = bias_j + w_j1 x_1 + ... + w_jI x_I + u_j1 h_1(t-1) + ... + u_jH h_H(t-1)   (in that order)
  h_j(t) = s(a_j);   o_k = s(bias_k + v_k1 h_1(t) + ... + v_kH h_H(t))
with the paper's net's activation s(a) = 0.5 + 0.5 a / (1 + |a|) (``autopilot.network``). The
memory is h(t) per MAV; a MAV that has stopped flying keeps it but is never stepped again.
With K signal channels (``autopilot.signals``) the inputs gain K after the paper's and the
output neurons K after the tag's (k = 2 .. 1 + K, laid out as the others): o_{2+c} is signal c.
"""

import numpy as np
from numba.extending import overload

from autopilot import controller as ctl
from maps.jit import kernel

ElmanSpec = ctl.spec_type("ElmanSpec", ("n_in", "n_hidden", "n_sig"), __name__)


@ctl.register
class Elman(ctl.Controller):
    name = "elman"
    SIGNALS = True

    @property
    def genome_length(self) -> int:
        i, h = self.n_in, self.n_hidden
        return h * (i + 1 + h) + self.n_out * (h + 1)

    def neuron_slices(self) -> np.ndarray:
        rows, at = [], 0
        for size, count in ((self.n_in + 1 + self.n_hidden, self.n_hidden), (self.n_hidden + 1, self.n_out)):
            for _ in range(count):
                rows.append((at, at + size))
                at += size
        return np.asarray(rows, dtype=np.int64)

    @property
    def spec(self):
        return ElmanSpec(self.n_in, self.n_hidden, self.n_signals)


@kernel
def unpack(genome, n_in, n_hidden, w, u, b1, v, b2):
    """w (H, I), u (H, H), b1 (H,), v (2, H), b2 (2,) from the genome (module docstring)."""
    at = 0
    for j in range(n_hidden):
        b1[j] = genome[at]
        for i in range(n_in):
            w[j, i] = genome[at + 1 + i]
        for m in range(n_hidden):
            u[j, m] = genome[at + 1 + n_in + m]
        at += n_in + 1 + n_hidden
    for k in range(2):
        b2[k] = genome[at]
        for j in range(n_hidden):
            v[k, j] = genome[at + 1 + j]
        at += n_hidden + 1


@kernel(inline=True)
def elman_rows(w, u, b1, v, b2, mem, h, n_rows, row_mav, inp, out0, out1):
    """One step for rows 0 .. n_rows - 1 (module docstring): row r is MAV row_mav[r], whose
    memory mem[row_mav[r]] is read and replaced by the new hidden values (h is scratch)."""
    n_hidden = w.shape[0]
    n_in = w.shape[1]
    for r in range(n_rows):
        i = row_mav[r]
        for j in range(n_hidden):
            a = b1[j]
            for q in range(n_in):
                a += w[j, q] * inp[r, q]
            for m in range(n_hidden):
                a += u[j, m] * mem[i, m]
            h[j] = 0.5 + 0.5 * a / (1.0 + abs(a))
        a0 = b2[0]
        a1 = b2[1]
        for j in range(n_hidden):
            mem[i, j] = h[j]
            a0 += v[0, j] * h[j]
            a1 += v[1, j] * h[j]
        out0[r] = 0.5 + 0.5 * a0 / (1.0 + abs(a0))
        out1[r] = 0.5 + 0.5 * a1 / (1.0 + abs(a1))


@kernel
def unpack_signals(genome, n_in, n_hidden, n_sig, vs, bs):
    """The signal neurons' weights vs (K, H) and biases bs (K,): the output neurons after the tag's."""
    at = n_hidden * (n_in + 1 + n_hidden) + 2 * (n_hidden + 1)
    for c in range(n_sig):
        bs[c] = genome[at]
        for j in range(n_hidden):
            vs[c, j] = genome[at + 1 + j]
        at += n_hidden + 1


@kernel(inline=True)
def signal_rows(vs, bs, mem, n_rows, row_mav, sig):
    """sig[r, c] = s(bs[c] + vs[c, 0] h_0(t) + ...) from the hidden values ``elman_rows`` just
    stored in mem[row_mav[r]]."""
    for r in range(n_rows):
        i = row_mav[r]
        for c in range(bs.shape[0]):
            a = bs[c]
            for j in range(vs.shape[1]):
                a += vs[c, j] * mem[i, j]
            sig[r, c] = 0.5 + 0.5 * a / (1.0 + abs(a))


@overload(ctl.alloc)
def _alloc(spec, n_mavs, n_rows):
    if ctl.is_spec(spec, ElmanSpec):

        def impl(spec, n_mavs, n_rows):
            h = spec.n_hidden
            return (
                np.zeros((h, spec.n_in)),
                np.zeros((h, h)),
                np.zeros(h),
                np.zeros((2, h)),
                np.zeros(2),
                np.zeros((n_mavs, h)),
                np.zeros(h),
                np.zeros((spec.n_sig, h)),  # the signal neurons (K = 0: empty)
                np.zeros(spec.n_sig),
                np.zeros((n_rows, spec.n_sig)),  # the rows' signal outputs
            )

        return impl


@overload(ctl.prepare, inline="always")
def _prepare(spec, genome, state):
    if ctl.is_spec(spec, ElmanSpec):

        def impl(spec, genome, state):
            unpack(genome, spec.n_in, spec.n_hidden, state[0], state[1], state[2], state[3], state[4])
            state[5][:, :] = 0.0  # h(-1) = 0 for every MAV
            if spec.n_sig:
                unpack_signals(genome, spec.n_in, spec.n_hidden, spec.n_sig, state[7], state[8])

        return impl


@overload(ctl.step, inline="always")
def _step(spec, state, n_rows, row_mav, inp, out0, out1):
    if ctl.is_spec(spec, ElmanSpec):

        def impl(spec, state, n_rows, row_mav, inp, out0, out1):
            elman_rows(
                state[0],
                state[1],
                state[2],
                state[3],
                state[4],
                state[5],
                state[6],
                n_rows,
                row_mav,
                inp,
                out0,
                out1,
            )
            if spec.n_sig:
                signal_rows(state[7], state[8], state[5], n_rows, row_mav, state[9])

        return impl


@overload(ctl.read_signals, inline="always")
def _read_signals(spec, state, row, out):
    if ctl.is_spec(spec, ElmanSpec):

        def impl(spec, state, row, out):
            for c in range(spec.n_sig):
                out[c] = state[9][row, c]

        return impl
