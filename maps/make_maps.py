"""Writes the packaged maps (``maps/plain.geojson``, ``downtown.geojson``, ``defense.geojson``,
``oldtown.geojson``).

Run ``python -m maps.make_maps`` to regenerate them; the output is deterministic (no random
numbers), so a change here shows up as a reviewable diff of the files. This script owns how the
maps were designed; ``maps/loader.py`` owns the rules they must meet (it validates every map
written here before saving it).

Design, in metres (1 px = 1 m; x east, y north, origin at the south-west corner):

- plain: 710 x 760, nothing on it (the paper's first baseline).
- downtown (after the paper's Fig. 2): 710 x 760, a 5 x 5 grid of city blocks separated by streets
  20-30 m wide (east-west: 30, 25, 25, 20; north-south: 22, 25, 25, 28; 16 m margins along the
  map edge; towers set back from the street widen some stretches to 36 m), built up with towers that share walls, some
  L- and U-shaped blocks, a few plazas with rotated towers. The centre cell is a ring of 7
  buildings 30 m deep around a 120 x 120 m enclosed area with 3 entrances (south 14 m, east
  16 m, north 12 m). Each corner block steps back 30 m from the map edges, leaving an L-shaped
  plaza open to both neighbouring streets, so that nothing stands within 50 m of a default start
  pose.
- defense (after Fig. 8): 600 x 600, a walled compound of 6 buildings 22 m deep around an
  80 x 80 m enclosed area with 2 entrances (south 12 m, west 10 m), and 7 scattered buildings.
- oldtown (ours, not the paper's: a hand-made map that no experiment trains on, for flying teams
  on a city they never saw): 700 x 660, denser than downtown (built-up 57 % against 49.4 %) with
  narrower streets (16-20 m); its west and east halves have their own rows, so no east-west
  street crosses the map; an off-centre cloister of 6 buildings 22 m deep rings a 58 x 78 m
  enclosed area with 2 entrances (west 10 m, south 14 m); a market square, a park and a
  churchyard are open with turned buildings in them.
"""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path

from shapely.geometry import Polygon, box
from shapely.geometry.polygon import orient

HERE = Path(__file__).resolve().parent


# ---------------------------------------------------------------------------------------------
# Shapes


def rect(x0: float, y0: float, x1: float, y1: float) -> Polygon:
    return box(x0, y0, x1, y1)


def rotated_rect(cx: float, cy: float, w: float, h: float, deg: float) -> Polygon:
    """A w x h rectangle centred on (cx, cy), turned deg degrees counter-clockwise."""
    a = math.radians(deg)
    ca, sa = math.cos(a), math.sin(a)
    pts = []
    for dx, dy in ((-w / 2, -h / 2), (w / 2, -h / 2), (w / 2, h / 2), (-w / 2, h / 2)):
        pts.append((round(cx + dx * ca - dy * sa, 2), round(cy + dx * sa + dy * ca, 2)))
    return Polygon(pts)


def minus(outer: Polygon, cut: Polygon) -> Polygon:
    """An L- or U-shaped block: ``outer`` with ``cut`` (touching its boundary) taken away."""
    out = outer.difference(cut)
    assert out.geom_type == "Polygon" and not out.interiors, "a cut must leave one polygon, no hole"
    return out


def row_of_towers(
    x0: float, y0: float, x1: float, y1: float, cuts: list[float], axis: str, insets: list[tuple]
) -> list[Polygon]:
    """Towers that share walls, splitting a block at ``cuts`` along ``axis`` ("x" or "y").
    ``insets[i]`` = (south, east, north, west) setback of tower i from the block's edge, so the
    street frontage varies as it does between real buildings."""
    edges = [x0 if axis == "x" else y0, *cuts, x1 if axis == "x" else y1]
    out = []
    for i in range(len(edges) - 1):
        s, e, n, w = insets[i]
        if axis == "x":
            out.append(rect(edges[i] + w, y0 + s, edges[i + 1] - e, y1 - n))
        else:
            out.append(rect(x0 + w, edges[i] + s, x1 - e, edges[i + 1] - n))
    return out


# ---------------------------------------------------------------------------------------------
# downtown


