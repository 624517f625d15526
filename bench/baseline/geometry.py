# Frozen copy of sitl/geometry.py as of commit a014901 (before issue 18): bench/world.py's baseline kernel, timed
# beside today's in one run. Not the model: edit sitl/ and evolve/, never this file.
"""The map as the fast world sees it: building edges in a uniform grid, and the exact geometric
primitives (ray vs segment, ray vs disc, segment vs segment) of ``docs/MODEL.md``.

The grid only chooses *which* edges to test; every test is exact, so a grid answer equals a
test against all edges. Each cell keeps two candidate lists (CSR arrays):
- sonar, per cell and per direction sector (16 sectors of 22.5 degrees): every edge that meets
  the region a ray of SONAR_RANGE_M can sweep from anywhere in the cell with a direction in the
  sector (widened by SECTOR_MARGIN_RAD, so the float rounding of a ray's sector never matters);
- move: every edge within MOVE_REACH_M of the cell, so a step of a MAV (2.24 m) or of an
  evader no faster than a MAV that starts in the cell can only cross one of them (a longer
  evader step is tested against every edge, see ``move_hits_building``);
- near: every edge within EVADER_CLEARANCE_MAX_M of the cell, so every edge nearer than an
  evader's clearance to a point of the cell is in it (``point_near_building``).
"""

import math
from typing import NamedTuple

import numpy as np
import shapely
from shapely.strtree import STRtree

from maps.jit import kernel
from maps.mapdata import MapData
from sitl.params import EVADER_CLEARANCE_MAX_M, SONAR_RANGE_M, STEP_LENGTH_M

CELL_M = 10.0  # grid cell side: small enough that a cell's sonar list stays short
N_SECTORS = 16  # direction sectors of the sonar lists (a ray only scans its own sector's list)
SECTOR_MARGIN_RAD = math.radians(1.0)  # each sector's list covers this much more on both sides
_TAN_22_5 = math.tan(math.radians(22.5))
_TAN_67_5 = math.tan(math.radians(67.5))
MOVE_REACH_M = STEP_LENGTH_M + 0.01  # a step never reaches farther than this from where it began
PARALLEL_EPS = 1e-12  # |cross| below this: parallel lines, no crossing (measure zero)


class MapGrid(NamedTuple):
    """Numba-friendly map geometry (a NamedTuple of scalars and arrays)."""

    width_m: float
    height_m: float
    diagonal_m: float
    origin_lat_deg: float
    origin_lon_deg: float
    cell_m: float
    nx: int
    ny: int
    edges: np.ndarray  # (M, 4) float64: x0, y0, x1, y1
    sonar_start: np.ndarray  # (nx*ny*N_SECTORS + 1,) int64, CSR offsets (key cell*N_SECTORS + sector)
    sonar_idx: np.ndarray  # int32 edge indices
    move_start: np.ndarray  # (nx*ny + 1,) int64
    move_idx: np.ndarray  # int32
    near_start: np.ndarray  # (nx*ny + 1,) int64
    near_idx: np.ndarray  # int32


def _csr_lists(tree: STRtree, n_cells: int, cells, distance_m: float) -> tuple[np.ndarray, np.ndarray]:
    if len(tree.geometries) == 0:
        return np.zeros(n_cells + 1, dtype=np.int64), np.zeros(0, dtype=np.int32)
    cell_i, edge_i = tree.query(cells, predicate="dwithin", distance=distance_m)
    order = np.lexsort((edge_i, cell_i))
    cell_i, edge_i = cell_i[order], edge_i[order]
    counts = np.bincount(cell_i, minlength=n_cells)
    start = np.zeros(n_cells + 1, dtype=np.int64)
    np.cumsum(counts, out=start[1:])
    return start, edge_i.astype(np.int32)


