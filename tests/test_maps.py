"""Tests of the map package (``maps/loader.py``, the packaged maps) and of ``mav-gs map``."""

from __future__ import annotations

import copy
import json
import math
import os

import numpy as np
import pytest
from PIL import Image
from shapely.geometry import Point

from ground_station.cli import main as cli_main
from maps import make_maps
from maps.loader import (
    MAPS_DIR,
    MapError,
    buildings_union,
    enclosure_enterable,
    enclosure_openings_m,
    free_space,
    list_maps,
    load_map,
    ring_segment_count,
    start_poses_for,
)
from sitl.params import START_INSET_M

SHIPPED = ("plain", "downtown", "defense", "oldtown")


# ---------------------------------------------------------------------------------------------
# The packaged maps


def test_list_maps_has_the_shipped_maps():
    assert set(SHIPPED) <= set(list_maps())


@pytest.mark.parametrize("name", SHIPPED)
def test_shipped_map_loads_and_checks(name, capsys):
    m = load_map(name)
    assert m.name == name
    assert m.path == MAPS_DIR / f"{name}.geojson"
    assert cli_main(["map", "check", name]) == 0
    out = capsys.readouterr().out.strip().splitlines()
    assert len(out) == 1 and out[0].startswith(f"{name}: ")


def test_shipped_map_sizes_and_contents():
    plain, downtown, defense, _ = (load_map(n) for n in SHIPPED)
    assert (plain.width_m, plain.height_m) == (710, 760)
    assert plain.buildings == () and plain.enclosure is None
    assert (downtown.width_m, downtown.height_m) == (710, 760)
    assert 40 <= len(downtown.buildings) <= 70
    assert (defense.width_m, defense.height_m) == (600, 600)
    assert 8 <= len(defense.buildings) <= 15
    for m in (plain, downtown, defense):
        assert -90 < m.origin_lat_deg < 90 and -180 <= m.origin_lon_deg <= 180


def test_packaged_files_are_what_make_maps_writes():
    """The committed .geojson files are exactly the generator's output (regenerate and commit)."""
    for fname, text in make_maps.all_maps().items():
        assert (MAPS_DIR / fname).read_text(encoding="utf-8") == text, (
            f"{fname} is stale: run python -m maps.make_maps"
        )


def _across(poly) -> tuple[float, float]:
    x0, y0, x1, y1 = poly.bounds
    return x1 - x0, y1 - y0


def test_downtown_enclosure_is_entered_only_through_narrow_entrances():
    m = load_map("downtown")
    w, h = _across(m.enclosure)
    assert 100 <= w <= 140 and 100 <= h <= 140
    widths = enclosure_openings_m(m)
    assert 2 <= len(widths) <= 4 and all(12 <= g <= 18 for g in widths)
    assert enclosure_enterable(m, half_width_m=3.0)
    assert not enclosure_enterable(m, half_width_m=10.0)
    # ... and the streets are not what stops a 20 m body: from the SW start it still reaches
    # the ring road beside the enclosure's west wall.
    eroded = free_space(m).buffer(-10.0)
    start = Point(START_INSET_M, START_INSET_M)
    piece = next(g for g in getattr(eroded, "geoms", [eroded]) if g.distance(start) < 1e-6)
    assert piece.contains(Point(252.5, 380.0))


def test_defense_enclosure_is_narrower_with_one_or_two_entrances():
    m = load_map("defense")
    w, h = _across(m.enclosure)
    assert 70 <= w <= 90 and 70 <= h <= 90
    widths = enclosure_openings_m(m)
    assert 1 <= len(widths) <= 2 and all(10 <= g <= 14 for g in widths)
    assert enclosure_enterable(m)
    assert not enclosure_enterable(m, half_width_m=7.5)


