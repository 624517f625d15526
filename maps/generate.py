"""Random city maps: a seeded generator of street-grid cities that pass every rule of the loader.

``city_text(CityParams(seed=7))`` is the GeoJSON text of one map; the same parameters and seed
give the same bytes on every machine (the only random source is ``random.Random(seed).random()``,
whose sequence Python keeps stable, and every coordinate is rounded before it is written).
``mav-gs map generate`` writes such files; ``docs/maps.md`` shows them.

How a city is laid out, in metres (x east, y north, origin at the south-west corner):

1. A street grid. Along each axis, between ``edge_m`` margins (a street along the map edge), the
   span is cut into n blocks and n - 1 streets, n = round((span + street) / (block + street)) at
   least 1. Each street is ``street_m`` times (1 + u * jitter), u uniform in [-1, 1], never
   narrower than ``MIN_STREET_M``; the blocks share what is left, in proportions drawn the same way.
2. Lots. A block is cut along its longer side into round(side / ``lot_m``) lots (at least 1) and,
   when its shorter side holds two lots, once along that side too, cut positions jittered. Every
   lot therefore touches a street. A lot's building fills it, sharing walls with its neighbours,
   and is set back from each street it faces by up to ``SETBACK_MAX_M`` (half the time), so the
   frontage varies as between real buildings. No two buildings of a block leave a gap between
   them: no alley narrower than a street, no closed pocket.
3. The enclosure. The block nearest the map centre becomes a ring of walls (a fifth of its
   shorter side deep, 10 to 30 m) around an enclosed courtyard, with one to three entrances 10 to
   16 m wide on different sides (the loader asks for a passage at least 6 m wide). Without an
   enclosure (``enclosure=False``) it is a block like the others.
4. Coverage. In a random order of the lots, a lot's building is swapped for its plaza (nothing,
   or half the time a tower: a rectangle turned by up to ``rotate_deg``, standing at least
   ``MIN_GAP_M`` from the lot's edges) whenever the swap brings the built-up fraction
   (``maps.measures.built_up_fraction``) closer to ``coverage``. The result is within
   ``COVERAGE_TOLERANCE`` of it, or the parameters are refused.

Every map is then parsed by ``maps.loader.parse_map`` (all its rules) and checked by
``maps.measures.unreachable_pieces`` (every free point a MAV fits in is reachable from the start
poses); one that fails either is never returned. Bad parameters raise ``GenerateError``, naming
the parameter (``param``) in one line.
"""

from __future__ import annotations

import math
import random
from dataclasses import asdict, dataclass

from shapely.geometry import Point, Polygon, box

from maps.constants import START_INSET_M
from maps.loader import ENTRY_HALF_WIDTH_M, START_CLEARANCE_M, MapError, default_start_poses, parse_map
from maps.make_maps import feature, map_text, rotated_rect
from maps.mapdata import MapData
from maps.measures import built_up_fraction, unreachable_pieces

SEED_MAX = (1 << 63) - 1  # seeds fit a signed 64-bit integer, as episode seeds do
SIZE_MIN_M, SIZE_MAX_M = 100.0, 4000.0  # map sides; the paper's maps are 600-760 m
MIN_STREET_M = 2.0 * ENTRY_HALF_WIDTH_M  # m, the narrowest passage the loader expects a MAV to fly
MIN_GAP_M = MIN_STREET_M  # m, a plaza's tower stands at least this far from the lot's edges
MIN_BLOCK_M = 20.0  # m, the smallest block side the grid may leave
MIN_BUILDING_M = 8.0  # m, setbacks leave a building at least this deep
SETBACK_MAX_M = 8.0  # m, the deepest setback from a street
EDGE_MIN_M = START_INSET_M + START_CLEARANCE_M  # m: a corner start pose keeps its clearance
RING_DEPTH_M = (10.0, 30.0)  # m, the enclosure ring's wall depth, least and most
START_CLEAR_M = 50.0  # m, no building stands this close to a default start pose (as in downtown)
COURTYARD_MIN_M = 20.0  # m, least side of the enclosed courtyard (target space inside it)
ENTRANCE_M = (10.0, 16.0)  # m, entrance widths into the courtyard
TOWER_CHANCE = 0.5  # of a plaza holding a tower
SETBACK_CHANCE = 0.5  # of a street side being set back
COVERAGE_TOLERANCE = 0.01  # |built-up fraction - coverage| the result keeps within
DEFAULT_ORIGIN = (47.3769, 8.5417)  # lat, lon degrees of the south-west corner
_GRID_ROUND = 1  # decimals of grid positions (0.1 m): shared walls are exact


