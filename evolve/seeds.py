"""Episode seeds of an evolution run: one seed per (run seed, generation, test).

Every team of a generation is scored on the same tests, so a generation needs only ``tests``
seeds, and they are a pure function of (run_seed, generation, test): a counter-based hash, the
splitmix64 finaliser of ``sitl.rng`` chained over the three words with its own domain constant
(so no episode seed equals a world-draw key by construction). Nothing is drawn in sequence, so a
resumed run, ``mav-gs replay DIR --generation G --test T`` and a sweep on another machine see
the same seeds.

A seed fixes its target placement (``docs/MODEL.md``, "Episodes and target placement"): an even
seed places the target inside the map's enclosure and an odd one outside it. The low bit is
therefore set by the test index: tests ``0 .. ceil(tests/2) - 1`` are even (inside) and the rest
odd (outside), the paper's "twice inside, twice outside" for 4 tests and 6 + 6 for 12 (with an
odd count the extra test is inside). Seeds are kept below 2**63 so that they fit a signed
64-bit integer (JSON, CSV, ``--seed`` on the command line) unchanged.
"""

from __future__ import annotations

import numpy as np

_GOLDEN = np.uint64(0x9E3779B97F4A7C15)
_DOMAIN = np.uint64(0x5EED5EED0E7015ED)  # "episode seeds of evolution": keeps these hashes apart
_K_GENERATION = np.uint64(0x632BE59BD9B4E019)
_K_TEST = np.uint64(0x8CB92BA72F3D8DD7)
_M1 = np.uint64(0xBF58476D1CE4E5B9)
_M2 = np.uint64(0x94D049BB133111EB)
_MASK_63_EVEN = np.uint64((1 << 63) - 2)  # below 2**63, low bit cleared


def _mix(z: np.ndarray) -> np.ndarray:
    """splitmix64 finaliser on a uint64 array (wrapping arithmetic)."""
    z = (z ^ (z >> np.uint64(30))) * _M1
    z = (z ^ (z >> np.uint64(27))) * _M2
    return z ^ (z >> np.uint64(31))


def inside_tests(tests: int) -> int:
    """How many of ``tests`` tests are even-seeded (target inside the enclosure): ceil(tests / 2)."""
    return (int(tests) + 1) // 2


def episode_seeds(run_seed: int, generation: int, tests: int) -> np.ndarray:
    """The episode seeds of one generation, shape (tests,) uint64, each < 2**63.

    run_seed, generation >= 0 and tests >= 1 are integers. Test t's seed is even for
    t < ceil(tests/2) and odd after (inside / outside the enclosure).
    """
    for name, value, lo in (("run_seed", run_seed, 0), ("generation", generation, 0), ("tests", tests, 1)):
        if int(value) != value or value < lo:
            raise ValueError(f"{name} must be an integer >= {lo}, got {value!r}")
        if value >= 1 << 64:
            raise ValueError(f"{name} must be < 2**64, got {value!r}")
    test = np.arange(int(tests), dtype=np.uint64)
    with np.errstate(over="ignore"):
        h = _mix(np.full(int(tests), np.uint64(int(run_seed)) ^ _DOMAIN, dtype=np.uint64) + _GOLDEN)
        h = _mix(h ^ (np.uint64(int(generation)) + _K_GENERATION))
        h = _mix(h ^ (test + _K_TEST))
    odd = (np.arange(int(tests)) >= inside_tests(tests)).astype(np.uint64)
    return (h & _MASK_63_EVEN) | odd