@pytest.mark.parametrize("name", SHIPPED)
def test_start_corners_are_clear(name):
    m = load_map(name)
    poses = start_poses_for(m, 4)
    assert [(p.x_m, p.y_m) for p in poses] == [
        (10, 10),
        (m.width_m - 10, 10),
        (m.width_m - 10, m.height_m - 10),
        (10, m.height_m - 10),
    ]
    for p in poses:  # heading to the centre: atan2(W/2 - x, H/2 - y), kept in [0, 2*pi)
        psi = math.atan2(m.width_m / 2 - p.x_m, m.height_m / 2 - p.y_m)
        assert p.heading_rad == psi - 2 * math.pi * math.floor(psi / (2 * math.pi))
        assert 0.0 <= p.heading_rad < 2 * math.pi
        if m.buildings:
            assert buildings_union(m).distance(Point(p.x_m, p.y_m)) >= 40.0


@pytest.mark.parametrize("name", SHIPPED)
def test_building_edges_count_is_the_sum_of_ring_segments(name):
    m = load_map(name)
    edges = m.building_edges()
    expected = sum(len(ring.coords) - 1 for poly in m.buildings for ring in (poly.exterior, *poly.interiors))
    assert edges.shape == (expected, 4) and edges.dtype == np.float64
    assert ring_segment_count(m) == expected
    assert (name == "plain") == (expected == 0)


def test_load_map_caches_per_path_and_mtime(tmp_path):
    path = tmp_path / "m.geojson"
    path.write_text(json.dumps(_base_doc()))
    a = load_map(str(path))
    assert load_map(path) is a
    doc = _base_doc()
    doc["properties"]["name"] = "changed"
    path.write_text(json.dumps(doc))
    st = path.stat()
    os.utime(path, ns=(st.st_atime_ns, st.st_mtime_ns + 1_000_000_000))
    b = load_map(path)
    assert b is not a and b.name == "changed"


def test_bare_name_is_a_packaged_map_and_unknown_names_are_refused():
    assert load_map("downtown") is load_map(MAPS_DIR / "downtown.geojson")
    with pytest.raises(MapError, match="unknown map 'nowhere'.*downtown"):
        load_map("nowhere")
    with pytest.raises(MapError, match="no such map file"):
        load_map("missing/dir/x.geojson")


def test_file_start_poses_are_read_as_compass_radians(tmp_path):
    doc = _base_doc()
    doc["properties"]["start_poses"] = {"2": [[20, 30, 90], [180, 30, -90]]}
    m = load_map(_write(tmp_path, doc))
    p0, p1 = m.start_poses[2]
    assert (p0.x_m, p0.y_m) == (20, 30)
    assert p0.heading_rad == pytest.approx(math.pi / 2) and p1.heading_rad == pytest.approx(3 * math.pi / 2)
    assert start_poses_for(m, 2) == m.start_poses[2]
    assert len(start_poses_for(m, 4)) == 4
    with pytest.raises(MapError, match="no start poses for a team of 3"):
        start_poses_for(m, 3)


# ---------------------------------------------------------------------------------------------
# Bad maps: a small valid map, broken one way at a time


def _poly(x0, y0, x1, y1):
    return [[[x0, y0], [x1, y0], [x1, y1], [x0, y1], [x0, y0]]]


def _feature(kind, coords, fid=None, gtype="Polygon"):
    props = {"kind": kind}
    if fid is not None:
        props["id"] = fid
    return {"type": "Feature", "properties": props, "geometry": {"type": gtype, "coordinates": coords}}


def _base_doc() -> dict:
    """200 x 200 m; a ring of walls 10 m deep around a 40 x 40 m enclosure [80, 120]², with a
    12 m entrance in the south wall (x 94-106); a lone building in the north-west."""
    return {
        "type": "FeatureCollection",
        "properties": {"name": "test", "size": [200, 200], "origin": [45.0, 7.0]},
        "features": [
            _feature("building", _poly(70, 70, 94, 80), "s1"),  # 0
            _feature("building", _poly(106, 70, 130, 80), "s2"),  # 1
            _feature("building", _poly(120, 80, 130, 130)),  # 2 (no id)
            _feature("building", _poly(70, 120, 120, 130), "n"),  # 3
            _feature("building", _poly(70, 80, 80, 120), "w"),  # 4
            _feature("enclosure", _poly(80, 80, 120, 120), "yard"),  # 5
            _feature("building", _poly(30, 150, 50, 170), "lone"),  # 6
        ],
    }