def _sector_regions(ix: np.ndarray, iy: np.ndarray, cell_m: float):
    """For every cell (in cell order) and sector: the convex region swept by rays of
    SONAR_RANGE_M from the cell with directions in the widened sector. It is the Minkowski sum
    of the cell square and the wedge; the wedge's arc is covered by two chords pushed out to
    radius R / cos(span / 4)."""
    width = 2.0 * math.pi / N_SECTORS
    span = width + 2.0 * SECTOR_MARGIN_RAD
    radius = SONAR_RANGE_M / math.cos(span / 4.0) + 0.01
    wedges = []
    for sct in range(N_SECTORS):
        a0 = sct * width - SECTOR_MARGIN_RAD
        pts = [(0.0, 0.0)] + [
            (radius * math.sin(a), radius * math.cos(a)) for a in (a0, a0 + span / 2, a0 + span)
        ]
        wedges.append(pts)
    corners = [(0.0, 0.0), (cell_m, 0.0), (cell_m, cell_m), (0.0, cell_m)]
    # The swept region of a sector has the same shape in every cell: build it once per sector
    # for the cell at the origin, then translate it to every cell.
    shapes = []
    for pts in wedges:
        hull = shapely.convex_hull(
            shapely.multipoints([(cx + px, cy + py) for cx, cy in corners for px, py in pts])
        )
        shapes.append(np.asarray(hull.exterior.coords))
    n_vertices = max(len(c) for c in shapes)
    # Pad each ring to the same length by repeating its closing vertex, so one array holds all.
    rings = np.stack([np.concatenate([c, np.repeat(c[-1:], n_vertices - len(c), axis=0)]) for c in shapes])
    base = np.stack([ix * cell_m, iy * cell_m], axis=1).astype(np.float64)  # (C, 2)
    coords = base[:, None, None, :] + rings[None, :, :, :]  # (C, S, V, 2)
    return shapely.polygons(coords.reshape(len(ix) * N_SECTORS, n_vertices, 2))


@kernel(inline=True)
def direction_sector(dx, dy):
    """Sector 0..N_SECTORS-1 of the compass direction of (dx, dy) (0 = north, clockwise), by
    comparisons (no atan2). A direction within rounding of a sector edge may land in either
    neighbour; the lists' SECTOR_MARGIN_RAD makes both right."""
    if dx >= 0.0:
        if dy >= 0.0:
            q, u, v = 0, dy, dx
        else:
            q, u, v = 1, dx, -dy
    elif dy < 0.0:
        q, u, v = 2, -dy, -dx
    else:
        q, u, v = 3, -dx, dy
    if v < u * _TAN_22_5:
        sub = 0
    elif v < u:
        sub = 1
    elif v < u * _TAN_67_5:
        sub = 2
    else:
        sub = 3
    return q * 4 + sub


def build_grid(map_data: MapData, cell_m: float = CELL_M) -> MapGrid:
    """Edges of ``map_data`` in a grid of ``cell_m`` cells (cell (ix, iy) has index iy*nx + ix).

    Building a grid costs seconds for a city map (the shapely queries behind its candidate
    lists), and one process builds an evaluator per map over and over (a sweep's runs, a report's
    fresh placements, the tests): the last ``GRID_CACHE_SIZE`` grids are kept, keyed by what the
    grid is made of (the map's ``content_sha256``, not its name or ``id()``), and the same grid
    object is handed out again. Nothing writes to a grid (the kernels only read it); its arrays
    are left writeable because numba types a read-only array differently and would compile (and
    cache) every kernel a second time for it."""
    key = (map_data.content_sha256, float(cell_m))
    grid = _GRIDS.pop(key, None)
    if grid is None:
        grid = _build_grid(map_data, cell_m)
    _GRIDS[key] = grid  # the most recently used last
    while len(_GRIDS) > GRID_CACHE_SIZE:
        del _GRIDS[next(iter(_GRIDS))]
    return grid


GRID_CACHE_SIZE = 8  # grids kept per process (a downtown grid is a few MB)
_GRIDS: dict[tuple[str, float], MapGrid] = {}


def _build_grid(map_data: MapData, cell_m: float) -> MapGrid:
    w, h = float(map_data.width_m), float(map_data.height_m)
    nx, ny = max(1, math.ceil(w / cell_m)), max(1, math.ceil(h / cell_m))
    edges = np.ascontiguousarray(map_data.building_edges(), dtype=np.float64)
    lines = shapely.linestrings(edges.reshape(-1, 2, 2)) if len(edges) else np.empty(0, dtype=object)
    tree = STRtree(lines)
    ix, iy = np.meshgrid(np.arange(nx), np.arange(ny))
    ix, iy = ix.ravel(), iy.ravel()
    cells = shapely.box(ix * cell_m, iy * cell_m, (ix + 1) * cell_m, (iy + 1) * cell_m)
    # A small margin on each list so that rounding in the query can never drop an edge.
    sonar_start, sonar_idx = _csr_lists(tree, nx * ny * N_SECTORS, _sector_regions(ix, iy, cell_m), 0.01)
    move_start, move_idx = _csr_lists(tree, nx * ny, cells, MOVE_REACH_M + 0.01)
    near_start, near_idx = _csr_lists(tree, nx * ny, cells, EVADER_CLEARANCE_MAX_M + 0.01)
    return MapGrid(
        width_m=w,
        height_m=h,
        diagonal_m=math.sqrt(w * w + h * h),
        origin_lat_deg=float(map_data.origin_lat_deg),
        origin_lon_deg=float(map_data.origin_lon_deg),
        cell_m=float(cell_m),
        nx=int(nx),
        ny=int(ny),
        edges=edges,
        sonar_start=sonar_start,
        sonar_idx=sonar_idx,
        move_start=move_start,
        move_idx=move_idx,
        near_start=near_start,
        near_idx=near_idx,
    )