class GenerateError(ValueError):
    """Parameters no city can be made from; ``param`` names the parameter, the message says why."""

    user_facing = True

    def __init__(self, param: str, message: str):
        super().__init__(f"{param}: {message}")
        self.param = param
        self.reason = message


@dataclass(frozen=True)
class CityParams:
    """The parameters of one city (units in the names; ``jitter`` and ``coverage`` are fractions)."""

    seed: int
    width_m: float = 710.0  # the paper's downtown size
    height_m: float = 760.0
    block_m: float = 110.0  # side of a city block, before jitter
    street_m: float = 25.0  # street width, before jitter
    lot_m: float = 45.0  # side of a lot (one building) along a block, before jitter
    coverage: float = 0.5  # built-up fraction to reach (downtown: 0.494)
    jitter: float = 0.2  # relative spread of blocks, streets and lot cuts, in [0, 0.5]
    rotate_deg: float = 30.0  # towers on plazas turn by up to this, either way
    edge_m: float = 16.0  # street along the map edge (between the edge and the first blocks)
    enclosure: bool = True  # a walled courtyard near the centre (half the targets go inside)
    origin_lat_deg: float = DEFAULT_ORIGIN[0]
    origin_lon_deg: float = DEFAULT_ORIGIN[1]

    @property
    def name(self) -> str:
        """The map's name (and file stem): ``city-<seed>``."""
        return f"city-{self.seed}"


def file_name(params: CityParams) -> str:
    return f"{params.name}.geojson"


# ---------------------------------------------------------------------------------------------
# Checks


def _range(param: str, value: float, lo: float, hi: float, unit: str = "") -> None:
    if not (isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)):
        raise GenerateError(param, f"must be a number, got {value!r}")
    if not lo <= value <= hi:
        raise GenerateError(param, f"must be in [{lo:g}, {hi:g}]{unit}, got {value:g}")


def check_params(p: CityParams) -> None:
    """Refuse parameters out of range (``GenerateError`` naming the first bad one)."""
    if isinstance(p.seed, bool) or not isinstance(p.seed, int) or not 0 <= p.seed <= SEED_MAX:
        raise GenerateError("seed", f"must be an integer in [0, 2**63 - 1], got {p.seed!r}")
    _range("width_m", p.width_m, SIZE_MIN_M, SIZE_MAX_M, " m")
    _range("height_m", p.height_m, SIZE_MIN_M, SIZE_MAX_M, " m")
    _range("edge_m", p.edge_m, EDGE_MIN_M, min(p.width_m, p.height_m) / 4.0, " m")
    _range("street_m", p.street_m, MIN_STREET_M, 200.0, " m")
    _range("block_m", p.block_m, MIN_BLOCK_M, SIZE_MAX_M, " m")
    _range("lot_m", p.lot_m, MIN_BUILDING_M + SETBACK_MAX_M, SIZE_MAX_M, " m")
    _range("coverage", p.coverage, 0.0, 0.95)
    _range("jitter", p.jitter, 0.0, 0.5)
    _range("rotate_deg", p.rotate_deg, 0.0, 45.0, " degrees")
    _range("origin_lat_deg", p.origin_lat_deg, -89.0, 89.0, " degrees")
    _range("origin_lon_deg", p.origin_lon_deg, -180.0, 180.0, " degrees")


# ---------------------------------------------------------------------------------------------
# Layout


