"""Map files: finding, parsing, validating and caching them (``maps/*.geojson`` → ``MapData``).

This module owns the map file format (``docs/file-formats.md``, "Maps") and every rule a map
must meet before the world model may fly on it. A file that breaks a rule is refused with a
``MapError`` whose one-line message names the file, the feature (index in ``features`` and its
id, if it has one) and the problem.

Format: a GeoJSON FeatureCollection in local metres (x east, y north, origin at the south-west
corner). Top-level ``properties``: ``name`` (str), ``size`` [width_m, height_m], ``origin``
[lat_deg, lon_deg], and optionally ``start_poses`` {"N": [[x_m, y_m, heading_deg], ...]} for a
team of N (compass degrees: 0 = north, clockwise). Other top-level properties are ignored.
Features are Polygons with ``properties.kind`` = "building" or "enclosure" (at most one) and an
optional ``properties.id``. Buildings may touch or overlap; they are treated as their union.

The rules, and the choices made where the world contract (``docs/MODEL.md``) is silent:

- Free space is the map rectangle minus the buildings. Target space is the part of it at least
  TARGET_CLEARANCE_M from every building and from the map edge; its part within the enclosure
  and its part outside must each have at least MIN_TARGET_AREA_M2 (25 m²), because a target is
  placed inside the enclosure on even seeds and outside it on odd ones.
- Start poses (the file's, and the default corner starts of a 4-MAV team when the file gives
  none for 4) must lie strictly inside the map and at least START_CLEARANCE_M (2 m, the teammate
  collision distance) from every building.
- "An enclosure a MAV can enter": the free space is eroded by ENTRY_HALF_WIDTH_M = 3 m, which
  also keeps the path 3 m off the map edge. The enclosure is enterable if a connected piece of
  the eroded free space that touches a start point of the 4-MAV team overlaps the enclosure by
  more than a sliver (ENTRY_MIN_OVERLAP_M2). Why 3 m: a MAV's turning circle has a radius of
  2.24 m / 20° ≈ 6.4 m, so turning inside a gap would need about 13 m, but flying straight
  through one needs only its body and some margin; a 6 m wide passage (twice the 1 m body
  radius plus 2 m either side) is the narrowest gap a network can be expected to thread. The
  erosion test is only about reach: it does not say the gap is easy.
  The enclosure polygon should be the free area that the buildings ring (flush with their walls,
  closed by straight lines across the entrances); a polygon drawn past the ring into the street
  would be called enterable however closed the ring is.

``load_map`` caches results per resolved path, modification time and size, so the same file is
parsed once however many world objects build acceleration grids from it. The returned
``MapData`` is shared between callers: treat it (and its ``start_poses`` dict) as read-only.
"""

from __future__ import annotations

import functools
import json
import math
import re
from pathlib import Path
from typing import Any

from shapely import get_num_coordinates
from shapely.geometry import LineString, Point, Polygon, box
from shapely.geometry.base import BaseGeometry
from shapely.ops import linemerge, unary_union
from shapely.validation import explain_validity

from maps.constants import COLLISION_DISTANCE_M, START_INSET_M, TARGET_CLEARANCE_M, TEAM_SIZE
from maps.mapdata import MapData, StartPose

MAPS_DIR = Path(__file__).resolve().parent  # where the packaged maps live
MAP_SUFFIX = ".geojson"

MIN_TARGET_AREA_M2 = 25.0  # m², least target space inside and outside the enclosure
START_CLEARANCE_M = COLLISION_DISTANCE_M  # m, least distance from a start pose to any building
ENTRY_HALF_WIDTH_M = 3.0  # m, half the narrowest passage a MAV is expected to fly through
ENTRY_MIN_OVERLAP_M2 = 1.0  # m², overlap with the enclosure that counts as "entered"
_BUFFER_QUAD_SEGS = 16  # segments per quarter circle when shapely buffers
_SLIVER_M = 0.5  # m, an enclosure boundary gap shorter than this is not an entrance

KINDS = ("building", "enclosure")
_BARE_NAME = re.compile(r"^[A-Za-z0-9_-]+$")


class MapError(ValueError):
    """A map that cannot be found or breaks a rule; the message is one line for the user."""

    user_facing = True


