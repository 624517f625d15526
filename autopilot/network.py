"""The paper's controller: a feed-forward network with one hidden layer (``docs/MODEL.md``),
registered as controller ``feedforward`` (``autopilot.controller``).

Genome layout, neuron-major, so a neuron's bias and incoming weights are one contiguous slice:
  hidden neuron j (j = 0..H-1): [bias_j, w_j1 .. w_jI]          (I + 1 genes)
  output neuron k (k = 0, 1):   [bias_k, v_k1 .. v_kH]          (H + 1 genes)
7-15-2 (individual) has 152 genes, 9-18-2 (cooperative) 218. Output 0 steers, output 1 tags.
With K signal channels (``autopilot.signals``) the net is (7 or 9 + K)-H-(2 + K): K more inputs
after the paper's, and K more output neurons after the tag's, laid out as the others; output
2 + c is signal c.
Every non-input neuron uses the rational sigmoid s(a) = 0.5 + 0.5 a / (1 + |a|): no exp, so the
result is the same bits on every machine and inside every SIMD width.

The batch evaluator and the onboard autopilot both run it through the controller interface
(``prepare`` once per genome, ``forward_team`` once per step): one network module for evolution
and flight.
"""

from dataclasses import dataclass

import numpy as np
from numba.extending import overload

from autopilot import controller as ctl
from autopilot.controller import TEAM_LANES
from autopilot.signals import signal_inputs
from maps.constants import MAX_TURN_RAD
from maps.jit import kernel

MODEL_VERSION = 1  # bump when the meaning of a genome changes (layout, activation, inputs)


@dataclass(frozen=True)
class Layout:
    n_in: int
    n_hidden: int
    n_out: int = 2

    @property
    def genome_length(self) -> int:
        return self.n_hidden * (self.n_in + 1) + self.n_out * (self.n_hidden + 1)

    def neuron_slices(self) -> np.ndarray:
        """(n_hidden + n_out, 2) int64 rows of [start, stop) into the genome, hidden first."""
        rows, at = [], 0
        for size, count in ((self.n_in + 1, self.n_hidden), (self.n_hidden + 1, self.n_out)):
            for _ in range(count):
                rows.append((at, at + size))
                at += size
        return np.asarray(rows, dtype=np.int64)

    def describe(self) -> str:
        return f"{self.n_in}-{self.n_hidden}-{self.n_out}"


LAYOUT_INDIVIDUAL = Layout(7, 15)
HIDDEN_PAD = 16  # hidden arrays are padded to a multiple of this many lanes (see ``padded_hidden``)
LAYOUT_COOPERATIVE = Layout(9, 18)


def layout_for(cooperative: bool, n_hidden: int | None = None, signals: int = 0) -> Layout:
    """The paper's layout of the mode (hidden neurons ``n_hidden`` if given), with ``signals``
    signal channels: as many more inputs and outputs."""
    base = LAYOUT_COOPERATIVE if cooperative else LAYOUT_INDIVIDUAL
    if n_hidden is None and not signals:
        return base
    hidden = base.n_hidden if n_hidden is None else int(n_hidden)
    return Layout(signal_inputs(base.n_in, signals), hidden, 2 + int(signals))


