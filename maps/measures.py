"""Measures of a map: how built up it is, and whether every part of its free space can be reached.

- ``built_up_fraction``: the area of the union of the buildings over the map's area (downtown
  0.494, defense 0.103, plain 0). "A generated map at least as dense as downtown" compares this.
- ``unreachable_pieces``: the free space where a MAV's body fits (points at least
  ``BODY_RADIUS_M`` from every building and from the map edge) falls into connected pieces; a
  piece that holds no start pose of any team the map defines is free space no MAV can ever
  reach (a closed courtyard, a pocket behind a gap narrower than the body). This is the limit of
  "every free grid cell is reachable from the start by a flood fill" as the cells shrink, computed
  exactly with shapely instead of on a raster. Pieces below ``SLIVER_M2`` are the round-off of
  the buffer where two walls stand exactly 2 x BODY_RADIUS_M apart, and are not counted.

The loader does not refuse a map with unreachable pieces (a hand-made map may wall off a
courtyard on purpose, though a target placed in it can never be caught): ``mav-gs map check``
reports them, and ``maps.generate`` never writes such a map.
"""

from __future__ import annotations

from shapely.geometry import Point, Polygon
from shapely.geometry.base import BaseGeometry

from maps.constants import COLLISION_DISTANCE_M, TEAM_SIZE
from maps.loader import buildings_union, free_space, start_poses_for
from maps.mapdata import MapData

BODY_RADIUS_M = COLLISION_DISTANCE_M / 2.0  # m: teammates collide closer than twice this
SLIVER_M2 = 0.01  # m², smaller pieces of the eroded free space are buffering round-off
_QUAD_SEGS = 16  # segments per quarter circle when shapely buffers


def built_up_fraction(m: MapData) -> float:
    """Area of the union of the buildings / area of the map rectangle, in [0, 1]."""
    if not m.buildings:
        return 0.0
    return float(buildings_union(m).area / (m.width_m * m.height_m))


def _pieces(geom: BaseGeometry) -> list[Polygon]:
    if geom.is_empty:
        return []
    return list(getattr(geom, "geoms", [geom]))


def start_points(m: MapData) -> list[Point]:
    """Every start pose of every team the map defines (the default 4-MAV corners included)."""
    sizes = sorted({TEAM_SIZE, *m.start_poses})
    return [Point(p.x_m, p.y_m) for n in sizes for p in start_poses_for(m, n)]


def unreachable_pieces(m: MapData, clearance_m: float = BODY_RADIUS_M) -> list[Polygon]:
    """The pieces of the free space at ``clearance_m`` (m) from buildings and the map edge that
    hold no start pose, largest first (see the module docstring). Empty when all of it is reachable."""
    flyable = free_space(m).buffer(-clearance_m, quad_segs=_QUAD_SEGS)
    starts = start_points(m)
    out = [
        piece
        for piece in _pieces(flyable)
        if piece.area >= SLIVER_M2 and not any(piece.distance(s) < 1e-9 for s in starts)
    ]
    return sorted(out, key=lambda p: (-p.area, p.centroid.x, p.centroid.y))


def unreachable_area_m2(m: MapData, clearance_m: float = BODY_RADIUS_M) -> float:
    """Total area (m²) of ``unreachable_pieces``: 0.0 when every free point a MAV fits in is reachable."""
    return float(sum(p.area for p in unreachable_pieces(m, clearance_m)))
