"""Where an episode starts: the target's placement from the episode seed, and the MAVs' start
poses (``docs/MODEL.md``, "Episodes and target placement"). Plain Python with shapely: it runs
once per episode, outside the stepping kernels, and the SITL target process calls it too."""

import math

import numpy as np
import shapely
from shapely.geometry import Point
from shapely.ops import unary_union

from maps.loader import default_start_poses, start_poses_for
from maps.mapdata import MapData
from sitl.geometry import outside_rect
from sitl.params import STREAM_PLACE, TARGET_CLEARANCE_M
from sitl.rng import uniform01

MAX_PLACEMENT_ATTEMPTS = 1_000_000  # a validated map accepts a point long before this
CORNER_SPACING_M = 15.0  # extra MAVs at a corner line up this far apart toward the centre


def region_of_seed(map_data: MapData, seed: int) -> str:
    """'inside' (even seed) or 'outside' (odd seed) of the enclosure; 'anywhere' without one."""
    if map_data.enclosure is None:
        return "anywhere"
    return "inside" if int(seed) % 2 == 0 else "outside"


class _Placer:
    """Prepared shapely geometry of one map, reused over many placements."""

    def __init__(self, map_data: MapData):
        w, h = map_data.width_m, map_data.height_m
        blocked = unary_union(list(map_data.buildings)) if map_data.buildings else None
        self.blocked = blocked
        self.w, self.h = w, h
        if blocked is not None:
            shapely.prepare(blocked)
        self.enclosure = map_data.enclosure
        if self.enclosure is not None:
            shapely.prepare(self.enclosure)

    def accepts(self, x: float, y: float, region: str) -> bool:
        c = TARGET_CLEARANCE_M
        if outside_rect(x, y, self.w, self.h, c):
            return False
        p = Point(x, y)
        if region == "inside" and not self.enclosure.contains(p):
            return False
        if region == "outside" and self.enclosure.contains(p):  # MODEL.md: outside = not within
            return False
        if self.blocked is not None and self.blocked.distance(p) < c:
            return False
        return True


_PLACERS: dict[str, _Placer] = {}  # by MapData.content_sha256


def _placer(map_data: MapData) -> _Placer:
    key = map_data.content_sha256
    placer = _PLACERS.get(key)
    if placer is None:
        placer = _PLACERS[key] = _Placer(map_data)
    return placer


def place_target(map_data: MapData, seed: int) -> tuple[float, float]:
    """The target's start for episode ``seed``: rejection sampling keyed by (seed, attempt)."""
    placer = _placer(map_data)
    region = region_of_seed(map_data, seed)
    s = np.uint64(seed)
    for a in range(MAX_PLACEMENT_ATTEMPTS):
        x = uniform01(s, a, 0, STREAM_PLACE) * map_data.width_m
        y = uniform01(s, a, 1, STREAM_PLACE) * map_data.height_m
        if placer.accepts(x, y, region):
            return float(x), float(y)
    raise ValueError(f"map {map_data.name!r}: no free point for a target {region} the enclosure")


def default_starts(map_data: MapData, n: int = 4) -> np.ndarray:
    """Start poses (n, 3) of x_m, y_m, heading_rad. The map's own poses for a team of n if it has
    them, else for n = 4 the corners of ``maps.loader.default_start_poses``; for other n, MAV i
    starts at corner i mod 4 (SW, SE, NE, NW), moved CORNER_SPACING_M * (i // 4) along the
    diagonal toward the centre, heading to the centre."""
    if n in map_data.start_poses or n == 4:
        return np.array(
            [(p.x_m, p.y_m, p.heading_rad) for p in start_poses_for(map_data, n)], dtype=np.float64
        )
    corners = default_start_poses(map_data.width_m, map_data.height_m)
    w, h = map_data.width_m, map_data.height_m
    out = np.zeros((n, 3), dtype=np.float64)
    for i in range(n):
        c = corners[i % 4]
        ux, uy = w / 2 - c.x_m, h / 2 - c.y_m
        norm = math.sqrt(ux * ux + uy * uy)
        x = c.x_m + ux / norm * CORNER_SPACING_M * (i // 4)
        y = c.y_m + uy / norm * CORNER_SPACING_M * (i // 4)
        psi = math.atan2(w / 2 - x, h / 2 - y)
        out[i] = (x, y, psi - 2 * math.pi * math.floor(psi / (2 * math.pi)))
    return out
