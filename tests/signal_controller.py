"""A scripted controller defined only in tests/, ``tests.signal_controller:Counter``: it sends its
step count and listens to its teammates (``autopilot.signals``), to check the channel by hand.

It has no genes that matter (genome: one unused gene). Step t of MAV i, with K signal channels:
  signal c sent:  min(t + i + 10 c, 255) / 255           (on the wire grid: the round trip keeps it)
  o_0 = 1/2 + heard_0 / 2 - heard_1 / 4                   (steering: heard_0 turns right, heard_1 left)
  o_1 = 0                                                 (never tags)
where heard_c is its input 7 + c (7 + c + 2 cooperative): what it hears on channel c."""

import numpy as np
from numba.extending import overload

from autopilot import controller as ctl

CounterSpec = ctl.spec_type("CounterSpec", ("n_in", "n_sig"), __name__)


def sent_value(step: int, mav: int, channel: int) -> float:
    """What MAV ``mav`` sends on ``channel`` at ``step`` (module docstring)."""
    return min(step + mav + 10 * channel, 255) / 255


def steering(heard: list[float]) -> float:
    """o_0 for what the MAV hears on each channel (module docstring)."""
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
        return CounterSpec(self.n_in, self.n_signals)


@overload(ctl.alloc)
def _alloc(spec, n_mavs, n_rows):
    if ctl.is_spec(spec, CounterSpec):

        def impl(spec, n_mavs, n_rows):
            return (np.zeros(n_mavs), np.zeros((n_rows, spec.n_sig)))  # steps taken per MAV, signals out

        return impl


@overload(ctl.prepare)
def _prepare(spec, genome, state):
    if ctl.is_spec(spec, CounterSpec):

        def impl(spec, genome, state):
            state[0][:] = 0.0

        return impl


@overload(ctl.step)
def _step(spec, state, n_rows, row_mav, inp, out0, out1):
    if ctl.is_spec(spec, CounterSpec):

        def impl(spec, state, n_rows, row_mav, inp, out0, out1):
            base = spec.n_in - spec.n_sig
            for r in range(n_rows):
                i = row_mav[r]
                h0 = inp[r, base] if spec.n_sig > 0 else 0.0
                h1 = inp[r, base + 1] if spec.n_sig > 1 else 0.0
                out0[r] = 0.5 + 0.5 * h0 - 0.25 * h1
                out1[r] = 0.0
                for c in range(spec.n_sig):
                    state[1][r, c] = min(state[0][i] + i + 10 * c, 255.0) / 255.0
                state[0][i] += 1.0

        return impl


@overload(ctl.read_signals)
def _read_signals(spec, state, row, out):
    if ctl.is_spec(spec, CounterSpec):

        def impl(spec, state, row, out):
            for c in range(spec.n_sig):
                out[c] = state[1][row, c]

        return impl