def _write(tmp_path, doc, name="bad_map.geojson"):
    path = tmp_path / name
    path.write_text(doc if isinstance(doc, str) else json.dumps(doc, indent=1))
    return path


def _with(edit):
    doc = copy.deepcopy(_base_doc())
    edit(doc)
    return doc


def _set_feature(i, feature):
    def edit(doc):
        doc["features"][i] = feature

    return edit


def _props(**kw):
    def edit(doc):
        for k, v in kw.items():
            if v is None:
                doc["properties"].pop(k, None)
            else:
                doc["properties"][k] = v

    return edit


# (case id, document or text, feature label expected in the message (or None), key phrase)
BAD_CASES = [
    ("broken-json", '{"type": "FeatureCollection",\n  "features": [,]\n}', None, "not valid JSON"),
    ("not-a-collection", {"type": "Feature", "properties": {}}, None, "not a GeoJSON FeatureCollection"),
    ("features-not-list", _with(lambda d: d.update(features={})), None, '"features" must be a list'),
    ("no-properties", _with(lambda d: d.pop("properties")), None, 'missing top-level "properties"'),
    ("no-name", _with(_props(name=None)), None, "properties.name"),
    ("no-size", _with(_props(size=None)), None, "properties.size must be"),
    ("negative-size", _with(_props(size=[200, -5])), None, "properties.size must be"),
    ("size-not-pair", _with(_props(size=[200])), None, "properties.size must be"),
    ("size-boolean", _with(_props(size=[True, 200])), None, "properties.size must be"),
    ("no-origin", _with(_props(origin=None)), None, "properties.origin must be"),
    ("origin-out-of-range", _with(_props(origin=[95.0, 7.0])), None, "out of range"),
    (
        "unknown-kind",
        _with(_set_feature(6, _feature("tree", _poly(30, 150, 50, 170), "oak"))),
        "feature 6 (id 'oak')",
        "unknown feature kind 'tree'",
    ),
    (
        "missing-kind",
        _with(lambda d: d["features"][6]["properties"].pop("kind")),
        "feature 6 (id 'lone')",
        "unknown feature kind None",
    ),
    (
        "not-a-polygon",
        _with(_set_feature(6, _feature("building", [40, 160], "pt", gtype="Point"))),
        "feature 6 (id 'pt')",
        "geometry must be a Polygon (got Point)",
    ),
    (
        "null-geometry",
        _with(lambda d: d["features"][6].update(geometry=None)),
        "feature 6 (id 'lone')",
        "geometry must be a Polygon",
    ),
    (
        "bad-vertex",
        _with(_set_feature(6, _feature("building", [[[30, 150], [50], [50, 170], [30, 150]]], "v"))),
        "feature 6 (id 'v')",
        "vertex 1 must be [x_m, y_m]",
    ),
    (
        "self-intersecting",
        _with(
            _set_feature(
                6, _feature("building", [[[30, 150], [50, 170], [50, 150], [30, 170], [30, 150]]], "bow")
            )
        ),
        "feature 6 (id 'bow')",
        "invalid polygon: Self-intersection",
    ),
    (
        "two-vertices",
        _with(_set_feature(6, _feature("building", [[[30, 150], [50, 150], [30, 150], [50, 150]]], "flat"))),
        "feature 6 (id 'flat')",
        "fewer than 3 distinct vertices",
    ),
    (
        "building-outside",
        _with(_set_feature(6, _feature("building", _poly(210, 150, 230, 170), "far"))),
        "feature 6 (id 'far')",
        "building outside the map rectangle",
    ),
    (
        "building-crossing",
        _with(_set_feature(6, _feature("building", _poly(190, 150, 210, 170), "edge"))),
        "feature 6 (id 'edge')",
        "building crossing the edge of the map rectangle",
    ),
    (
        "two-enclosures",
        _with(_set_feature(6, _feature("enclosure", _poly(30, 150, 50, 170), "second"))),
        "feature 6 (id 'second')",
        "more than one enclosure",
    ),
    (
        "enclosure-outside",
        _with(_set_feature(5, _feature("enclosure", _poly(80, 80, 120, 220), "yard"))),
        "feature 5 (id 'yard')",
        "enclosure is not within the map",
    ),
    (
        "enclosure-closed",
        _with(_set_feature(1, _feature("building", _poly(94, 70, 130, 80), "s2"))),
        "feature 5 (id 'yard')",
        "enclosure no MAV can enter",
    ),
    (
        "entrance-too-narrow",
        _with(_set_feature(1, _feature("building", _poly(99, 70, 130, 80), "s2"))),
        "feature 5 (id 'yard')",
        "enclosure no MAV can enter",
    ),
    (
        "no-target-space-inside",
        _with(_set_feature(5, _feature("enclosure", _poly(100, 100, 104, 104), "tiny"))),
        "feature 5 (id 'tiny')",
        "no free space for targets inside the enclosure",
    ),
    (
        "no-target-space-outside",
        _with(lambda d: d.update(features=[_feature("enclosure", _poly(0, 0, 200, 200))])),
        None,
        "no free space for targets outside the enclosure",
    ),
    (
        "no-target-space-anywhere",
        {
            "type": "FeatureCollection",
            "properties": {"name": "t", "size": [22, 22], "origin": [0, 0]},
            "features": [_feature("building", _poly(10, 10, 12, 12), "blob")],
        },
        None,
        "no free space for targets on the map",
    ),
    (
        "start-poses-not-object",
        _with(_props(start_poses=[[1, 2, 3]])),
        None,
        "properties.start_poses must be an object",
    ),
    (
        "start-poses-bad-key",
        _with(_props(start_poses={"two": [[20, 30, 0], [40, 30, 0]]})),
        None,
        "the key must be a team size",
    ),
    ("start-poses-wrong-count", _with(_props(start_poses={"2": [[20, 30, 0]]})), None, "exactly 2 poses"),
    (
        "start-pose-not-numbers",
        _with(_props(start_poses={"1": [[20, "a", 0]]})),
        None,
        "pose 0 must be [x_m, y_m, heading_deg]",
    ),
    (
        "start-pose-outside",
        _with(_props(start_poses={"2": [[20, 30, 0], [250, 30, 0]]})),
        None,
        "pose 1 at (250, 30) is not inside the map",
    ),
    (
        "start-pose-in-building",
        _with(_props(start_poses={"1": [[40, 160, 0]]})),
        "feature 6 (id 'lone')",
        "pose 0 at (40, 160) is inside",
    ),
    (
        "start-pose-near-building",
        _with(_props(start_poses={"1": [[51, 160, 0]]})),
        "feature 6 (id 'lone')",
        "1.00 m from feature 6",
    ),
    (
        "default-start-blocked",
        _with(_set_feature(6, _feature("building", _poly(0, 0, 30, 30), "corner"))),
        "feature 6 (id 'corner')",
        "default start pose 0 at (10, 10) is inside",
    ),
]


