"""The one decorator for hot-path kernels of the world model, the network and the input encoding.

``kernel`` is ``numba.njit(cache=True)`` compiled without numba's reference counting
(``_nrt=False``). Why: every call that passes arrays (or the MapGrid tuple of arrays) to a
function that LLVM does not inline otherwise pays an atomic increment and decrement per array,
about 100 ns per call with this project's argument lists, more than the physics of a whole MAV
step. The price is that a kernel may not allocate: callers pass scratch arrays in.
``inline=True`` asks numba to inline at the IR level. Every function on the per-MAV-step path
is inlined into the batch kernel: a call that passes the MapGrid tuple copies about 400 bytes,
and removing those calls took 267 to 205 ns per agent-step (one thread, downtown). Kernels use
numpy's error model: a float division by zero gives inf instead of raising, which removes a
branch from every division (so LLVM can vectorize loops that divide); no kernel divides by a
value that can be zero.

Cache: numba's on-disk cache checks only the source file of the function it compiled, not the
files of the kernels inlined into it, so an edit to ``sitl/geometry.py`` would leave a stale
``evolve/evaluator.py`` kernel in the cache. All kernels therefore cache into a directory named
by a digest of every kernel source file (under $NUMBA_CACHE_DIR if set, else
~/.cache/mavswarm/numba): any edit to any of them starts a fresh cache.
"""

import hashlib
import os
from pathlib import Path

import numba as nb

_ROOT = Path(__file__).resolve().parent.parent
# sitl/settings.py defines WorldRules, the record the kernels read by field position.
KERNEL_SOURCES = ("sitl/jit.py", "sitl/params.py", "sitl/rng.py", "sitl/geometry.py", "sitl/settings.py",
                  "sitl/world.py", "maps/wire.py", "autopilot/inputs.py", "autopilot/controller.py", "autopilot/network.py",
                  "autopilot/elman.py", "evolve/evaluator.py")


def _cache_dir() -> str:
    h = hashlib.sha256(nb.__version__.encode())
    for rel in KERNEL_SOURCES:
        p = _ROOT / rel
        h.update(rel.encode())
        h.update(p.read_bytes() if p.exists() else b"")
    base = os.environ.get("NUMBA_CACHE_DIR") or str(Path.home() / ".cache" / "mavswarm" / "numba")
    return str(Path(base) / h.hexdigest()[:16])


CACHE_DIR = _cache_dir()
# Numba reads config.CACHE_DIR when a dispatcher is created, i.e. at decoration time, so every
# kernel decorated after this line caches into the digest directory.
nb.config.CACHE_DIR = CACHE_DIR


def kernel(fn=None, *, inline: bool = False):
    def wrap(f):
        opts = {"cache": True, "_nrt": False, "error_model": "numpy"}
        if inline:
            opts["inline"] = "always"
        return nb.njit(**opts)(f)

    return wrap(fn) if fn is not None else wrap


def parallel_kernel(fn):
    """``numba.njit(parallel=True, cache=True)`` for the batch loop (it allocates per-episode
    scratch, so it keeps reference counting)."""
    return nb.njit(parallel=True, cache=True)(fn)