@kernel(inline=True)
def cell_index(grid, x_m, y_m):
    """Index of the cell holding (x, y); points on or past the map edge use the nearest cell."""
    ix = int(x_m / grid.cell_m)
    iy = int(y_m / grid.cell_m)
    if ix < 0:
        ix = 0
    elif ix >= grid.nx:
        ix = grid.nx - 1
    if iy < 0:
        iy = 0
    elif iy >= grid.ny:
        iy = grid.ny - 1
    return iy * grid.nx + ix


@kernel(inline=True)
def ray_segment_t(px, py, dx, dy, ax, ay, bx, by):
    """Distance along the unit ray (p, d) to segment a-b, or inf if the ray misses it.

    The sign tests before each division reject most candidates without dividing; they are exact
    (a quotient's sign is its operands'), so the result is that of the plain formula."""
    ex = bx - ax
    ey = by - ay
    denom = dx * ey - dy * ex
    if abs(denom) < PARALLEL_EPS:
        return np.inf
    wx = ax - px
    wy = ay - py
    tn = wx * ey - wy * ex
    if tn != 0.0 and (tn < 0.0) != (denom < 0.0):
        return np.inf  # t < 0: behind the ray
    un = wx * dy - wy * dx
    if un != 0.0 and (un < 0.0) != (denom < 0.0):
        return np.inf  # u < 0
    if abs(un) > 2.0 * abs(denom):
        return np.inf  # u > 1 by far
    u = un / denom
    if u > 1.0:
        return np.inf
    return tn / denom


@kernel(inline=True)
def ray_disc_t(px, py, dx, dy, cx, cy, radius):
    """Distance along the unit ray (p, d) to a disc, 0 if p is inside it, inf if it misses."""
    mx = cx - px
    my = cy - py
    b = mx * dx + my * dy
    c2 = mx * mx + my * my - radius * radius
    if c2 <= 0.0:
        return 0.0
    disc = b * b - c2
    if disc < 0.0:
        return np.inf
    t = b - math.sqrt(disc)
    if t >= 0.0:
        return t
    return np.inf


@kernel(inline=True)
def beam_disc_t(px, py, dx, dy, cx, cy, radius, cos_half, sin_half):
    """Distance from p to the nearest point of a disc that lies inside a beam: the wedge of
    half-angle ``asin(sin_half)`` (< 90 degrees) around the unit axis d. 0 if p is inside the
    disc, inf if the disc misses the wedge. When the disc's centre is inside the wedge that
    point is the disc's nearest point (distance - radius); otherwise it lies on the wedge's
    edge ray on the disc's side, where the ray first enters the disc."""
    mx = cx - px
    my = cy - py
    d2 = mx * mx + my * my
    if d2 <= radius * radius:
        return 0.0
    dist = math.sqrt(d2)
    if mx * dx + my * dy >= dist * cos_half:
        return dist - radius
    # The edge ray toward the disc: the axis turned by the half-angle counter-clockwise (x east,
    # y north) when the disc lies counter-clockwise of the axis, clockwise otherwise.
    side = 1.0 if dx * my - dy * mx >= 0.0 else -1.0
    ex = dx * cos_half - side * dy * sin_half
    ey = side * dx * sin_half + dy * cos_half
    return ray_disc_t(px, py, ex, ey, cx, cy, radius)


@kernel(inline=True)
def segments_cross(px, py, qx, qy, ax, ay, bx, by):
    """True if the segment p-q meets the segment a-b (touching counts)."""
    rx = qx - px
    ry = qy - py
    ex = bx - ax
    ey = by - ay
    denom = rx * ey - ry * ex
    if abs(denom) < PARALLEL_EPS:
        return False
    wx = ax - px
    wy = ay - py
    t = (wx * ey - wy * ex) / denom
    u = (wx * ry - wy * rx) / denom
    return t >= 0.0 and t <= 1.0 and u >= 0.0 and u <= 1.0


@kernel(inline=True)
def move_hits_building(grid, px, py, qx, qy):
    """True if the step p -> q (p inside the map) crosses a building edge. A step of at most
    MOVE_REACH_M (every MAV step; an evader no faster than the MAVs) tests its cell's move list;
    a longer one (an evader with divisor < 1) could cross edges outside that list, so it tests
    every edge. Either way the answer is that of the test against all edges."""
    e = grid.edges
    rx = qx - px
    ry = qy - py
    if rx * rx + ry * ry > MOVE_REACH_M * MOVE_REACH_M:
        for j in range(e.shape[0]):
            if segments_cross(px, py, qx, qy, e[j, 0], e[j, 1], e[j, 2], e[j, 3]):
                return True
        return False
    c = cell_index(grid, px, py)
    for n in range(grid.move_start[c], grid.move_start[c + 1]):
        j = grid.move_idx[n]
        if segments_cross(px, py, qx, qy, e[j, 0], e[j, 1], e[j, 2], e[j, 3]):
            return True
    return False