def padded_hidden(n_hidden: int) -> int:
    """Width of the hidden-layer arrays: n_hidden rounded up to a multiple of HIDDEN_PAD. LLVM
    vectorizes the hidden layer 16 lanes at a time; with 15 neurons and no padding every lane
    would run in the scalar remainder loop (measured: 3x slower). Padded neurons have zero
    weights and bias and zero outgoing weights, so they add exactly +0.0 to each output sum."""
    return -(-int(n_hidden) // HIDDEN_PAD) * HIDDEN_PAD


@kernel(inline=True)
def activation(a):
    return 0.5 + 0.5 * a / (1.0 + abs(a))


@kernel
def prepare(genome, n_in, n_hidden, w1t, b1, w2, b2):
    """Unpack a genome into the arrays ``forward`` reads: w1t (n_in, H) transposed so the
    hidden layer is accumulated input by input over a contiguous row, b1 (H,), w2 (2, H),
    b2 (2,), with H = padded_hidden(n_hidden) and zeros beyond n_hidden."""
    w1t[:, :] = 0.0
    b1[:] = 0.0
    w2[:, :] = 0.0
    at = 0
    for j in range(n_hidden):
        b1[j] = genome[at]
        for i in range(n_in):
            w1t[i, j] = genome[at + 1 + i]
        at += n_in + 1
    for k in range(2):
        b2[k] = genome[at]
        for j in range(n_hidden):
            w2[k, j] = genome[at + 1 + j]
        at += n_hidden + 1


@kernel(inline=True)
def forward(w1t, b1, w2, b2, x, h):
    """Outputs (o0, o1) for inputs x; h is scratch of the padded hidden width. Each
    pre-activation is bias + w1*x1 + w2*x2 + ... summed in that order (the oracle sums the same
    way; the padding adds +0.0 terms at the end of each output sum, which change no bit)."""
    hidden_layer(w1t, b1, x, h)
    n_hidden = w1t.shape[1]
    a0 = b2[0]
    a1 = b2[1]
    for j in range(n_hidden):  # both sums in one loop: two independent add chains run side by side
        a0 += w2[0, j] * h[j]
        a1 += w2[1, j] * h[j]
    return activation(a0), activation(a1)


def padded_team(n_mavs: int) -> int:
    """Rows of the scratch arrays of ``forward_team``: the team size rounded up to TEAM_LANES."""
    return ctl.padded_rows(n_mavs)


@kernel(inline=True)
def hidden_layer(w1t, b1, x, h):
    """h[j] = s(b1[j] + w1t[0, j]·x[0] + w1t[1, j]·x[1] + ...), summed left to right, for every
    (padded) hidden neuron j. For the paper's 7 and 9 inputs the sum is written out, so each
    neuron's sum stays in a register and LLVM vectorizes across neurons; any other input count
    takes the loop of ``forward``, whose sums run through memory (same bits, ~1.5x slower)."""
    n_in = w1t.shape[0]
    n_hidden = w1t.shape[1]
    if n_in == 7:
        x0, x1, x2, x3, x4, x5, x6 = x[0], x[1], x[2], x[3], x[4], x[5], x[6]
        for j in range(n_hidden):
            a = (
                b1[j]
                + w1t[0, j] * x0
                + w1t[1, j] * x1
                + w1t[2, j] * x2
                + w1t[3, j] * x3
                + w1t[4, j] * x4
                + w1t[5, j] * x5
                + w1t[6, j] * x6
            )
            h[j] = 0.5 + 0.5 * a / (1.0 + abs(a))
    elif n_in == 9:
        x0, x1, x2, x3, x4, x5, x6, x7, x8 = x[0], x[1], x[2], x[3], x[4], x[5], x[6], x[7], x[8]
        for j in range(n_hidden):
            a = (
                b1[j]
                + w1t[0, j] * x0
                + w1t[1, j] * x1
                + w1t[2, j] * x2
                + w1t[3, j] * x3
                + w1t[4, j] * x4
                + w1t[5, j] * x5
                + w1t[6, j] * x6
                + w1t[7, j] * x7
                + w1t[8, j] * x8
            )
            h[j] = 0.5 + 0.5 * a / (1.0 + abs(a))
    else:
        for j in range(n_hidden):
            h[j] = b1[j]
        for i in range(n_in):
            xi = x[i]
            for j in range(n_hidden):
                h[j] += w1t[i, j] * xi
        for j in range(n_hidden):
            a = h[j]
            h[j] = 0.5 + 0.5 * a / (1.0 + abs(a))


@kernel(inline=True)
def forward_team(w1t, b1, w2, b2, n_hidden, n_rows, inp, hm, out0, out1):
    """``forward`` for several MAVs at once: rows 0 .. n_rows-1 of inp (M, n_in) hold one MAV's
    inputs each; their outputs go to out0[m], out1[m]. hm (M, H) is scratch whose rows must hold
    finite numbers (zeros at first): M is a multiple of TEAM_LANES and the output sums run over
    whole blocks of TEAM_LANES rows, the rows past n_rows included (their outputs are unused).

    Each MAV's outputs are ``forward``'s bits: the hidden layer is the same sums, and each output
    sum is bias + Σ_j w_j h_j in the same order. What differs is what runs side by side: in
    ``forward`` each output sum is one chain of dependent adds; here the chains of four MAVs and
    both outputs (eight) advance together. The output sums stop at the real ``n_hidden``: the
    padded neurons only add +0.0 at the end, which changes no bit except -0.0 into +0.0, and
    s(-0.0) = s(+0.0)."""
    for m in range(n_rows):
        hidden_layer(w1t, b1, inp[m], hm[m])
    for mb in range(0, n_rows, TEAM_LANES):
        p0 = b2[0]
        p1 = p0
        p2 = p0
        p3 = p0
        q0 = b2[1]
        q1 = q0
        q2 = q0
        q3 = q0
        for j in range(n_hidden):
            v = w2[0, j]
            u = w2[1, j]
            h0 = hm[mb, j]
            h1 = hm[mb + 1, j]
            h2 = hm[mb + 2, j]
            h3 = hm[mb + 3, j]
            p0 += v * h0
            p1 += v * h1
            p2 += v * h2
            p3 += v * h3
            q0 += u * h0
            q1 += u * h1
            q2 += u * h2
            q3 += u * h3
        out0[mb] = activation(p0)
        out0[mb + 1] = activation(p1)
        out0[mb + 2] = activation(p2)
        out0[mb + 3] = activation(p3)
        out1[mb] = activation(q0)
        out1[mb + 1] = activation(q1)
        out1[mb + 2] = activation(q2)
        out1[mb + 3] = activation(q3)


@kernel(inline=True)
def decide(o0, o1):
    """(turn_rad for this step, positive = clockwise; tag output high) from the two outputs."""
    return (2.0 * o0 - 1.0) * MAX_TURN_RAD, o1 > 0.5


# How the tag output fires (experiment key network.tag_trigger, stored in genome files):
# "level", whenever it is high, is our reading of the paper; "rising" (it fires when it *turns*
# to 1) is the other reading, shipped as variants of B and C.
TAG_TRIGGERS = ("level", "rising")


@kernel(inline=True)
def tag_fires(high, prev_high, rising):
    """Whether the tag fires this step. level: whenever the output is high. rising: only when it
    turns high, high now and low at this MAV's previous step; a flight's first step counts its
    previous output as high, so under rising no MAV can tag at step 0 (its output must first be
    low)."""
    return high and not (rising and prev_high)


class Network:
    """A genome ready to fly, for Python callers (the autopilot process, tests)."""

    def __init__(self, genome: np.ndarray, layout: Layout):
        genome = np.ascontiguousarray(genome, dtype=np.float64)
        if genome.shape != (layout.genome_length,):
            raise ValueError(
                f"genome has {genome.size} genes; layout {layout.describe()} needs {layout.genome_length}"
            )
        self.layout = layout
        hp = padded_hidden(layout.n_hidden)
        self.w1t = np.zeros((layout.n_in, hp))
        self.b1 = np.zeros(hp)
        self.w2 = np.zeros((2, hp))
        self.b2 = np.zeros(2)
        self._h = np.zeros(hp)
        prepare(genome, layout.n_in, layout.n_hidden, self.w1t, self.b1, self.w2, self.b2)

    def outputs(self, x: np.ndarray) -> tuple[float, float]:
        return forward(self.w1t, self.b1, self.w2, self.b2, np.asarray(x, dtype=np.float64), self._h)

    def decide(self, x: np.ndarray) -> tuple[float, bool]:
        """(turn_rad, tag output high); whether the tag fires also needs ``tag_fires``."""
        o0, o1 = self.outputs(x)
        turn, tag = decide(o0, o1)
        return float(turn), bool(tag)


# ---------------------------------------------------------------- the controller "feedforward"
FeedForwardSpec = ctl.spec_type("FeedForwardSpec", ("n_in", "n_hidden", "h_pad", "n_sig"), __name__)


@kernel
def prepare_signals(genome, n_in, n_hidden, n_sig, w3, b3):
    """The signal neurons' bias b3 (K,) and weights w3 (K, H padded) from the genome: the output
    neurons after the tag's (module docstring)."""
    at = n_hidden * (n_in + 1) + 2 * (n_hidden + 1)
    for c in range(n_sig):
        b3[c] = genome[at]
        for j in range(n_hidden):
            w3[c, j] = genome[at + 1 + j]
        at += n_hidden + 1


@kernel(inline=True)
def signal_layer(w3, b3, n_hidden, n_rows, hm, sig):
    """sig[m, c] = s(b3[c] + w3[c, 0]·h_0 + ... ) from the hidden values hm[m] that
    ``forward_team`` left for row m."""
    for m in range(n_rows):
        for c in range(b3.shape[0]):
            a = b3[c]
            for j in range(n_hidden):
                a += w3[c, j] * hm[m, j]
            sig[m, c] = activation(a)


@ctl.register
class FeedForward(ctl.Controller):
    """The paper's net (7-15-2, or 9-18-2 cooperative): no memory from step to step; with K
    signals, K more inputs and outputs."""

    name = "feedforward"
    SIGNALS = True

    @property
    def layout(self) -> Layout:
        return Layout(self.n_in, self.n_hidden, self.n_out)

    @property
    def genome_length(self) -> int:
        return self.layout.genome_length

    def neuron_slices(self) -> np.ndarray:
        return self.layout.neuron_slices()

    @property
    def spec(self):
        return FeedForwardSpec(self.n_in, self.n_hidden, padded_hidden(self.n_hidden), self.n_signals)


@overload(ctl.alloc)
def _ff_alloc(spec, n_mavs, n_rows):
    if ctl.is_spec(spec, FeedForwardSpec):

        def impl(spec, n_mavs, n_rows):
            # w1t, b1, w2, b2 (see prepare) and forward_team's hidden scratch (zeros: finite);
            # the signal neurons' w3, b3 and the rows' signal outputs (K = 0: empty)
            return (
                np.zeros((spec.n_in, spec.h_pad)),
                np.zeros(spec.h_pad),
                np.zeros((2, spec.h_pad)),
                np.zeros(2),
                np.zeros((n_rows, spec.h_pad)),
                np.zeros((spec.n_sig, spec.h_pad)),
                np.zeros(spec.n_sig),
                np.zeros((n_rows, spec.n_sig)),
            )

        return impl


@overload(ctl.prepare, inline="always")
def _ff_prepare(spec, genome, state):
    if ctl.is_spec(spec, FeedForwardSpec):

        def impl(spec, genome, state):
            prepare(genome, spec.n_in, spec.n_hidden, state[0], state[1], state[2], state[3])
            if spec.n_sig:
                prepare_signals(genome, spec.n_in, spec.n_hidden, spec.n_sig, state[5], state[6])

        return impl


@overload(ctl.step, inline="always")
def _ff_step(spec, state, n_rows, row_mav, inp, out0, out1):
    if ctl.is_spec(spec, FeedForwardSpec):

        def impl(spec, state, n_rows, row_mav, inp, out0, out1):
            forward_team(
                state[0], state[1], state[2], state[3], spec.n_hidden, n_rows, inp, state[4], out0, out1
            )
            if spec.n_sig:
                signal_layer(state[5], state[6], spec.n_hidden, n_rows, state[4], state[7])

        return impl


@overload(ctl.read_signals, inline="always")
def _ff_read_signals(spec, state, row, out):
    if ctl.is_spec(spec, FeedForwardSpec):

        def impl(spec, state, row, out):
            for c in range(spec.n_sig):
                out[c] = state[7][row, c]

        return impl
