"""The one decorator for hot-path kernels of the world model, the network and the input encoding.

``kernel`` is ``numba.njit(cache=True)`` compiled without numba's reference counting
(``_nrt=False``). Why: every call that passes arrays (or the MapGrid tuple of arrays) to a
function that LLVM does not inline otherwise pays an atomic increment and decrement per array,
about 100 ns per call with this project's argument lists, more than the physics of a whole MAV
step. The price is that a kernel may not allocate: callers pass scratch arrays in.
``inline=True`` asks numba to inline at the IR level (for tiny scalar helpers).
"""

import numba as nb


def kernel(fn=None, *, inline: bool = False):
    def wrap(f):
        opts = {"cache": True, "_nrt": False}
        if inline:
            opts["inline"] = "always"
        return nb.njit(**opts)(f)

    return wrap(fn) if fn is not None else wrap
