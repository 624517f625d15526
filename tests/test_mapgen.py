"""The random city generator (``maps/generate.py``), the map measures (``maps/measures.py``) and
``mav-gs map generate``: same parameters and seed give the same bytes; every city passes the
loader, has no free space a MAV cannot reach, keeps its buildings clear of the start poses and
leaves no gap between buildings narrower than a street; the built-up fraction meets the asked
coverage; bad flags are refused in one line naming the flag, with nothing written."""

from __future__ import annotations

import hashlib
import json
from itertools import combinations

import pytest
import shapely
from PIL import Image
from shapely.geometry import Point

from ground_station.cli import main as cli_main
from maps.generate import (
    COVERAGE_TOLERANCE,
    MIN_STREET_M,
    START_CLEAR_M,
    CityParams,
    city_map,
    city_text,
)
from maps.loader import load_map, parse_map, start_poses_for
from maps.measures import built_up_fraction, unreachable_area_m2, unreachable_pieces

# sha256 of city_text(CityParams(seed=0)): the bytes must not drift between machines or versions
# (a deliberate change of the generator updates this, and says so in its commit).
SEED0_SHA256 = "6684cfe7cf22c2eaa2d01f41e055b2ec2a8a5709992e25789b3bab5f25a988be"

VARIANTS = {
    "default": {},
    "open": {"coverage": 0.3, "rotate_deg": 45.0, "enclosure": False},
    "small": {
        "width_m": 420.0,
        "height_m": 380.0,
        "block_m": 80.0,
        "street_m": 18.0,
        "lot_m": 35.0,
        "coverage": 0.4,
    },
    "still": {"jitter": 0.0, "rotate_deg": 0.0, "coverage": 0.4},
}


def test_same_parameters_and_seed_give_the_same_bytes():
    text = city_text(CityParams(seed=0))
    assert city_text(CityParams(seed=0)) == text
    assert hashlib.sha256(text.encode()).hexdigest() == SEED0_SHA256
    assert city_text(CityParams(seed=1)) != text
    assert city_text(CityParams(seed=0, coverage=0.45)) != text


def test_a_file_records_how_it_was_made():
    p = CityParams(seed=3, coverage=0.4, enclosure=False)
    doc = json.loads(city_text(p))
    assert doc["properties"]["name"] == "city-3"
    gen = doc["properties"]["generator"]
    assert city_text(CityParams(**gen)) == city_text(p)


@pytest.mark.parametrize("variant", list(VARIANTS))
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_every_city_passes_the_loader_and_is_reachable(variant, seed):
    p = CityParams(seed=seed, **VARIANTS[variant])
    m = parse_map(city_text(p))  # every rule of the loader
    assert (m.width_m, m.height_m) == (p.width_m, p.height_m)
    assert (m.enclosure is not None) == p.enclosure
    assert unreachable_pieces(m) == []
    assert abs(built_up_fraction(m) - p.coverage) <= COVERAGE_TOLERANCE
    starts = [Point(s.x_m, s.y_m) for s in start_poses_for(m)]
    assert min(b.distance(s) for b in m.buildings for s in starts) >= START_CLEAR_M - 1e-9
    # Buildings either share walls or leave a street-wide passage: no alley, no pocket.
    gaps = [a.distance(b) for a, b in combinations(m.buildings, 2)]
    assert all(g < 1e-9 or g >= MIN_STREET_M - 1e-6 for g in gaps)
    assert not any(shapely.intersection(a, b).area > 1e-6 for a, b in combinations(m.buildings, 2))


@pytest.mark.parametrize("coverage", [0.2, 0.35, 0.5, 0.55])
def test_built_up_fraction_meets_the_asked_coverage(coverage):
    got = built_up_fraction(city_map(CityParams(seed=5, coverage=coverage)))
    assert abs(got - coverage) <= COVERAGE_TOLERANCE


def test_default_cities_are_at_least_as_dense_as_downtown():
    downtown = built_up_fraction(load_map("downtown"))
    assert downtown == pytest.approx(0.4936, abs=1e-4)
    assert built_up_fraction(load_map("defense")) == pytest.approx(0.1031, abs=1e-4)
    assert built_up_fraction(load_map("plain")) == 0.0
    for seed in range(5):
        assert built_up_fraction(city_map(CityParams(seed=seed))) >= downtown


