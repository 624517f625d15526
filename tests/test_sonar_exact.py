"""``sitl.world.sonar_ranges_m`` (grid-accelerated, closed-form) equals an exact ray cast done
another way, with shapely/GEOS, on random poses (fixed seeds) in every shipped map and in a
hand-built map whose building has a courtyard (a polygon hole).

Reference, per ray (left, front, right as MODEL.md's angle-addition directions):
- buildings: the segment p -> p + 40 d intersected with every building's boundary (exterior
  and holes, building by building, not their union); the range is the distance from p to the
  nearest intersection (GEOS overlay);
- discs (flying teammates and the target, radius BODY_RADIUS_M): with the perpendicular
  distance q of the centre from the ray and its projection a along it (GEOS distance and
  linear referencing), a hit at a - sqrt(1 - q^2) when q <= 1 (0 when p is inside the disc);
- kept if <= SONAR_RANGE_M.
Tolerances: ranges agree within 1e-6 m (GEOS rounds intersection points at about 1e-12 m);
``range_to_cm`` equals round_half_up(100 * reference) except where the reference lies within
1e-6 m of a half-centimetre boundary (or of the 30 m cut), where 1e-6 m of rounding could
legitimately decide either way; such rays are counted and must be rare.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import shapely
from shapely.geometry import LineString, MultiLineString, Point, Polygon, box

from maps.loader import load_map
from maps.mapdata import MapData
from maps.wire import range_to_cm
from sitl.geometry import build_grid
from sitl.params import BODY_RADIUS_M, SONAR_NO_HIT_CM, SONAR_RANGE_M
from sitl.state import episode_state
from sitl.world import sonar_ranges_m

TOL_M = 1e-6
H = math.sqrt(0.5)
REACH = 40.0  # reference ray length: longer than the range, so projections are not clamped


def courtyard_map() -> MapData:
    outer = [(60, 60), (140, 60), (140, 140), (60, 140)]
    hole = [(80, 80), (80, 120), (120, 120), (120, 80)]
    return MapData(
        name="courtyard",
        path=None,
        width_m=200.0,
        height_m=200.0,
        origin_lat_deg=47.4,
        origin_lon_deg=8.5,
        buildings=(Polygon(outer, [hole]), box(10, 150, 50, 190)),
    )


MAPS = {
    "plain": lambda: load_map("plain"),
    "downtown": lambda: load_map("downtown"),
    "defense": lambda: load_map("defense"),
    "courtyard": courtyard_map,
}


def ray_dirs(psi: float):
    s, c = math.sin(psi), math.cos(psi)
    return s, c, [((s - c) * H, (c + s) * H), (s, c), ((s + c) * H, (c - s) * H)]


def reference_range(p, d, walls, discs) -> float | None:
    px, py = p
    ray = LineString([(px, py), (px + REACH * d[0], py + REACH * d[1])])
    origin = Point(px, py)
    best = math.inf
    if walls is not None:
        hit = ray.intersection(walls)
        if not hit.is_empty:
            best = origin.distance(hit)
    for cx, cy in discs:
        centre = Point(cx, cy)
        if origin.distance(centre) <= BODY_RADIUS_M:
            best = 0.0
            continue
        q = ray.distance(centre)
        if q <= BODY_RADIUS_M:
            a = ray.project(centre)
            t = a - math.sqrt(BODY_RADIUS_M * BODY_RADIUS_M - q * q)
            if t >= 0.0:
                best = min(best, t)
    return best if best <= SONAR_RANGE_M else None


def sample_poses(m: MapData, rng: np.random.Generator, n: int):
    """Poses outside every building: 80% a few metres off a random building edge (heading
    roughly toward it), the rest uniform over the map; three teammates and the target within
    25 m of the pose (half of them within 57 degrees of the heading; one teammate sometimes
    within 1 m), each teammate flying or not."""
    edges = m.building_edges()
    blocked = shapely.union_all(list(m.buildings)) if m.buildings else None
    if blocked is not None:
        shapely.prepare(blocked)
    out = []
    while len(out) < n:
        if len(edges) and rng.random() < 0.8:
            x0, y0, x1, y1 = edges[rng.integers(len(edges))]
            u = rng.random()
            ex, ey = x0 + u * (x1 - x0), y0 + u * (y1 - y0)
            ang = rng.uniform(0, 2 * math.pi)
            r = rng.uniform(0.05, 25.0)
            x, y = ex + r * math.sin(ang), ey + r * math.cos(ang)
            psi = math.atan2(ex - x, ey - y) + rng.uniform(-1.2, 1.2)
        else:
            x, y = rng.uniform(0, m.width_m), rng.uniform(0, m.height_m)
            psi = rng.uniform(0, 2 * math.pi)
        if not (0.0 <= x <= m.width_m and 0.0 <= y <= m.height_m):
            continue
        if blocked is not None and blocked.intersects(Point(x, y)):
            continue
        psi = psi - 2 * math.pi * math.floor(psi / (2 * math.pi))
        others = []
        for j in range(4):  # three teammates, then the target
            near = j == 0 and rng.random() < 0.1
            rr = rng.uniform(0.0, 0.95) if near else rng.uniform(0.0, 25.0)
            aa = psi + rng.uniform(-1.0, 1.0) if rng.random() < 0.5 else rng.uniform(0, 2 * math.pi)
            others.append((x + rr * math.sin(aa), y + rr * math.cos(aa)))
        flying = [True] + [bool(rng.random() < 0.75) for _ in range(3)]
        out.append((x, y, psi, others, flying))
    return out


def sense(grid, xs, ys, sin_h, cos_h, flying, tx, ty):
    """MAV 0's three ranges (m) with the MAVs and the target at the given places."""
    st = episode_state(xs.shape[0])
    st.x_m[:], st.y_m[:], st.sin_h[:], st.cos_h[:], st.flying[:] = xs, ys, sin_h, cos_h, flying
    st.target_m[:] = tx, ty
    return sonar_ranges_m(grid, st, 0)