# ---------------------------------------------------------------------------------------------
# Finding and loading


def list_maps() -> list[str]:
    """Names of the packaged maps (``maps/<name>.geojson``), sorted."""
    return sorted(p.stem for p in MAPS_DIR.glob(f"*{MAP_SUFFIX}") if p.is_file())


def resolve_map_path(name_or_path: str | Path) -> Path:
    """The file a map argument means: a bare name (letters, digits, ``_``, ``-``; no dot or
    slash) given as a str is a packaged map; anything else, and every ``Path``, is a file path."""
    if isinstance(name_or_path, str) and _BARE_NAME.match(name_or_path):
        path = MAPS_DIR / f"{name_or_path}{MAP_SUFFIX}"
        if not path.is_file():
            known = ", ".join(list_maps()) or "none"
            raise MapError(
                f"unknown map {name_or_path!r} (packaged maps: {known}); give a file path to load a file"
            )
        return path
    path = Path(name_or_path).expanduser()
    if not path.is_file():
        raise MapError(f"{path}: no such map file")
    return path.resolve()


def load_map(name_or_path: str | Path) -> MapData:
    """Load and validate a map: a packaged map by bare name (``"downtown"``) or a file by path.
    Raises ``MapError`` if the file is missing or breaks a rule. Cached per resolved path, mtime
    and size; the result is shared, do not mutate it."""
    path = resolve_map_path(name_or_path)
    try:
        st = path.stat()
    except OSError as exc:
        raise MapError(f"{path}: cannot read map file: {exc.strerror}") from None
    return _load_cached(str(path), st.st_mtime_ns, st.st_size)


@functools.lru_cache(maxsize=64)
def _load_cached(path_str: str, mtime_ns: int, size: int) -> MapData:
    del mtime_ns, size  # part of the cache key only
    path = Path(path_str)
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise MapError(f"{path}: cannot read map file: {exc}") from None
    return parse_map(text, path)


def parse_map(text: str, path: Path | None = None) -> MapData:
    """Parse and validate map text (``path`` only names the source in messages and in the
    result). Raises ``MapError``."""
    where = str(path) if path is not None else "<map>"
    try:
        doc = json.loads(text)
    except json.JSONDecodeError as exc:
        raise MapError(
            f"{where}: not valid JSON: {exc.msg} at line {exc.lineno} column {exc.colno}"
        ) from None
    m, building_labels, enclosure_label = _build(doc, where, path)
    validate(m, where, building_labels, enclosure_label)
    return m


# ---------------------------------------------------------------------------------------------
# Parsing: structure and types


