"""The per-process grid cache of ``sitl.geometry.build_grid``: a map loaded twice gets the same
grid object, equal field for field to one built afresh; another map, or a map whose content
differs under the same name, gets its own; the cache holds at most GRID_CACHE_SIZE grids."""

from __future__ import annotations

import numpy as np

from maps.loader import load_map
from sitl import geometry
from sitl.geometry import _build_grid, build_grid
from tests.test_world_rules import make_map


def _same(a, b) -> bool:
    return all(
        np.array_equal(x, y) if isinstance(x, np.ndarray) else x == y for x, y in zip(a, b, strict=True)
    )


def test_same_content_same_grid_and_equal_to_a_fresh_build():
    a, b = build_grid(load_map("downtown")), build_grid(load_map("downtown"))
    assert a is b
    assert _same(a, _build_grid(load_map("downtown"), geometry.CELL_M))
    assert build_grid(load_map("defense")) is not a


def test_changed_content_under_the_same_name_is_a_new_grid():
    small, large = make_map(200, 200), make_map(300, 200)
    assert small.name == large.name
    assert build_grid(small).nx != build_grid(large).nx


def test_the_cache_is_bounded():
    for w in range(100, 100 + 10 * (geometry.GRID_CACHE_SIZE + 3), 10):
        build_grid(make_map(w, 100))
    assert len(geometry._GRIDS) == geometry.GRID_CACHE_SIZE