@pytest.mark.parametrize("case_id,doc,label,phrase", BAD_CASES, ids=[c[0] for c in BAD_CASES])
def test_bad_map_is_refused_with_file_feature_and_reason(tmp_path, case_id, doc, label, phrase):
    path = _write(tmp_path, doc)
    with pytest.raises(MapError) as info:
        load_map(path)
    msg = str(info.value)
    assert "\n" not in msg
    assert "bad_map.geojson" in msg
    if label is not None:
        assert label in msg
    assert phrase in msg


def test_broken_json_names_line_and_column(tmp_path):
    with pytest.raises(MapError, match=r"line 2 column 16"):
        load_map(_write(tmp_path, BAD_CASES[0][1]))


def test_feature_without_id_is_named_by_index(tmp_path):
    doc = _with(_set_feature(2, _feature("building", _poly(120, 80, 230, 130))))
    with pytest.raises(MapError, match=r"feature 2: building crossing"):
        load_map(_write(tmp_path, doc))


def test_base_map_is_valid_and_enterable(tmp_path):
    m = load_map(_write(tmp_path, _base_doc(), "good.geojson"))
    assert len(m.buildings) == 6 and m.enclosure is not None
    assert enclosure_openings_m(m) == [12.0]
    assert enclosure_enterable(m, 3.0) and not enclosure_enterable(m, 6.5)