DOWNTOWN_W, DOWNTOWN_H = 710, 760
# Blocks (the streets are the gaps between them): x columns and y rows, west→east, south→north.
DT_COLS = ((16, 108), (130, 240), (265, 445), (470, 570), (598, 694))
DT_ROWS = ((16, 106), (136, 265), (290, 470), (495, 628), (648, 744))
DT_ENCLOSURE = (295, 320, 415, 440)  # the ring's free interior: 120 x 120 m
CORNER_PLAZA_M = 30  # corner blocks step back this far from both map-edge sides


def _corner_block(c: int, r: int) -> list[Polygon]:
    """A corner block: two towers sharing a wall, set back CORNER_PLAZA_M from the block's
    map-edge sides, so the corner start stands in an L-shaped plaza (46 m wide with the edge
    margin) that opens onto both streets beside the block."""
    (x0, x1), (y0, y1) = DT_COLS[c], DT_ROWS[r]
    p = CORNER_PLAZA_M
    if c == 0:
        x0 += p
    else:
        x1 -= p
    if r == 0:
        y0 += p
    else:
        y1 -= p
    mid = round((x0 + x1) / 2)
    inner_top = r == 0  # the lower tower steps back 6 m from the street away from the map edge
    return row_of_towers(
        x0, y0, x1, y1, [mid], "x", [(0, 0, 0, 0), (0, 0, 6, 0) if inner_top else (6, 0, 0, 0)]
    )


def downtown_buildings() -> list[tuple[str, Polygon]]:
    """Every building of downtown with its id, block by block (``c{col}r{row}-{n}``)."""
    C, R = DT_COLS, DT_ROWS
    blocks: dict[tuple[int, int], list[Polygon]] = {}
    for c, r in ((0, 0), (4, 0), (4, 4), (0, 4)):
        blocks[c, r] = _corner_block(c, r)

    # South row.
    blocks[1, 0] = row_of_towers(*_cell(1, 0), [170, 205], "x", [(0, 0, 0, 0), (0, 0, 8, 0), (6, 0, 0, 0)])
    (x0, x1), (y0, y1) = C[2], R[0]
    blocks[2, 0] = [  # civic plaza with a turned tower
        rect(x0, y0, 310, y1),
        rotated_rect(355, 64, 30, 30, 30),
        rect(400, y0 + 10, x1, y1),
    ]
    (x0, x1), (y0, y1) = C[3], R[0]
    blocks[3, 0] = [minus(rect(x0, y0, x1, y1), rect(522, 62, x1, y1))]  # L, plaza to the north-east

    # Second row.
    blocks[0, 1] = row_of_towers(*_cell(0, 1), [200], "y", [(0, 6, 0, 0), (0, 0, 0, 0)])
    (x0, x1), (y0, y1) = C[1], R[1]
    blocks[1, 1] = [  # four towers around a 20 m pedestrian cross
        rect(x0, y0, 177, 190),
        rect(197, y0, x1, 190),
        rect(x0, 210, 177, y1),
        rect(197, 210, x1, y1),
    ]
    blocks[2, 1] = row_of_towers(*_cell(2, 1), [325, 385], "x", [(0, 0, 0, 0), (0, 0, 6, 0), (8, 0, 0, 0)])
    (x0, x1), (y0, y1) = C[3], R[1]
    blocks[3, 1] = [minus(rect(x0, y0, x1, y1), rect(528, 172, x1, 230))]  # U, courtyard open east
    blocks[4, 1] = row_of_towers(*_cell(4, 1), [195], "y", [(0, 0, 0, 6), (0, 0, 0, 0)])

    # Middle row (the ring is added separately).
    blocks[0, 2] = row_of_towers(*_cell(0, 2), [350, 410], "y", [(0, 0, 0, 0), (0, 7, 0, 0), (0, 0, 0, 0)])
    (x0, x1), (y0, y1) = C[1], R[2]
    blocks[1, 2] = [rect(x0, 420, x1, y1), rotated_rect(187, 350, 32, 32, 45)]  # park with a tower
    (x0, x1), (y0, y1) = C[3], R[2]
    blocks[3, 2] = [
        minus(rect(x0, y0, x1, 420), rect(x0, 340, 526, 420)),  # L along the south and east
        rect(x0, 440, x1, y1),
    ]
    blocks[4, 2] = row_of_towers(*_cell(4, 2), [340, 400], "y", [(0, 0, 0, 0), (0, 0, 0, 8), (0, 0, 0, 0)])

    # Fourth row.
    (x0, x1), (y0, y1) = C[0], R[3]
    blocks[0, 3] = [rect(x0, y0 + 4, x1 - 6, y1)]
    (x0, x1), (y0, y1) = C[1], R[3]
    blocks[1, 3] = [rect(x0, y0, 180, y1), rect(204, y0, x1, y1)]  # twin towers
    (x0, x1), (y0, y1) = C[2], R[3]
    blocks[2, 3] = [
        rect(x0, 580, 355, y1),
        rect(355, 586, x1, y1),
        rect(x0, y0, 320, 580),
        rotated_rect(388, 538, 28, 40, -25),  # a turned tower on the plaza
    ]
    blocks[3, 3] = row_of_towers(*_cell(3, 3), [520], "x", [(0, 0, 0, 0), (6, 0, 0, 0)])
    (x0, x1), (y0, y1) = C[4], R[3]
    blocks[4, 3] = [minus(rect(x0, y0, x1, y1), rect(648, y0, x1, 560))]  # L, plaza to the south-east

    # North row.
    blocks[1, 4] = row_of_towers(*_cell(1, 4), [168, 206], "x", [(0, 0, 0, 0), (7, 0, 0, 0), (0, 0, 0, 0)])
    (x0, x1), (y0, y1) = C[2], R[4]
    blocks[2, 4] = [rect(x0, y0, 345, y1), rect(370, y0, x1, y1 - 10)]
    (x0, x1), (y0, y1) = C[3], R[4]
    blocks[3, 4] = [minus(rect(x0, y0, x1, y1), rect(x0, y0, 500, 680))]  # notched at the south-west

    out = []
    for (c, r), polys in sorted(blocks.items(), key=lambda kv: (kv[0][1], kv[0][0])):
        for n, p in enumerate(polys):
            out.append((f"c{c}r{r}-{n}", p))
    out.extend(downtown_ring())
    return out


