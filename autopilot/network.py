"""The evolved controller: a feed-forward network with one hidden layer (``docs/MODEL.md``).

Genome layout, neuron-major, so a neuron's bias and incoming weights are one contiguous slice:
  hidden neuron j (j = 0..H-1): [bias_j, w_j1 .. w_jI]          (I + 1 genes)
  output neuron k (k = 0, 1):   [bias_k, v_k1 .. v_kH]          (H + 1 genes)
7-15-2 (individual) has 152 genes, 9-18-2 (cooperative) 218. Output 0 steers, output 1 tags.
Every non-input neuron uses the rational sigmoid s(a) = 0.5 + 0.5 a / (1 + |a|): no exp, so the
result is the same bits on every machine and inside every SIMD width.

The batch evaluator and the onboard autopilot both call ``prepare`` once per genome and
``forward`` once per step: one network module for evolution and flight.
"""

from dataclasses import dataclass

import numpy as np

from sitl.jit import kernel
from sitl.params import MAX_TURN_RAD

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


def layout_for(cooperative: bool, n_hidden: int | None = None) -> Layout:
    base = LAYOUT_COOPERATIVE if cooperative else LAYOUT_INDIVIDUAL
    return base if n_hidden is None else Layout(base.n_in, int(n_hidden))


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
    n_in = w1t.shape[0]
    n_hidden = w1t.shape[1]
    for j in range(n_hidden):
        h[j] = b1[j]
    for i in range(n_in):
        xi = x[i]
        for j in range(n_hidden):
            h[j] += w1t[i, j] * xi
    for j in range(n_hidden):
        a = h[j]
        h[j] = 0.5 + 0.5 * a / (1.0 + abs(a))  # activation(), written out so that LLVM vectorizes it
    a0 = b2[0]
    a1 = b2[1]
    for j in range(n_hidden):  # both sums in one loop: two independent add chains run side by side
        a0 += w2[0, j] * h[j]
        a1 += w2[1, j] * h[j]
    return activation(a0), activation(a1)


@kernel(inline=True)
def decide(o0, o1):
    """(turn_rad for this step, positive = clockwise; tag fired) from the two outputs."""
    return (2.0 * o0 - 1.0) * MAX_TURN_RAD, o1 > 0.5


class Network:
    """A genome ready to fly, for Python callers (the autopilot process, tests)."""

    def __init__(self, genome: np.ndarray, layout: Layout):
        genome = np.ascontiguousarray(genome, dtype=np.float64)
        if genome.shape != (layout.genome_length,):
            raise ValueError(f"genome has {genome.size} genes; layout {layout.describe()} needs {layout.genome_length}")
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
        o0, o1 = self.outputs(x)
        turn, tag = decide(o0, o1)
        return float(turn), bool(tag)
