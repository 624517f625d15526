"""Counter-based random numbers keyed by (seed, step, mav, stream): ``docs/MODEL.md``.

A draw depends only on its key, never on what was drawn before, so an episode sees the same
numbers in a batch of 10,000, alone in a SITL process, and on any number of threads.
"""

import numpy as np

from maps.jit import kernel

_GOLDEN = np.uint64(0x9E3779B97F4A7C15)
_K_STEP = np.uint64(0x632BE59BD9B4E019)
_K_MAV = np.uint64(0x8CB92BA72F3D8DD7)
_K_STREAM = np.uint64(0xD6E8FEB86659FD93)
_M1 = np.uint64(0xBF58476D1CE4E5B9)
_M2 = np.uint64(0x94D049BB133111EB)
_S30 = np.uint64(30)
_S27 = np.uint64(27)
_S31 = np.uint64(31)
_S11 = np.uint64(11)
_INV53 = 1.0 / 9007199254740992.0  # 2**-53


@kernel(inline=True)
def _mix(z):
    z = (z ^ (z >> _S30)) * _M1
    z = (z ^ (z >> _S27)) * _M2
    return z ^ (z >> _S31)


@kernel
def uniform01(seed, step, mav, stream):
    """A float64 in [0, 1) fixed by the key; all four arguments are non-negative integers."""
    h = _mix(np.uint64(seed) + _GOLDEN)
    h = _mix(h ^ (np.uint64(step) + _K_STEP))
    h = _mix(h ^ (np.uint64(mav) + _K_MAV))
    h = _mix(h ^ (np.uint64(stream) + _K_STREAM))
    return np.float64(h >> _S11) * _INV53