def _ring_doc(entrance: bool) -> dict:
    """A 300 x 300 map with a square ring of walls (courtyard 40 x 40 m), open or closed."""

    def poly(x0, y0, x1, y1):
        return [[[x0, y0], [x1, y0], [x1, y1], [x0, y1], [x0, y0]]]

    walls = [(100, 100, 200, 130), (100, 170, 200, 200), (100, 130, 130, 170), (170, 130, 200, 170)]
    if entrance:
        walls[0:1] = [(100, 100, 140, 130), (160, 100, 200, 130)]  # a 20 m gap in the south wall
    return {
        "type": "FeatureCollection",
        "properties": {"name": "ring", "size": [300, 300], "origin": [45.0, 7.0]},
        "features": [
            {
                "type": "Feature",
                "properties": {"kind": "building"},
                "geometry": {"type": "Polygon", "coordinates": poly(*w)},
            }
            for w in walls
        ],
    }


def test_a_closed_courtyard_is_unreachable_and_map_check_says_so(tmp_path, capsys):
    closed = parse_map(json.dumps(_ring_doc(entrance=False)))
    pieces = unreachable_pieces(closed)
    assert len(pieces) == 1 and pieces[0].area == pytest.approx(38.0 * 38.0, rel=0.01)  # 1 m body radius
    assert unreachable_area_m2(parse_map(json.dumps(_ring_doc(entrance=True)))) == 0.0
    for name in ("plain", "downtown", "defense"):
        assert unreachable_pieces(load_map(name)) == []
    path = tmp_path / "ring.geojson"
    path.write_text(json.dumps(_ring_doc(entrance=False)))
    assert cli_main(["map", "check", str(path)]) == 0
    assert "1 unreachable piece of free space (1444 m²)" in capsys.readouterr().out


# ---------------------------------------------------------------------------------------------
# mav-gs map generate


def test_cli_generate_writes_the_cities_and_map_show_draws_them(tmp_path, capsys):
    out = tmp_path / "cities"
    assert (
        cli_main(["map", "generate", "--seed", "4", "--count", "2", "--coverage", "0.45", "--out", str(out)])
        == 0
    )
    assert sorted(p.name for p in out.iterdir()) == ["city-4.geojson", "city-5.geojson"]
    for seed in (4, 5):
        assert (out / f"city-{seed}.geojson").read_text() == city_text(CityParams(seed=seed, coverage=0.45))
    assert len(capsys.readouterr().out.splitlines()) == 2
    png = tmp_path / "city-4.png"
    assert cli_main(["map", "show", str(out / "city-4.geojson"), "--out", str(png)]) == 0
    with Image.open(png) as img:
        assert img.size == (710, 760)


@pytest.mark.parametrize(
    "flags,named",
    [
        (["--coverage", "0.99"], "--coverage"),
        (["--coverage", "0.7"], "--coverage"),  # in range, but more than these blocks hold
        (["--street-m", "3"], "--street-m"),
        (["--size-m", "50", "700"], "--size-m"),
        (["--block-m", "30"], "--block-m"),  # too small for the courtyard
        (["--jitter", "0.9"], "--jitter"),
        (["--edge-m", "5"], "--edge-m"),
        (["--rotate-deg", "nan"], "--rotate-deg"),
        (["--origin", "95", "0"], "--origin"),
        (["--count", "0"], "--count"),
        (["--seed", "-1"], "--seed"),
    ],
)
def test_cli_generate_refuses_bad_flags_in_one_line(tmp_path, capsys, flags, named):
    out = tmp_path / "cities"
    argv = ["map", "generate", "--seed", "1", *flags, "--out", str(out)]
    assert cli_main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(f"mav-gs: error: {named}")
    assert not out.exists()


def test_cli_generate_refuses_a_file_as_the_folder(tmp_path, capsys):
    f = tmp_path / "file"
    f.write_text("x")
    assert cli_main(["map", "generate", "--seed", "1", "--out", str(f)]) == 2
    assert "--out" in capsys.readouterr().err and f.read_text() == "x"