class _Draw:
    """Uniform draws from one seeded stream (only ``random()``, whose sequence Python keeps)."""

    def __init__(self, seed: int):
        self._rng = random.Random(seed)

    def uniform(self, lo: float, hi: float) -> float:
        return lo + (hi - lo) * self._rng.random()

    def spread(self, jitter: float) -> float:
        """1 + u * jitter, u uniform in [-1, 1]."""
        return 1.0 + jitter * (2.0 * self._rng.random() - 1.0)

    def chance(self, p: float) -> bool:
        return self._rng.random() < p

    def index(self, n: int) -> int:
        return min(n - 1, int(self._rng.random() * n))

    def order(self, n: int) -> list[int]:
        """A random permutation of range(n) (Fisher-Yates on ``index``)."""
        out = list(range(n))
        for i in range(n - 1, 0, -1):
            j = self.index(i + 1)
            out[i], out[j] = out[j], out[i]
        return out


def _axis(draw: _Draw, p: CityParams, span_m: float, param: str) -> list[tuple[float, float]]:
    """The blocks (start, end) along one axis of length ``span_m``, west to east or south to north."""
    inner = span_m - 2.0 * p.edge_m
    n = max(1, round((inner + p.street_m) / (p.block_m + p.street_m)))
    streets = [
        round(max(MIN_STREET_M, p.street_m * draw.spread(p.jitter)), _GRID_ROUND) for _ in range(n - 1)
    ]
    weights = [draw.spread(p.jitter) for _ in range(n)]
    room = inner - sum(streets)
    if room / n < MIN_BLOCK_M:
        raise GenerateError(param, f"{span_m:g} m leaves blocks under {MIN_BLOCK_M:g} m between its streets")
    out, at = [], p.edge_m
    for i, w in enumerate(weights):
        end = span_m - p.edge_m if i == n - 1 else at + room * w / sum(weights)
        a, b = round(at, _GRID_ROUND), round(end, _GRID_ROUND)
        if b - a < MIN_BLOCK_M:
            raise GenerateError(param, f"{span_m:g} m leaves a block under {MIN_BLOCK_M:g} m (lower jitter)")
        out.append((a, b))
        at = round(b + (streets[i] if i < n - 1 else 0.0), _GRID_ROUND)  # streets keep their rounded width
    return out


def _cuts(draw: _Draw, lo: float, hi: float, pieces: int, jitter: float) -> list[float]:
    """lo, the inner cut positions, hi: ``pieces`` parts of about equal length, jittered."""
    step = (hi - lo) / pieces
    inner = [
        round(lo + step * k + 0.5 * step * (draw.spread(jitter) - 1.0), _GRID_ROUND) for k in range(1, pieces)
    ]
    return [lo, *inner, hi]


@dataclass
class _Lot:
    """One lot: its building when built, its plaza (None or a tower) otherwise."""

    label: str
    building: Polygon
    plaza: Polygon | None
    built: bool = True
    fixed: bool = False  # left open for the start poses: never built, never swapped


def _setback(draw: _Draw, faces_street: bool, room_m: float) -> float:
    if not faces_street or not draw.chance(SETBACK_CHANCE):
        return 0.0
    return round(draw.uniform(0.0, min(SETBACK_MAX_M, max(0.0, room_m))), _GRID_ROUND)


def _tower(draw: _Draw, p: CityParams, x0: float, y0: float, x1: float, y1: float) -> Polygon | None:
    """A rectangle turned by up to rotate_deg, centred in the lot, MIN_GAP_M from its edges."""
    reach = min(x1 - x0, y1 - y0) / 2.0 - MIN_GAP_M  # the tower's half-diagonal at most
    if not draw.chance(TOWER_CHANCE) or reach < MIN_BUILDING_M / math.sqrt(2.0):
        return None
    aspect = draw.uniform(1.0, 1.6)
    half_diag = reach * draw.uniform(0.7, 0.98)  # 2 % off: the 0.01 m rounding of corners keeps MIN_GAP_M
    w = 2.0 * half_diag * aspect / math.hypot(aspect, 1.0)
    h = 2.0 * half_diag / math.hypot(aspect, 1.0)
    if draw.chance(0.5):
        w, h = h, w
    deg = draw.uniform(-p.rotate_deg, p.rotate_deg) if p.rotate_deg > 0 else 0.0
    return rotated_rect((x0 + x1) / 2.0, (y0 + y1) / 2.0, w, h, deg)