@pytest.mark.parametrize("map_name", list(MAPS))
def test_sonar_equals_exact_shapely_ray_cast(map_name):
    m = MAPS[map_name]()
    grid = build_grid(m)
    walls = (
        MultiLineString([ring.coords for poly in m.buildings for ring in (poly.exterior, *poly.interiors)])
        if m.buildings
        else None
    )
    rng = np.random.default_rng(sum(map(ord, map_name)))
    rays = hits = wall_hits = disc_hits = near_tie = 0
    worst = 0.0
    for x, y, psi, others, flying in sample_poses(m, rng, 300):
        # MAV 0 is the one sensing; MAVs 1..3 are the teammates, others[3] the target
        xs = np.array([x] + [o[0] for o in others[:3]])
        ys = np.array([y] + [o[1] for o in others[:3]])
        s, c, dirs = ray_dirs(psi)
        sin_h = np.array([s, 0.0, 0.0, 0.0])
        cos_h = np.array([c, 1.0, 1.0, 1.0])
        fl = np.array(flying, dtype=np.bool_)
        tx, ty = others[3]
        fast = sense(grid, xs, ys, sin_h, cos_h, fl, tx, ty)
        discs = [others[j] for j in range(3) if flying[j + 1]] + [others[3]]
        for k, d in enumerate(dirs):
            rays += 1
            ref = reference_range((x, y), d, walls, discs)
            ref_walls = reference_range((x, y), d, walls, [])
            where = f"{map_name}: pose ({x!r}, {y!r}, {psi!r}) ray {k}"
            if ref is not None and abs(ref - SONAR_RANGE_M) <= TOL_M:
                near_tie += 1
                continue
            if ref is None:
                assert fast[k] == math.inf, f"{where}: fast {fast[k]!r}, reference no hit"
                assert range_to_cm(fast[k]) == SONAR_NO_HIT_CM
                continue
            hits += 1
            wall_hits += ref_walls is not None and ref_walls == ref
            disc_hits += ref_walls is None or ref < ref_walls
            err = abs(fast[k] - ref)
            worst = max(worst, err)
            assert err <= TOL_M, f"{where}: fast {fast[k]!r}, reference {ref!r}"
            cm_ref = ref * 100.0
            if abs(cm_ref - math.floor(cm_ref) - 0.5) <= TOL_M * 100.0:
                near_tie += 1
                continue
            assert range_to_cm(fast[k]) == math.floor(cm_ref + 0.5), where
    print(
        f"{map_name}: {rays} rays, {hits} hits ({wall_hits} walls, {disc_hits} discs), "
        f"{near_tie} within 1e-6 m of a cm tie or the cut, worst |fast - exact| {worst:.2e} m"
    )
    assert near_tie <= rays // 100
    # most rays hit something: walls on the building maps, discs everywhere (the bounds sit
    # well below what these fixed seeds give, so they only catch a sampler that stopped aiming)
    assert hits >= (0.3 if map_name == "plain" else 0.5) * rays and disc_hits >= 0.2 * rays
    if map_name != "plain":
        assert wall_hits >= 0.25 * rays


def test_sonar_zero_inside_a_disc_and_blind_to_dead_teammates_and_the_map_edge():
    grid = build_grid(courtyard_map())
    xs, ys = np.array([5.0, 5.5, 5.0]), np.array([100.0, 100.0, 110.0])
    s, c = 0.0, 1.0  # north
    sin_h, cos_h = np.array([s, 0, 0.0]), np.array([c, 1, 1.0])
    # teammate 1 within 1 m: every ray starts inside its disc
    assert sense(grid, xs, ys, sin_h, cos_h, np.array([True, True, True]), 190.0, 10.0) == (
        0.0,
        0.0,
        0.0,
    )
    # dead teammates are not seen; the map edge 5 m to the west is not seen either
    r = sense(grid, xs, ys, sin_h, cos_h, np.array([True, False, False]), 190.0, 10.0)
    assert r == (math.inf, math.inf, math.inf)
    # teammate 2, 10 m straight ahead: front ray hits its disc at 9 m exactly
    r = sense(grid, xs, ys, sin_h, cos_h, np.array([True, False, True]), 190.0, 10.0)
    assert r[1] == 9.0 and r[0] == math.inf and r[2] == math.inf
    assert range_to_cm(r[1]) == 900