def _cell(c: int, r: int) -> tuple[float, float, float, float]:
    (x0, x1), (y0, y1) = DT_COLS[c], DT_ROWS[r]
    return x0, y0, x1, y1


def downtown_ring() -> list[tuple[str, Polygon]]:
    """The 7 buildings ringing the enclosed area, 30 m deep, with 3 entrances:
    south x 348-362 (14 m), east y 372-388 (16 m), north x 380-392 (12 m)."""
    x0, y0, x1, y1 = DT_COLS[2][0], DT_ROWS[2][0], DT_COLS[2][1], DT_ROWS[2][1]  # 265, 290, 445, 470
    ex0, ey0, ex1, ey1 = DT_ENCLOSURE  # 295, 320, 415, 440
    return [
        ("ring-s1", rect(x0, y0, 348, ey0)),
        ("ring-s2", rect(362, y0, x1, ey0)),
        ("ring-e1", rect(ex1, ey0, x1, 372)),
        ("ring-e2", rect(ex1, 388, x1, y1)),
        ("ring-n1", rect(392, ey1, ex1, y1)),
        ("ring-n2", rect(x0, ey1, 380, y1)),
        ("ring-w", rect(x0, ey0, ex0, ey1)),
    ]


# ---------------------------------------------------------------------------------------------
# defense


DEFENSE_W, DEFENSE_H = 600, 600
DF_ENCLOSURE = (260, 260, 340, 340)  # 80 x 80 m