def _block_lots(draw: _Draw, p: CityParams, c: int, r: int, block: tuple[float, ...]) -> list[_Lot]:
    x0, y0, x1, y1 = block
    starts = [Point(q.x_m, q.y_m) for q in default_start_poses(p.width_m, p.height_m)]
    long_x = (x1 - x0) >= (y1 - y0)
    long_side, short_side = (x1 - x0, y1 - y0) if long_x else (y1 - y0, x1 - x0)
    n_long = max(1, round(long_side / p.lot_m))
    n_short = 2 if round(short_side / p.lot_m) >= 2 else 1
    nx, ny = (n_long, n_short) if long_x else (n_short, n_long)
    xs, ys = _cuts(draw, x0, x1, nx, p.jitter), _cuts(draw, y0, y1, ny, p.jitter)
    lots = []
    for j in range(ny):
        for i in range(nx):
            a, b, s, n = xs[i], xs[i + 1], ys[j], ys[j + 1]
            room_x, room_y = (b - a - MIN_BUILDING_M) / 2.0, (n - s - MIN_BUILDING_M) / 2.0
            south = _setback(draw, j == 0, room_y)
            north = _setback(draw, j == ny - 1, room_y)
            west = _setback(draw, i == 0, room_x)
            east = _setback(draw, i == nx - 1, room_x)
            building = box(a + west, s + south, b - east, n - north)
            lot = _Lot(f"b{c}-{r}-{len(lots)}", building, _tower(draw, p, a, s, b, n))
            if any(box(a, s, b, n).distance(pt) < START_CLEAR_M for pt in starts):
                lot.built, lot.plaza, lot.fixed = False, None, True
            lots.append(lot)
    return lots


def _ring(draw: _Draw, block: tuple[float, ...]) -> tuple[list[tuple[str, Polygon]], Polygon]:
    """The walls around a courtyard in ``block`` and the courtyard, with 1-3 entrances."""
    x0, y0, x1, y1 = block
    depth = round(min(RING_DEPTH_M[1], max(RING_DEPTH_M[0], min(x1 - x0, y1 - y0) / 5.0)), _GRID_ROUND)
    ex0, ey0, ex1, ey1 = x0 + depth, y0 + depth, x1 - depth, y1 - depth
    if min(ex1 - ex0, ey1 - ey0) < COURTYARD_MIN_M:
        raise GenerateError(
            "block_m",
            f"the centre block ({x1 - x0:g} x {y1 - y0:g} m) is too small for an enclosure "
            f"(a courtyard of {COURTYARD_MIN_M:g} m inside walls {depth:g} m deep): raise it, or leave the enclosure out",
        )
    sides = draw.order(4)[: 1 + draw.index(3)]  # 0 south, 1 east, 2 north, 3 west

    def gap(lo: float, hi: float) -> tuple[float, float]:
        width = min(draw.uniform(*ENTRANCE_M), hi - lo - 2.0)
        at = round(draw.uniform(lo + 1.0, hi - 1.0 - width), _GRID_ROUND)
        return at, round(at + width, _GRID_ROUND)

    walls: list[tuple[str, Polygon]] = []

    def wall(name: str, side: int, along_x: bool, lo: float, hi: float, a: float, b: float) -> None:
        """A wall spanning lo..hi along its side, a..b across it, split at its entrance if any."""
        spans = [(lo, hi)]
        if side in sides:
            g0, g1 = gap(ex0, ex1) if along_x else gap(ey0, ey1)
            spans = [(lo, g0), (g1, hi)]
        for k, (u, v) in enumerate(spans):
            walls.append((f"ring-{name}{k}", box(u, a, v, b) if along_x else box(a, u, b, v)))

    wall("s", 0, True, x0, x1, y0, ey0)
    wall("e", 1, False, ey0, ey1, ex1, x1)
    wall("n", 2, True, x0, x1, ey1, y1)
    wall("w", 3, False, ey0, ey1, x0, ex0)
    return walls, box(ex0, ey0, ex1, ey1)


