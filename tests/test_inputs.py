"""The network's inputs: the comparison-based bearing sector equals MODEL.md's atan2 formula.

``autopilot.inputs.bearing_sector`` skips atan2 unless a direction lies near a sector edge; its
docstring argues why the integer is always the exact formula's. These tests try to break that
argument where it is thinnest: directions crowded within a few margins of every sector edge,
hints as far from the wire heading as the wire allows (half a centidegree), on both sides,
and the world's real case (hint = true heading, heading = its wire round trip).
"""

import math

import numba as nb
import numpy as np

from autopilot.inputs import (
    BEARING_MARGIN,
    HEADING_HINT_RAD,
    bearing_sector,
    bearing_sector_exact,
    encode_inputs,
)
from maps.wire import heading_roundtrip_rad


@nb.njit(cache=False)
def _disagreements(headings, hint_offsets, angles, dists, use_roundtrip):
    """For every (heading, hint offset, direction) count the cases where the two sectors
    differ, and how many took the fast path (no fallback)."""
    bad = 0
    fast = 0
    for k in range(headings.shape[0]):
        h_true = headings[k] + hint_offsets[k]
        h_wire = heading_roundtrip_rad(h_true) if use_roundtrip else headings[k]
        s = math.sin(h_true)
        c = math.cos(h_true)
        dx = dists[k] * math.sin(angles[k])
        dy = dists[k] * math.cos(angles[k])
        a = bearing_sector(dx, dy, h_wire, s, c)
        e = bearing_sector_exact(dx, dy, h_wire)
        if a != e:
            bad += 1
        fwd = abs(dx * s + dy * c)
        right = abs(dx * c - dy * s)
        tol = BEARING_MARGIN * (fwd + right)
        g1 = right - fwd * math.tan(math.pi / 8.0)
        g3 = right * math.tan(math.pi / 8.0) - fwd
        if abs(g1) > tol and abs(g3) > tol:
            fast += 1
    return bad, fast


def _edge_crowded(rng, n, heading):
    """Directions at heading + (2m+1)·π/8 + u, u within a few margins of the edge."""
    m = rng.integers(0, 8, n)
    u = rng.uniform(-1.0, 1.0, n) * 5.0 * BEARING_MARGIN
    return heading + (2 * m + 1) * math.pi / 8.0 + u


def test_fast_sector_equals_exact_near_every_edge_with_worst_hints():
    rng = np.random.default_rng(20091)
    n = 2_000_000
    headings = (
        np.round(rng.uniform(0.0, 2 * math.pi, n) * 18000.0 / math.pi) * math.pi / 18000.0
    )  # wire values
    offsets = rng.choice([-1.0, 1.0], n) * HEADING_HINT_RAD * rng.uniform(0.9, 1.0, n)
    angles = _edge_crowded(rng, n, headings)
    dists = rng.uniform(0.0, 1000.0, n)
    bad, fast = _disagreements(headings, offsets, angles, dists, False)
    assert bad == 0
    # Most of these directions are within the margin and fall back, but not all: both paths ran.
    assert 0.05 * n < fast < 0.95 * n


def test_fast_sector_equals_exact_in_the_worlds_case():
    """Hint = true heading, heading = its wire round trip; uniform directions and distances from
    centimetres to the map's diagonal; the fast path must carry almost all calls."""
    rng = np.random.default_rng(7)
    n = 2_000_000
    headings = rng.uniform(0.0, 2 * math.pi, n)
    angles = np.where(rng.random(n) < 0.5, rng.uniform(-math.pi, math.pi, n), _edge_crowded(rng, n, headings))
    dists = 10.0 ** rng.uniform(-2.0, 3.0, n)
    bad, fast = _disagreements(headings, np.zeros(n), angles, dists, True)
    assert bad == 0
    assert fast > 0.25 * n


def test_sector_meaning_and_degenerate_cases():
    """0 ahead, 2 right, 4 behind, 6 left for a north-facing MAV; a target at the own position
    falls back to the formula (atan2(0, 0) = 0)."""
    for (dx, dy), want in (
        ((0.0, 10.0), 0),
        ((10.0, 10.0), 1),
        ((10.0, 0.0), 2),
        ((10.0, -10.0), 3),
        ((0.0, -10.0), 4),
        ((-10.0, -10.0), 5),
        ((-10.0, 0.0), 6),
        ((-10.0, 10.0), 7),
    ):
        assert bearing_sector(dx, dy, 0.0, 0.0, 1.0) == want == bearing_sector_exact(dx, dy, 0.0)
    for h in (0.0, 1.0, 3.0, 5.5):
        assert bearing_sector(0.0, 0.0, h, math.sin(h), math.cos(h)) == bearing_sector_exact(0.0, 0.0, h)


def test_encode_inputs_gray_codes_the_sector():
    """Target dead right of a north-facing MAV: sector 2, Gray code 3 -> bits (0, 1, 1)."""
    out = np.zeros(7)
    encode_inputs(100.0, 100.0, 0.0, 0.0, 1.0, 150.0, 100.0, 1500, 3001, 0, 1000.0, False, False, False, out)
    assert out[0] == 50.0 / 1000.0
    assert list(out[1:4]) == [0.0, 1.0, 1.0]
    assert list(out[4:7]) == [0.5, 0.0, 1.0]