@kernel(inline=True)
def point_segment_d2(px, py, ax, ay, bx, by):
    """Squared distance from p to the segment a-b (MODEL.md, "Evader clearance")."""
    vx = bx - ax
    vy = by - ay
    vv = vx * vx + vy * vy
    u = 0.0
    if vv > 0.0:
        u = ((px - ax) * vx + (py - ay) * vy) / vv
        if u < 0.0:
            u = 0.0
        elif u > 1.0:
            u = 1.0
    qx = ax + u * vx - px
    qy = ay + u * vy - py
    return qx * qx + qy * qy


@kernel(inline=True)
def point_near_building(grid, px, py, clearance_m):
    """True if p (inside the map) is strictly nearer than ``clearance_m`` (at most
    EVADER_CLEARANCE_MAX_M) to a building edge. Tests the cell's near list, which holds every
    edge within EVADER_CLEARANCE_MAX_M of the cell: the answer of the test against all edges."""
    e = grid.edges
    c2 = clearance_m * clearance_m
    c = cell_index(grid, px, py)
    for n in range(grid.near_start[c], grid.near_start[c + 1]):
        j = grid.near_idx[n]
        if point_segment_d2(px, py, e[j, 0], e[j, 1], e[j, 2], e[j, 3]) < c2:
            return True
    return False


@kernel(inline=True)
def _ray_buildings_t(grid, cell, sector, px, py, dx, dy):
    """Nearest building hit along one unit ray from p in cell ``cell`` whose direction lies in
    ``sector`` (to within SECTOR_MARGIN_RAD); inf where none."""
    key = cell * N_SECTORS + sector
    e = grid.edges
    idx = grid.sonar_idx
    t = np.inf
    for n in range(grid.sonar_start[key], grid.sonar_start[key + 1]):
        j = idx[n]
        t = min(t, ray_segment_t(px, py, dx, dy, e[j, 0], e[j, 1], e[j, 2], e[j, 3]))
    return t


@kernel(inline=True)
def heading_sector(heading_rad):
    """Sector of a compass heading in [0, 2*pi): a multiply instead of ``direction_sector``'s
    comparisons (whose branches the CPU cannot predict); the margin covers the rounding."""
    sct = int(heading_rad * (N_SECTORS / (2.0 * math.pi)))
    return sct if sct < N_SECTORS else N_SECTORS - 1


@kernel(inline=True)
def sonar_buildings_t(grid, px, py, s, c, h, front_sector=-1):
    """Nearest building hit (t0, t1, t2) along the left, front and right rays from p for the
    heading with sine s and cosine c (inf where none); h = sqrt(0.5); see MODEL.md.
    ``front_sector``: the heading's sector if the caller knows it (``heading_sector``), else -1.
    The left and right rays, 45 degrees = 2 sectors away, then use the sectors 2 either side."""
    cell = cell_index(grid, px, py)
    lx = (s - c) * h
    ly = (c + s) * h
    rx = (s + c) * h
    ry = (c - s) * h
    if front_sector < 0:
        t0 = _ray_buildings_t(grid, cell, direction_sector(lx, ly), px, py, lx, ly)
        t1 = _ray_buildings_t(grid, cell, direction_sector(s, c), px, py, s, c)
        t2 = _ray_buildings_t(grid, cell, direction_sector(rx, ry), px, py, rx, ry)
    else:
        t0 = _ray_buildings_t(grid, cell, (front_sector + N_SECTORS - 2) % N_SECTORS, px, py, lx, ly)
        t1 = _ray_buildings_t(grid, cell, front_sector, px, py, s, c)
        t2 = _ray_buildings_t(grid, cell, (front_sector + 2) % N_SECTORS, px, py, rx, ry)
    return t0, t1, t2


@kernel(inline=True)
def outside_rect(x_m, y_m, width_m, height_m, margin_m):
    """The one rule of where a point may be: False when (x, y) is at least ``margin_m`` inside the
    map's rectangle (on the line counts as inside). A MAV's own death at the edge (margin 0), the
    evader's free directions (its clearance) and target placement (``sitl.scenario``) use it."""
    return x_m < margin_m or x_m > width_m - margin_m or y_m < margin_m or y_m > height_m - margin_m