def defense_buildings() -> list[tuple[str, Polygon]]:
    """A compound (22 m deep walls, entrances south x 294-306 and west y 300-310) and 7 others."""
    o0, o1 = 238, 362  # outer edge of the compound
    e0, e1 = DF_ENCLOSURE[0], DF_ENCLOSURE[2]  # 260, 340
    compound = [
        ("wall-s1", rect(o0, o0, 294, e0)),
        ("wall-s2", rect(306, o0, o1, e0)),
        ("wall-e", rect(e1, e0, o1, o1)),
        ("wall-n", rect(o0, e1, e1, o1)),
        ("wall-w1", rect(o0, e0, e0, 300)),
        ("wall-w2", rect(o0, 310, e0, e1)),
    ]
    others = [
        ("hangar", rect(80, 90, 200, 140)),
        ("barracks", rect(410, 80, 520, 118)),
        ("bunker", rotated_rect(480, 250, 44, 30, 25)),
        ("depot", rect(90, 290, 146, 400)),
        ("hq", minus(rect(100, 440, 220, 520), rect(140, 440, 220, 480))),  # L
        ("store", rect(400, 450, 500, 490)),
        ("tower", rotated_rect(300, 470, 24, 24, 15)),
    ]
    return compound + others


# ---------------------------------------------------------------------------------------------
# oldtown


OLDTOWN_W, OLDTOWN_H = 700, 660
# The west and east halves have their own rows, so no east-west street runs across the map: a
# street of one half ends at a block of the other (the central north-south avenue is x 340-358).
OT_WEST_COLS = ((16, 120), (138, 250), (268, 340))
OT_WEST_ROWS = ((16, 110), (128, 250), (270, 390), (408, 520), (538, 644))
OT_EAST_COLS = ((358, 470), (488, 590), (606, 684))
OT_EAST_ROWS = ((16, 140), (160, 280), (298, 420), (440, 540), (558, 644))
OT_ENCLOSURE = (510, 320, 568, 398)  # the cloister's courtyard, 58 x 78 m, off the map's centre
OT_CORNER_CUT_M = 62  # corner blocks leave this square free at the map corner (starts 50+ m clear)


def _oldtown_cloister() -> list[tuple[str, Polygon]]:
    """The ring around the courtyard, 22 m deep, with 2 entrances: west y 350-360 (10 m) and
    south x 530-544 (14 m)."""
    (x0, x1), (y0, y1) = OT_EAST_COLS[1], OT_EAST_ROWS[2]  # 488-590, 298-420
    ex0, ey0, ex1, ey1 = OT_ENCLOSURE
    return [
        ("cloister-s1", rect(x0, y0, 530, ey0)),
        ("cloister-s2", rect(544, y0, x1, ey0)),
        ("cloister-e", rect(ex1, ey0, x1, ey1)),
        ("cloister-n", rect(x0, ey1, x1, y1)),
        ("cloister-w1", rect(x0, ey0, ex0, 350)),
        ("cloister-w2", rect(x0, 360, ex0, ey1)),
    ]


def oldtown_buildings() -> list[tuple[str, Polygon]]:
    """Every block of both halves built up wall to wall, but: the four corner blocks cut back at
    the map corner; every third other block split by an 8 m alley across its longer side; the market
    square (west column 1, row 1) open with two turned kiosks; the park (east column 0, row 1)
    open with one turned tower; the cloister (east column 1, row 2) ringing the enclosure."""
    out: list[tuple[str, Polygon]] = []
    halves = (("w", OT_WEST_COLS, OT_WEST_ROWS), ("e", OT_EAST_COLS, OT_EAST_ROWS))
    for side, cols, rows in halves:
        for c, (x0, x1) in enumerate(cols):
            for r, (y0, y1) in enumerate(rows):
                name = f"{side}{c}{r}"
                if (side, c, r) == ("w", 1, 1):
                    out += [
                        ("kiosk-1", rotated_rect(170, 200, 14, 9, 30)),
                        ("kiosk-2", rotated_rect(220, 165, 10, 10, -20)),
                    ]
                    continue
                if (side, c, r) == ("e", 0, 1):
                    out.append(("park-tower", rotated_rect(414, 220, 26, 18, 40)))
                    continue
                if (side, c, r) == ("w", 0, 3):
                    out.append(("chapel", rotated_rect(68, 464, 30, 16, 75)))
                    continue
                if (side, c, r) == ("e", 1, 2):
                    out += _oldtown_cloister()
                    continue
                block = rect(x0, y0, x1, y1)
                west_edge, east_edge = (side, c) == ("w", 0), (side, c) == ("e", len(cols) - 1)
                corner = (west_edge or east_edge) and r in (0, len(rows) - 1)
                if corner:
                    cut = OT_CORNER_CUT_M
                    cx0 = 0 if west_edge else OLDTOWN_W - cut
                    cy0 = 0 if r == 0 else OLDTOWN_H - cut
                    block = minus(block, rect(cx0, cy0, cx0 + cut, cy0 + cut))
                if not corner and (c + r + (side == "e")) % 3 == 0:
                    if x1 - x0 >= y1 - y0:
                        xm = round((x0 + x1) / 2)
                        halves_of = (rect(x0, y0, xm - 4, y1), rect(xm + 4, y0, x1, y1))
                    else:
                        ym = round((y0 + y1) / 2)
                        halves_of = (rect(x0, y0, x1, ym - 4), rect(x0, ym + 4, x1, y1))
                    out += [
                        (f"{name}{k}", h.intersection(block)) for k, h in zip("ab", halves_of, strict=True)
                    ]
                else:
                    out.append((name, block))
    return out


