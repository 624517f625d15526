"""The decorators for hot-path kernels of the world model, the network and the input encoding.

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
files of the kernels inlined into it nor of the constants frozen into it, so an edit to
``sitl/geometry.py`` or ``maps/constants.py`` would leave a stale ``evolve/evaluator.py`` kernel
in the cache. All kernels therefore cache into one directory (under $NUMBA_CACHE_DIR if set, else
~/.cache/mavswarm/numba) named by a digest of numba's version and of every file a kernel can
depend on (``KERNEL_SOURCES``): any edit to any of them starts a fresh cache. That list is not
kept by hand: at import, this module scans the project's packages for the *kernel modules* (those
that import a decorator from here at module level), then follows their module-level imports of
project modules, transitively, and adds this file. A new kernel module is thus digested the day
it is written; the price of the closure is that an edit to a module kernels only import from
(``maps/loader.py``, say) also recompiles. The scan reads the packages' sources as text (a few
milliseconds) and must run here, before any kernel is decorated: numba reads ``config.CACHE_DIR``
when a dispatcher is created.

Layers: this module sits in ``maps``, the bottom layer, and imports nothing of the project, so the
world model, the policy and evolution can all decorate kernels with it (``pyproject.toml``,
``[tool.importlinter]``).
"""

import hashlib
import os
import re
from pathlib import Path

import numba as nb

_ROOT = Path(__file__).resolve().parent.parent
PACKAGES = ("sitl", "autopilot", "evolve", "ground_station", "maps")
_PKG = "|".join(PACKAGES)
# Module-level (column 0) statements only: a kernel reads the globals of its own module. Each
# pattern starts with a literal newline (texts are searched with one prepended), which lets the
# regex engine skip ahead by substring search: ``^`` with re.M would try every position.
_USES_JIT = re.compile(rb"\n(?:from maps\.jit import|from maps import jit\b|import maps\.jit\b)")
_FROM_IMPORT = re.compile(rb"\nfrom ((?:" + _PKG.encode() + rb")(?:\.\w+)*) import (\([^)]*\)|[^\n]*)")
_PLAIN_IMPORT = re.compile(rb"\nimport ((?:" + _PKG.encode() + rb")(?:\.\w+)*)")
_NAME = re.compile(rb"\b(\w+)\b(?:\s+as\s+\w+)?")


def _module_file(module: str, files: dict[str, bytes]) -> str | None:
    """The file of ``module`` among ``files`` (``a.b`` -> ``a/b.py`` or ``a/b/__init__.py``)."""
    rel = module.replace(".", "/")
    for cand in (f"{rel}.py", f"{rel}/__init__.py"):
        if cand in files:
            return cand
    return None


def _project_imports(text: bytes, files: dict[str, bytes]) -> set[str]:
    """Those of ``files`` that ``text`` imports at module level (``from a import b`` may name the
    module ``a.b``)."""
    mods = [m.group(1).decode() for m in _PLAIN_IMPORT.finditer(text)]
    for m in _FROM_IMPORT.finditer(text):
        base = m.group(1).decode()
        names = re.sub(rb"#[^\n]*", b"", m.group(2))
        mods.append(base)
        mods.extend(f"{base}.{n.decode()}" for n in _NAME.findall(names))
    return {f for f in (_module_file(mod, files) for mod in mods) if f is not None}


def kernel_sources() -> tuple[str, ...]:
    """Every file a kernel can depend on, relative to the project root, sorted: this file, the
    kernel modules, and the project modules they import, transitively."""
    files = {}
    for pkg in PACKAGES:
        for dirpath, dirnames, names in os.walk(_ROOT / pkg):
            dirnames[:] = [d for d in dirnames if d != "__pycache__"]
            rel_dir = os.path.relpath(dirpath, _ROOT)
            for name in names:
                if name.endswith(".py"):
                    with open(os.path.join(dirpath, name), "rb") as fh:
                        files[f"{rel_dir}/{name}"] = b"\n" + fh.read()
    own = Path(__file__).resolve().relative_to(_ROOT).as_posix()
    todo = [own] + [rel for rel, text in files.items() if _USES_JIT.search(text)]
    seen: set[str] = set()
    while todo:
        rel = todo.pop()
        if rel not in seen:
            seen.add(rel)
            todo.extend(_project_imports(files[rel], files) - seen)
    return tuple(sorted(seen))


KERNEL_SOURCES = kernel_sources()


def _cache_dir() -> str:
    h = hashlib.sha256(nb.__version__.encode())
    for rel in KERNEL_SOURCES:
        h.update(rel.encode())
        h.update((_ROOT / rel).read_bytes())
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


def allocating_kernel(fn):
    """``numba.njit(cache=True)`` for a small helper called from Python that allocates (so it
    keeps reference counting): a controller's one-MAV alloc, prepare and step. Decorated here, not
    with numba directly, so that it caches into the digest directory whatever was imported first."""
    return nb.njit(cache=True)(fn)