def _layout(p: CityParams) -> tuple[list[tuple[str, Polygon]], Polygon | None]:
    """The buildings (id, polygon) in file order and the enclosure of the city ``p``."""
    draw = _Draw(p.seed)
    cols = _axis(draw, p, p.width_m, "width_m")
    rows = _axis(draw, p, p.height_m, "height_m")
    blocks = [(c, r, (x0, y0, x1, y1)) for r, (y0, y1) in enumerate(rows) for c, (x0, x1) in enumerate(cols)]
    ring_at = None
    if p.enclosure:
        cx, cy = p.width_m / 2.0, p.height_m / 2.0
        ring_at = min(
            range(len(blocks)),
            key=lambda k: math.hypot(
                (blocks[k][2][0] + blocks[k][2][2]) / 2 - cx, (blocks[k][2][1] + blocks[k][2][3]) / 2 - cy
            ),
        )
    walls: list[tuple[str, Polygon]] = []
    courtyard = None
    lots: list[_Lot] = []
    for k, (c, r, block) in enumerate(blocks):
        if k == ring_at:
            walls, courtyard = _ring(draw, block)
        else:
            lots += _block_lots(draw, p, c, r, block)
    _meet_coverage(draw, p, lots, sum(w.area for _, w in walls))
    out: list[tuple[str, Polygon]] = []
    for lot in lots:
        if lot.built:
            out.append((lot.label, lot.building))
        elif lot.plaza is not None:
            out.append((lot.label.replace("b", "t", 1), lot.plaza))
    return out + walls, courtyard


def _meet_coverage(draw: _Draw, p: CityParams, lots: list[_Lot], fixed_m2: float) -> None:
    """Swap lots for their plazas, in a random order, while it brings the built-up area closer
    to ``coverage``; refuse a coverage left farther off than COVERAGE_TOLERANCE."""
    area = p.width_m * p.height_m
    free = [lot for lot in lots if not lot.fixed]
    most = fixed_m2 + sum(lot.building.area for lot in free)
    least = fixed_m2 + sum(lot.plaza.area for lot in free if lot.plaza is not None)
    built, want = most, p.coverage * area
    for k in draw.order(len(free)):
        lot = free[k]
        after = built - lot.building.area + (lot.plaza.area if lot.plaza is not None else 0.0)
        if abs(after - want) < abs(built - want):
            lot.built, built = False, after
    if abs(built / area - p.coverage) > COVERAGE_TOLERANCE:
        raise GenerateError(
            "coverage",
            f"{p.coverage:g} cannot be met within {COVERAGE_TOLERANCE:g} by these blocks, streets and lots: "
            f"this city's built-up fraction lies between {least / area:.3f} and "
            f"{most / area:.3f}",
        )


# ---------------------------------------------------------------------------------------------
# The map


def _num(v: float) -> float | int:
    return int(v) if float(v) == int(v) else float(v)


def city_text(p: CityParams) -> str:
    """The GeoJSON text of the city ``p``: validated by the loader, every free point reachable,
    built-up fraction within COVERAGE_TOLERANCE of ``p.coverage``. Raises ``GenerateError``."""
    check_params(p)
    buildings, courtyard = _layout(p)
    features = [feature("building", fid, poly) for fid, poly in buildings]
    if courtyard is not None:
        features.append(feature("enclosure", "courtyard", courtyard))
    generator = {k: _num(v) if isinstance(v, float) else v for k, v in asdict(p).items()}
    text = map_text(
        p.name,
        (_num(p.width_m), _num(p.height_m)),
        (p.origin_lat_deg, p.origin_lon_deg),
        features,
        extra={"generator": generator},
    )
    m = _checked(text, p)
    got = built_up_fraction(m)
    if abs(got - p.coverage) > COVERAGE_TOLERANCE:  # rounding moved it (a tiny map)
        raise GenerateError("coverage", f"{p.coverage:g} came out as {got:.3f} on a map this small")
    return text


def _checked(text: str, p: CityParams) -> MapData:
    try:
        m = parse_map(text)
    except MapError as exc:
        raise GenerateError(
            "seed", f"{p.seed}: the city breaks a map rule ({exc}); try other parameters"
        ) from None
    pockets = unreachable_pieces(m)
    if pockets:
        c = pockets[0].centroid
        raise GenerateError(
            "seed",
            f"{p.seed}: free space near ({c.x:.0f}, {c.y:.0f}) m cannot be reached; try other parameters",
        )
    return m


def city_map(p: CityParams) -> MapData:
    """The city ``p`` as the loader returns it (``path`` None)."""
    return parse_map(city_text(p))