def test_entrance_across_the_enclosure_ring_start_counts_once(tmp_path):
    doc = _base_doc()
    doc["features"][5]["geometry"]["coordinates"] = [
        [[100, 80], [120, 80], [120, 120], [80, 120], [80, 80], [100, 80]]
    ]
    assert enclosure_openings_m(load_map(_write(tmp_path, doc, "start_mid_gap.geojson"))) == [12.0]


def test_overlapping_buildings_are_allowed(tmp_path):
    doc = _base_doc()
    doc["features"].append(_feature("building", _poly(40, 160, 60, 180), "overlaps-lone"))
    m = load_map(_write(tmp_path, doc, "overlap.geojson"))
    assert len(m.buildings) == 7


@pytest.mark.parametrize("case_id,doc,label,phrase", BAD_CASES, ids=[c[0] for c in BAD_CASES])
def test_cli_check_refuses_bad_map_in_one_line(tmp_path, capsys, case_id, doc, label, phrase):
    path = _write(tmp_path, doc)
    assert cli_main(["map", "check", str(path)]) == 2
    captured = capsys.readouterr()
    err = captured.err.strip().splitlines()
    assert len(err) == 1 and "Traceback" not in captured.err
    assert err[0].startswith("mav-gs: error: ") and phrase in err[0]
    assert captured.out == ""


# ---------------------------------------------------------------------------------------------
# mav-gs map list / show


def test_cli_list(capsys):
    assert cli_main(["map", "list"]) == 0
    names = [line.split("\t")[0] for line in capsys.readouterr().out.splitlines()]
    assert set(SHIPPED) <= set(names)


@pytest.mark.parametrize("scale,size", [(1.0, (710, 760)), (0.5, (355, 380))])
def test_cli_show_writes_png_of_expected_size(tmp_path, scale, size):
    out = tmp_path / "downtown.png"
    assert cli_main(["map", "show", "downtown", "--out", str(out), "--scale", str(scale)]) == 0
    with Image.open(out) as img:
        assert img.format == "PNG" and img.size == size


def test_cli_show_is_north_up(tmp_path):
    """defense's hangar spans y 90-140 m (south): it is drawn in the lower part of the image."""
    out = tmp_path / "defense.png"
    assert cli_main(["map", "show", "defense", "--out", str(out)]) == 0
    with Image.open(out) as img:
        rgb = img.convert("RGB")
        building, background = rgb.getpixel((90, 600 - 115)), rgb.getpixel((90, 115))
        enclosure = rgb.getpixel((300, 300))
    assert building != background and enclosure not in (building, background)


def test_cli_show_refuses_bad_scale(tmp_path, capsys):
    assert cli_main(["map", "show", "plain", "--out", str(tmp_path / "p.png"), "--scale", "-1"]) == 2
    assert "--scale" in capsys.readouterr().err


def test_oldtown_is_a_denser_city_than_downtown_with_its_enclosure_off_centre():
    """The hand-made unseen map holds what docs/maps.md says of it."""
    from maps.measures import built_up_fraction, unreachable_pieces

    old, downtown = load_map("oldtown"), load_map("downtown")
    assert built_up_fraction(old) >= built_up_fraction(downtown) + 0.05
    assert unreachable_pieces(old) == []
    cx, cy = old.enclosure.centroid.x, old.enclosure.centroid.y
    assert math.hypot(cx - old.width_m / 2, cy - old.height_m / 2) > 150
    # no building within 50 m of a default start pose, as in downtown
    for p in start_poses_for(old, 4):
        assert min(b.distance(Point(p.x_m, p.y_m)) for b in old.buildings) >= 50