# ---------------------------------------------------------------------------------------------
# Writing


def _coords(p: Polygon) -> list[list[list[float]]]:
    p = orient(p, 1.0)  # exterior counter-clockwise (RFC 7946)

    def num(v: float) -> float | int:
        r = round(v, 2)
        return int(r) if r == int(r) else r

    return [[[num(x), num(y)] for x, y in ring.coords] for ring in (p.exterior, *p.interiors)]


def feature(kind: str, fid: str, p: Polygon) -> dict:
    return {
        "type": "Feature",
        "properties": {"kind": kind, "id": fid},
        "geometry": {"type": "Polygon", "coordinates": _coords(p)},
    }


def map_text(
    name: str,
    size: tuple[float, float],
    origin: tuple[float, float],
    features: list[dict],
    extra: dict | None = None,
) -> str:
    """The GeoJSON text: a header, then one feature per line (readable diffs). ``extra``: more
    top-level properties after name, size and origin (the loader ignores them)."""
    props = {"name": name, "size": list(size), "origin": list(origin), **(extra or {})}
    lines = [
        "{",
        '"type": "FeatureCollection",',
        f'"properties": {json.dumps(props)},',
        '"features": [',
    ]
    lines += [json.dumps(f) + ("," if i < len(features) - 1 else "") for i, f in enumerate(features)]
    lines += ["]", "}"]
    return "\n".join(lines) + "\n"


def all_maps() -> dict[str, str]:
    """File name -> text of every packaged map."""
    downtown = [feature("building", fid, p) for fid, p in downtown_buildings()]
    downtown.append(feature("enclosure", "enclosed-area", rect(*DT_ENCLOSURE)))
    defense = [feature("building", fid, p) for fid, p in defense_buildings()]
    defense.append(feature("enclosure", "compound", rect(*DF_ENCLOSURE)))
    oldtown = [feature("building", fid, p) for fid, p in oldtown_buildings()]
    oldtown.append(feature("enclosure", "cloister", rect(*OT_ENCLOSURE)))
    return {
        "plain.geojson": map_text("plain", (710, 760), (46.5191, 6.5668), []),
        "downtown.geojson": map_text("downtown", (DOWNTOWN_W, DOWNTOWN_H), (48.8566, 2.3522), downtown),
        "defense.geojson": map_text("defense", (DEFENSE_W, DEFENSE_H), (43.6045, 1.4440), defense),
        "oldtown.geojson": map_text("oldtown", (OLDTOWN_W, OLDTOWN_H), (50.0875, 14.4213), oldtown),
    }


def main(out_dir: Path = HERE) -> int:
    from maps.files import atomic_write_text
    from maps.loader import parse_map

    out_dir.mkdir(parents=True, exist_ok=True)
    for fname, text in all_maps().items():
        path = out_dir / fname
        m = parse_map(text, path)  # refuse to write a map that breaks a rule
        atomic_write_text(path, text)
        print(f"wrote {path}: {len(m.buildings)} buildings")
    return 0


if __name__ == "__main__":
    sys.exit(main(Path(sys.argv[1]) if len(sys.argv) > 1 else HERE))