def _is_number(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def _feature_label(i: int, feature: Any) -> str:
    fid = None
    if isinstance(feature, dict):
        props = feature.get("properties")
        if isinstance(props, dict) and props.get("id") is not None:
            fid = props["id"]
        elif feature.get("id") is not None:
            fid = feature["id"]
    return f"feature {i}" + (f" (id {fid!r})" if fid is not None else "")


def _build(doc: Any, where: str, path: Path | None) -> tuple[MapData, list[str], str]:
    """The MapData of a parsed document, with the labels of its buildings and enclosure."""
    if not isinstance(doc, dict) or doc.get("type") != "FeatureCollection":
        raise MapError(
            f'{where}: not a GeoJSON FeatureCollection (top-level "type" must be "FeatureCollection")'
        )
    features = doc.get("features")
    if not isinstance(features, list):
        raise MapError(f'{where}: "features" must be a list')
    props = doc.get("properties")
    if not isinstance(props, dict):
        raise MapError(f'{where}: missing top-level "properties" (name, size, origin)')

    name = props.get("name")
    if not isinstance(name, str) or not name.strip():
        raise MapError(f"{where}: properties.name must be a non-empty string")
    size = props.get("size")
    if not (isinstance(size, list) and len(size) == 2 and all(_is_number(v) and v > 0 for v in size)):
        raise MapError(
            f"{where}: properties.size must be [width_m, height_m], two positive numbers (got {size!r})"
        )
    width_m, height_m = float(size[0]), float(size[1])
    if min(width_m, height_m) <= 2.0 * START_INSET_M:
        raise MapError(
            f"{where}: properties.size {size!r} is too small: both sides must exceed {2 * START_INSET_M:g} m"
        )
    origin = props.get("origin")
    if not (isinstance(origin, list) and len(origin) == 2 and all(_is_number(v) for v in origin)):
        raise MapError(f"{where}: properties.origin must be [lat_deg, lon_deg], two numbers (got {origin!r})")
    lat, lon = float(origin[0]), float(origin[1])
    if not (-90.0 < lat < 90.0 and -180.0 <= lon <= 180.0):
        raise MapError(
            f"{where}: properties.origin {origin!r} out of range (lat strictly between -90 and 90, lon in [-180, 180])"
        )

    buildings: list[Polygon] = []
    building_labels: list[str] = []
    enclosure: Polygon | None = None
    enclosure_label = ""
    for i, feature in enumerate(features):
        label = _feature_label(i, feature)
        kind, poly = _parse_feature(feature, f"{where}: {label}")
        if kind == "building":
            buildings.append(poly)
            building_labels.append(label)
        elif enclosure is not None:
            raise MapError(f"{where}: {label}: more than one enclosure (the first is {enclosure_label})")
        else:
            enclosure, enclosure_label = poly, label

    start_poses = _parse_start_poses(props.get("start_poses"), where)
    m = MapData(
        name=name,
        path=path,
        width_m=width_m,
        height_m=height_m,
        origin_lat_deg=lat,
        origin_lon_deg=lon,
        buildings=tuple(buildings),
        enclosure=enclosure,
        start_poses=start_poses,
    )
    return m, building_labels, enclosure_label


def _parse_feature(feature: Any, where: str) -> tuple[str, Polygon]:
    if not isinstance(feature, dict) or feature.get("type") != "Feature":
        raise MapError(f"{where}: not a GeoJSON Feature")
    props = feature.get("properties")
    kind = props.get("kind") if isinstance(props, dict) else None
    if kind not in KINDS:
        raise MapError(
            f'{where}: unknown feature kind {kind!r} (properties.kind must be "building" or "enclosure")'
        )
    geom = feature.get("geometry")
    gtype = geom.get("type") if isinstance(geom, dict) else None
    if gtype != "Polygon":
        raise MapError(f"{where}: geometry must be a Polygon (got {gtype or type(geom).__name__!s})")
    rings = geom.get("coordinates")
    if not isinstance(rings, list) or not rings:
        raise MapError(f"{where}: Polygon coordinates must be a non-empty list of rings")
    parsed: list[list[tuple[float, float]]] = []
    for r, ring in enumerate(rings):
        ring_name = "exterior ring" if r == 0 else f"hole {r}"
        if not isinstance(ring, list):
            raise MapError(f"{where}: {ring_name} must be a list of [x, y] positions")
        pts = []
        for v, pos in enumerate(ring):
            if not (isinstance(pos, list) and len(pos) == 2 and all(_is_number(c) for c in pos)):
                raise MapError(
                    f"{where}: {ring_name} vertex {v} must be [x_m, y_m], two numbers (got {pos!r})"
                )
            pts.append((float(pos[0]), float(pos[1])))
        if len(set(pts)) < 3:
            raise MapError(f"{where}: {ring_name} has fewer than 3 distinct vertices")
        parsed.append(pts)
    poly = Polygon(parsed[0], parsed[1:])
    if not poly.is_valid:
        raise MapError(f"{where}: invalid polygon: {explain_validity(poly)}")
    return kind, poly


def _parse_start_poses(raw: Any, where: str) -> dict[int, tuple[StartPose, ...]]:
    if raw is None:
        return {}
    if not isinstance(raw, dict):
        raise MapError(
            f'{where}: properties.start_poses must be an object {{"N": [[x_m, y_m, heading_deg], ...]}}'
        )
    out: dict[int, tuple[StartPose, ...]] = {}
    for key, poses in raw.items():
        label = f"properties.start_poses[{key!r}]"
        if not (isinstance(key, str) and key.isdigit() and int(key) > 0):
            raise MapError(f"{where}: {label}: the key must be a team size, a positive integer")
        n = int(key)
        if not (isinstance(poses, list) and len(poses) == n):
            raise MapError(f"{where}: {label}: must be a list of exactly {n} poses [x_m, y_m, heading_deg]")
        row = []
        for j, pose in enumerate(poses):
            if not (isinstance(pose, list) and len(pose) == 3 and all(_is_number(c) for c in pose)):
                raise MapError(
                    f"{where}: {label} pose {j} must be [x_m, y_m, heading_deg], three numbers (got {pose!r})"
                )
            heading_rad = math.radians(float(pose[2]) % 360.0)
            row.append(StartPose(float(pose[0]), float(pose[1]), heading_rad))
        out[n] = tuple(row)
    return dict(sorted(out.items()))


# ---------------------------------------------------------------------------------------------
# Geometry helpers (also used by the CLI and by tests)


def map_rect(m: MapData) -> Polygon:
    """The map rectangle [0, W] x [0, H], metres."""
    return box(0.0, 0.0, m.width_m, m.height_m)


def buildings_union(m: MapData) -> BaseGeometry:
    """All buildings as one geometry (empty if there are none)."""
    return unary_union(m.buildings) if m.buildings else Polygon()


def free_space(m: MapData) -> BaseGeometry:
    """Map rectangle minus buildings: where a MAV can be."""
    return map_rect(m).difference(buildings_union(m))


def target_space(m: MapData) -> tuple[BaseGeometry, BaseGeometry]:
    """(inside, outside): free points at least TARGET_CLEARANCE_M from every building and the map
    edge, within the enclosure and not within it. Without an enclosure inside is empty."""
    c = TARGET_CLEARANCE_M
    clear = box(c, c, m.width_m - c, m.height_m - c)
    if m.buildings:
        clear = clear.difference(buildings_union(m).buffer(c, quad_segs=_BUFFER_QUAD_SEGS))
    if m.enclosure is None:
        return Polygon(), clear
    return clear.intersection(m.enclosure), clear.difference(m.enclosure)


def default_start_poses(width_m: float, height_m: float) -> tuple[StartPose, ...]:
    """The 4-MAV corner starts of ``docs/MODEL.md``: START_INSET_M in from each corner (SW, SE,
    NE, NW), each heading to the map centre: psi = atan2(W/2 - x, H/2 - y), kept in [0, 2*pi)."""
    i = START_INSET_M
    corners = ((i, i), (width_m - i, i), (width_m - i, height_m - i), (i, height_m - i))
    return tuple(StartPose(x, y, _to_centre(width_m, height_m, x, y)) for x, y in corners)


def _to_centre(width_m: float, height_m: float, x: float, y: float) -> float:
    psi = math.atan2(width_m / 2.0 - x, height_m / 2.0 - y)
    return psi - 2.0 * math.pi * math.floor(psi / (2.0 * math.pi))


def start_poses_for(m: MapData, team_size: int = TEAM_SIZE) -> tuple[StartPose, ...]:
    """Start poses of a team: the map's own for that size, else the default corners for 4."""
    if team_size in m.start_poses:
        return m.start_poses[team_size]
    if team_size == TEAM_SIZE:
        return default_start_poses(m.width_m, m.height_m)
    sizes = ", ".join(str(n) for n in sorted({TEAM_SIZE, *m.start_poses}))
    raise MapError(f"map {m.name!r} has no start poses for a team of {team_size} (it has: {sizes})")


def enclosure_enterable(m: MapData, half_width_m: float = ENTRY_HALF_WIDTH_M) -> bool:
    """True if a body needing a corridor 2 * half_width_m wide can fly from a start point of the
    4-MAV team into the enclosure (see the module docstring). A map without an enclosure: False."""
    if m.enclosure is None:
        return False
    eroded = free_space(m).buffer(-half_width_m, quad_segs=_BUFFER_QUAD_SEGS)
    if eroded.is_empty:
        return False
    starts = [Point(p.x_m, p.y_m) for p in start_poses_for(m, TEAM_SIZE)]
    pieces = getattr(eroded, "geoms", [eroded])
    for piece in pieces:
        if any(piece.distance(s) < 1e-6 for s in starts):
            if piece.intersection(m.enclosure).area > ENTRY_MIN_OVERLAP_M2:
                return True
    return False


def enclosure_openings_m(m: MapData) -> list[float]:
    """Lengths (m) of the stretches of the enclosure's outer boundary not lying on a building:
    the entrance widths when the enclosure is drawn flush with the ring's walls. Empty if none."""
    if m.enclosure is None:
        return []
    rest = LineString(m.enclosure.exterior.coords).difference(buildings_union(m))
    if rest.is_empty:
        return []
    # The ring's start vertex may split one opening in two: merge pieces that share an end.
    lines = linemerge(rest) if rest.geom_type == "MultiLineString" else rest
    return sorted(round(g.length, 3) for g in getattr(lines, "geoms", [lines]) if g.length > _SLIVER_M)


def ring_segment_count(m: MapData) -> int:
    """Number of building edges (every ring's vertices minus one), as ``building_edges`` lists."""
    return sum(
        int(get_num_coordinates(ring)) - 1
        for poly in m.buildings
        for ring in (poly.exterior, *poly.interiors)
    )


# ---------------------------------------------------------------------------------------------
# Validation: the map-level rules


def validate(
    m: MapData,
    where: str | None = None,
    building_labels: list[str] | None = None,
    enclosure_label: str | None = None,
) -> None:
    """Check the map-level rules (placement, target space, start poses, enterable enclosure) of
    a MapData; raise ``MapError`` naming ``where`` (default: the map's path or name) and the
    feature. The labels name features in messages ("feature 3 (id 'b3')"); by default buildings
    are "building i" and the enclosure "the enclosure"."""
    where = where or (str(m.path) if m.path is not None else m.name)
    if building_labels is None:
        building_labels = [f"building {i}" for i in range(len(m.buildings))]
    if enclosure_label is None:
        enclosure_label = "the enclosure"

    rect = map_rect(m)
    for poly, label in zip(m.buildings, building_labels):
        if not rect.covers(poly):
            what = "outside" if not rect.intersects(poly) else "crossing the edge of"
            raise MapError(
                f"{where}: {label}: building {what} the map rectangle [0, {m.width_m:g}] x [0, {m.height_m:g}]"
            )
    if m.enclosure is not None and not rect.covers(m.enclosure):
        raise MapError(f"{where}: {enclosure_label}: enclosure is not within the map rectangle")

    inside, outside = target_space(m)
    c = TARGET_CLEARANCE_M
    if m.enclosure is not None and inside.area < MIN_TARGET_AREA_M2:
        raise MapError(
            f"{where}: {enclosure_label}: no free space for targets inside the enclosure "
            f"({inside.area:.1f} m² at least {c:g} m from buildings and the map edge; need {MIN_TARGET_AREA_M2:g} m²)"
        )
    if outside.area < MIN_TARGET_AREA_M2:
        region = "outside the enclosure" if m.enclosure is not None else "on the map"
        raise MapError(
            f"{where}: no free space for targets {region} "
            f"({outside.area:.1f} m² at least {c:g} m from buildings and the map edge; need {MIN_TARGET_AREA_M2:g} m²)"
        )

    teams = dict(m.start_poses)
    teams.setdefault(TEAM_SIZE, default_start_poses(m.width_m, m.height_m))
    for n, poses in sorted(teams.items()):
        source = f"properties.start_poses['{n}']" if n in m.start_poses else "default start"
        for j, pose in enumerate(poses):
            _check_start(m, rect, pose, f"{source} pose {j}", where, building_labels)

    if m.enclosure is not None and not enclosure_enterable(m):
        raise MapError(
            f"{where}: {enclosure_label}: enclosure no MAV can enter: no passage at least "
            f"{2 * ENTRY_HALF_WIDTH_M:g} m wide leads into it from the start corners"
        )


def _check_start(
    m: MapData, rect: Polygon, pose: StartPose, name: str, where: str, labels: list[str]
) -> None:
    pt = Point(pose.x_m, pose.y_m)
    at = f"({pose.x_m:g}, {pose.y_m:g})"
    if not rect.contains(pt):
        raise MapError(
            f"{where}: {name} at {at} is not inside the map [0, {m.width_m:g}] x [0, {m.height_m:g}]"
        )
    for poly, label in zip(m.buildings, labels):
        d = poly.distance(pt)
        if d < START_CLEARANCE_M:
            where_rel = "inside" if d == 0.0 else f"{d:.2f} m from"
            raise MapError(
                f"{where}: {name} at {at} is {where_rel} {label}; start poses need {START_CLEARANCE_M:g} m of clearance"
            )
