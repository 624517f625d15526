"""The in-memory map: what ``maps.loader`` returns after validation, and what every side reads.

Geometry is in local metres (x east, y north, origin at the south-west corner); ``origin`` is
the geodetic point of (0, 0) used by ``maps.wire``. Headings are compass radians.
"""

import functools
import hashlib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import shapely
from shapely.geometry import Polygon


@dataclass(frozen=True)
class StartPose:
    x_m: float
    y_m: float
    heading_rad: float  # compass heading: 0 = north, clockwise positive


@dataclass(frozen=True)
class MapData:
    name: str
    path: Path | None
    width_m: float
    height_m: float
    origin_lat_deg: float
    origin_lon_deg: float
    buildings: tuple[Polygon, ...]
    enclosure: Polygon | None = None
    # Optional start poses per team size, from the file: {team size: (pose, ...)}.
    start_poses: dict[int, tuple[StartPose, ...]] = field(default_factory=dict)

    @functools.cached_property
    def content_sha256(self) -> str:
        """SHA-256 of everything the world reads of the map (size, origin, buildings, enclosure,
        start poses; not its name or path): a key for caches of what is built from a map, which
        an ``id()`` is not (a freed map's id is reused by the next one)."""
        h = hashlib.sha256(
            np.array(
                [self.width_m, self.height_m, self.origin_lat_deg, self.origin_lon_deg], dtype=np.float64
            ).tobytes()
        )
        for poly in self.buildings:
            h.update(b"building" + shapely.to_wkb(poly))
        if self.enclosure is not None:
            h.update(b"enclosure" + shapely.to_wkb(self.enclosure))
        for n in sorted(self.start_poses):
            h.update(repr((n, self.start_poses[n])).encode())
        return h.hexdigest()

    @property
    def diagonal_m(self) -> float:
        return float(np.sqrt(self.width_m * self.width_m + self.height_m * self.height_m))

    def building_edges(self) -> np.ndarray:
        """Every building boundary segment (exteriors and holes) as an (M, 4) float64 array of
        x0, y0, x1, y1 in metres, in file order: building by building, ring by ring."""
        rows = []
        for poly in self.buildings:
            for ring in (poly.exterior, *poly.interiors):
                c = np.asarray(ring.coords, dtype=np.float64)
                for i in range(len(c) - 1):
                    rows.append((c[i, 0], c[i, 1], c[i + 1, 0], c[i + 1, 1]))
        if not rows:
            return np.zeros((0, 4), dtype=np.float64)
        return np.asarray(rows, dtype=np.float64)
