"""``mav-gs map``: list the packaged maps, check a map file, draw a map to a PNG, generate cities.

    mav-gs map list
    mav-gs map check NAME|FILE
    mav-gs map show NAME|FILE --out FILE.png [--scale PX_PER_M]
    mav-gs map generate --seed N [--count K] [--coverage F] [--size-m W H] ... --out DIR

A map that breaks a rule raises ``maps.loader.MapError``, which ``ground_station.cli`` prints as
one line with exit status 2; a PNG the system cannot write (full disk, read-only) is one line
naming it, exit status 1, and no half-written file. The drawing is north-up (y north = up in the image).
``generate`` (``maps.generate``) makes every map in memory before it writes any, each atomically;
a parameter no city can be made from is one line naming its flag, exit status 2, nothing written.
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path

from maps.loader import (
    enclosure_enterable,
    enclosure_openings_m,
    list_maps,
    load_map,
    start_poses_for,
    target_space,
)
from maps.mapdata import MapData
from maps.measures import built_up_fraction, unreachable_pieces
from sitl.cli_help import FORMATTER, examples

MAX_IMAGE_PX = 16000  # per side; a larger --scale is refused
MAX_COUNT = 1000  # maps one `map generate` writes

# Colours (RGB).
_BACKGROUND = (246, 244, 238)
_EDGE = (40, 40, 40)
_BUILDING_FILL = (120, 124, 134)
_BUILDING_LINE = (60, 62, 70)
_ENCLOSURE_FILL = (206, 232, 200)
_ENCLOSURE_LINE = (60, 140, 60)
_POSE_COLOURS = ((214, 39, 40), (31, 119, 180), (255, 127, 14), (148, 103, 189))


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add ``map`` and its actions to the ``mav-gs`` parser."""
    p = subparsers.add_parser(
        "map",
        help="list, check and draw maps",
        description=__doc__,
        formatter_class=FORMATTER,
        epilog=examples(
            "mav-gs map list",
            "mav-gs map check my_city.geojson",
            "mav-gs map show downtown --out downtown.png --scale 2",
            "mav-gs map generate --seed 1 --count 5 --out cities",
        ),
    )
    actions = p.add_subparsers(dest="map_action", metavar="ACTION")
    actions.required = True

    a = actions.add_parser(
        "list",
        help="list the packaged maps",
        description="List the packaged maps (maps/*.geojson): name, size, buildings, enclosure.",
        formatter_class=FORMATTER,
        epilog=examples("mav-gs map list"),
    )
    a.set_defaults(func=cmd_list)

    a = actions.add_parser(
        "check",
        help="validate a map and print a one-line summary",
        description="Validate a map against the rules of docs/file-formats.md and print a "
        "one-line summary;\nexit 0 when it is valid, else one line naming the problem and exit 2.",
        formatter_class=FORMATTER,
        epilog=examples("mav-gs map check downtown", "mav-gs map check my_city.geojson"),
    )
    a.add_argument(
        "map", metavar="NAME|FILE", help="a packaged map name (see `mav-gs map list`) or a .geojson file"
    )
    a.set_defaults(func=cmd_check)

    a = actions.add_parser(
        "show",
        help="draw a map (buildings, enclosure, start poses) to a PNG",
        description="Draw a map north-up to a PNG: buildings, the enclosure and the start poses.",
        formatter_class=FORMATTER,
        epilog=examples(
            "mav-gs map show downtown --out downtown.png",
            "mav-gs map show my_city.geojson --out my_city.png --scale 0.5",
        ),
    )
    a.add_argument("map", metavar="NAME|FILE", help="a packaged map name or a .geojson file")
    a.add_argument("--out", required=True, type=Path, metavar="FILE.png", help="PNG file to write")
    a.add_argument(
        "--scale", type=float, default=1.0, metavar="PX_PER_M", help="pixels per metre (default 1)"
    )
    a.set_defaults(func=cmd_show)
    _register_generate(actions)


def cmd_list(args: argparse.Namespace) -> int:
    for name in list_maps():
        m = load_map(name)
        print(
            f"{name}\t{m.width_m:g} x {m.height_m:g} m, {len(m.buildings)} buildings"
            f"{', enclosure' if m.enclosure is not None else ''}"
        )
    return 0


def summary(m: MapData) -> str:
    """The one-line description ``map check`` prints for a valid map."""
    text = f"{m.name}: {m.width_m:g} x {m.height_m:g} m, {len(m.buildings)} buildings"
    if m.enclosure is None:
        text += ", no enclosure"
    else:
        widths = enclosure_openings_m(m)
        gaps = ", ".join(f"{w:g}" for w in widths)
        entrances = f"{len(widths)} entrance{'s' if len(widths) != 1 else ''}" + (
            f" ({gaps} m)" if widths else ""
        )
        ok = "OK" if enclosure_enterable(m) else "NOT enterable"
        text += f", enclosure {m.enclosure.area:.0f} m², {entrances}: {ok}"
    inside, outside = target_space(m)
    if m.enclosure is None:
        text += f"; target space {outside.area:.0f} m²"
    else:
        text += f"; target space {inside.area:.0f} m² inside, {outside.area:.0f} m² outside"
    sizes = sorted({4, *m.start_poses})
    text += "; start poses for teams of " + ", ".join(str(n) for n in sizes)
    text += f"; built-up {100.0 * built_up_fraction(m):.1f} %"
    pockets = unreachable_pieces(m)
    if pockets:
        area = sum(p.area for p in pockets)
        text += f"; {len(pockets)} unreachable piece{'s' if len(pockets) != 1 else ''} of free space ({area:.0f} m²)"
    return text


def cmd_check(args: argparse.Namespace) -> int:
    print(summary(load_map(args.map)))
    return 0


def cmd_show(args: argparse.Namespace) -> int:
    from ground_station.errors import UserError

    m = load_map(args.map)
    scale = float(args.scale)
    if not (math.isfinite(scale) and scale > 0):
        raise UserError(f"--scale must be a positive number of pixels per metre (got {args.scale})")
    w_px, h_px = image_size(m, scale)
    if max(w_px, h_px) > MAX_IMAGE_PX:
        raise UserError(
            f"--scale {scale:g} gives a {w_px} x {h_px} image; the limit is {MAX_IMAGE_PX} px a side"
        )
    import io

    from maps.files import atomic_write_bytes

    png = io.BytesIO()
    render(m, scale).save(png, format="PNG")
    # Atomic: a full disk or a read-only folder is an OSError naming the file (exit 1) and leaves
    # no truncated PNG, nor harms one that was there.
    atomic_write_bytes(args.out, png.getvalue(), durable=False)
    print(f"wrote {args.out} ({w_px} x {h_px} px, {scale:g} px/m)")
    return 0


def image_size(m: MapData, scale: float) -> tuple[int, int]:
    """(width_px, height_px) of the drawing of ``m`` at ``scale`` px per metre."""
    return max(1, round(m.width_m * scale)), max(1, round(m.height_m * scale))


def render(m: MapData, scale: float = 1.0):
    """A PIL image of the map, north up: edge, enclosure, buildings, start poses of every team
    the map defines (the default 4-MAV corners if it defines none for 4) with heading arrows."""
    from PIL import Image, ImageDraw

    w_px, h_px = image_size(m, scale)

    def px(x: float, y: float) -> tuple[float, float]:
        return x * scale, (m.height_m - y) * scale

    img = Image.new("RGB", (w_px, h_px), _BACKGROUND)
    draw = ImageDraw.Draw(img)
    line_w = max(1, round(scale))

    def polygon(poly, fill, outline) -> None:
        draw.polygon([px(x, y) for x, y in poly.exterior.coords], fill=fill, outline=outline, width=line_w)
        for hole in poly.interiors:
            draw.polygon([px(x, y) for x, y in hole.coords], fill=_BACKGROUND, outline=outline, width=line_w)

    if m.enclosure is not None:
        polygon(m.enclosure, _ENCLOSURE_FILL, _ENCLOSURE_LINE)
    for poly in m.buildings:
        polygon(poly, _BUILDING_FILL, _BUILDING_LINE)
    draw.rectangle([0, 0, w_px - 1, h_px - 1], outline=_EDGE, width=line_w)

    teams = {n: start_poses_for(m, n) for n in sorted({4, *m.start_poses})}
    radius_px = max(2.0, 3.0 * scale)
    arrow_px = max(8.0, 18.0 * scale)
    for poses in teams.values():
        for j, pose in enumerate(poses):
            colour = _POSE_COLOURS[j % len(_POSE_COLOURS)]
            cx, cy = px(pose.x_m, pose.y_m)
            # Compass heading: 0 = north (up in the image), clockwise.
            dx, dy = math.sin(pose.heading_rad), -math.cos(pose.heading_rad)
            tx, ty = cx + dx * arrow_px, cy + dy * arrow_px
            draw.line([(cx, cy), (tx, ty)], fill=colour, width=max(1, line_w))
            head = arrow_px * 0.35
            for side in (+1, -1):
                a = math.atan2(dy, dx) + math.pi + side * math.radians(28)
                draw.line(
                    [(tx, ty), (tx + head * math.cos(a), ty + head * math.sin(a))], fill=colour, width=line_w
                )
            draw.ellipse([cx - radius_px, cy - radius_px, cx + radius_px, cy + radius_px], fill=colour)
    label = f"{m.name}  {m.width_m:g} x {m.height_m:g} m"
    left, _, right, _ = draw.textbbox((0, 0), label)
    draw.text(((w_px - (right - left)) / 2, 2 * line_w), label, fill=_EDGE)  # top centre, clear of starts
    return img


# ---------------------------------------------------------------------------------------------
# generate

# CityParams field -> the flag that sets it (a refused parameter is named by its flag).
_FLAGS = {
    "seed": "--seed",
    "width_m": "--size-m",
    "height_m": "--size-m",
    "block_m": "--block-m",
    "street_m": "--street-m",
    "lot_m": "--lot-m",
    "coverage": "--coverage",
    "jitter": "--jitter",
    "rotate_deg": "--rotate-deg",
    "edge_m": "--edge-m",
    "enclosure": "--no-enclosure",
    "origin_lat_deg": "--origin",
    "origin_lon_deg": "--origin",
}


def _register_generate(actions: argparse._SubParsersAction) -> None:
    from maps.generate import COVERAGE_TOLERANCE, CityParams

    d = CityParams(seed=0)
    a = actions.add_parser(
        "generate",
        help="generate random city maps (a street grid of buildings) into a folder",
        description="Generate random city maps: rectangular buildings (towers on plazas turned) on a\n"
        "jittered street grid, with a walled courtyard (the enclosure) near the centre. Seed N..N+K-1\n"
        "give DIR/city-N.geojson ..., the same bytes for the same flags on every machine. Every map\n"
        "passes `mav-gs map check`, has no free space a MAV cannot reach, and is built up to\n"
        f"--coverage within {COVERAGE_TOLERANCE:g} (downtown: 0.494). See docs/maps.md.",
        formatter_class=FORMATTER,
        epilog=examples(
            "mav-gs map generate --seed 1 --out cities",
            "mav-gs map generate --seed 1 --count 10 --coverage 0.55 --out cities",
            "mav-gs map generate --seed 7 --size-m 600 600 --block-m 80 --street-m 20 --out small",
            "mav-gs map generate --seed 3 --coverage 0.3 --rotate-deg 45 --no-enclosure --out open",
        ),
    )
    a.add_argument(
        "--seed", type=int, required=True, metavar="N", help="seed of the first map (0 to 2**63 - 1)"
    )
    a.add_argument(
        "--count",
        type=int,
        default=1,
        metavar="K",
        help=f"maps to make, seeds N..N+K-1 (default 1, at most {MAX_COUNT})",
    )
    a.add_argument(
        "--coverage",
        type=float,
        default=d.coverage,
        metavar="F",
        help=f"built-up fraction of the map (default {d.coverage:g})",
    )
    a.add_argument(
        "--size-m",
        type=float,
        nargs=2,
        default=(d.width_m, d.height_m),
        metavar=("W", "H"),
        help=f"map width and height, m (default {d.width_m:g} {d.height_m:g}, downtown's)",
    )
    a.add_argument(
        "--block-m",
        type=float,
        default=d.block_m,
        metavar="M",
        help=f"city block side, m (default {d.block_m:g})",
    )
    a.add_argument(
        "--street-m",
        type=float,
        default=d.street_m,
        metavar="M",
        help=f"street width, m (default {d.street_m:g})",
    )
    a.add_argument(
        "--lot-m",
        type=float,
        default=d.lot_m,
        metavar="M",
        help=f"lot (one building) side, m (default {d.lot_m:g})",
    )
    a.add_argument(
        "--jitter",
        type=float,
        default=d.jitter,
        metavar="F",
        help=f"relative spread of blocks, streets, lots (default {d.jitter:g})",
    )
    a.add_argument(
        "--rotate-deg",
        type=float,
        default=d.rotate_deg,
        metavar="DEG",
        help=f"towers on plazas turn up to this (default {d.rotate_deg:g})",
    )
    a.add_argument(
        "--edge-m",
        type=float,
        default=d.edge_m,
        metavar="M",
        help=f"street along the map edge, m (default {d.edge_m:g})",
    )
    a.add_argument("--no-enclosure", action="store_true", help="no walled courtyard (targets anywhere)")
    a.add_argument(
        "--origin",
        type=float,
        nargs=2,
        default=(d.origin_lat_deg, d.origin_lon_deg),
        metavar=("LAT", "LON"),
        help=f"geodetic origin of the south-west corner, degrees (default {d.origin_lat_deg:g} {d.origin_lon_deg:g})",
    )
    a.add_argument(
        "--out",
        required=True,
        type=Path,
        metavar="DIR",
        help="folder to write the maps into (made if missing)",
    )
    a.set_defaults(func=cmd_generate)


def cmd_generate(args: argparse.Namespace) -> int:
    from ground_station.errors import UserError
    from maps.files import atomic_write_text
    from maps.generate import SEED_MAX, CityParams, GenerateError, city_text, file_name

    if not 1 <= args.count <= MAX_COUNT:
        raise UserError(f"--count must be in [1, {MAX_COUNT}], got {args.count}")
    if not 0 <= args.seed <= SEED_MAX - args.count + 1:
        raise UserError(
            f"--seed must be in [0, 2**63 - {args.count}] for --count {args.count}, got {args.seed}"
        )
    if args.out.exists() and not args.out.is_dir():
        raise UserError(f"--out {args.out}: not a folder")
    texts: dict[str, str] = {}
    for seed in range(args.seed, args.seed + args.count):
        p = CityParams(
            seed=seed,
            width_m=args.size_m[0],
            height_m=args.size_m[1],
            block_m=args.block_m,
            street_m=args.street_m,
            lot_m=args.lot_m,
            coverage=args.coverage,
            jitter=args.jitter,
            rotate_deg=args.rotate_deg,
            edge_m=args.edge_m,
            enclosure=not args.no_enclosure,
            origin_lat_deg=args.origin[0],
            origin_lon_deg=args.origin[1],
        )
        try:
            texts[file_name(p)] = city_text(p)
        except GenerateError as exc:
            raise UserError(f"{_FLAGS[exc.param]}: {exc.reason}") from None
    args.out.mkdir(parents=True, exist_ok=True)
    for name, text in texts.items():
        path = args.out / name
        atomic_write_text(path, text)
        m = load_map(path)
        print(f"wrote {path}: {len(m.buildings)} buildings, built-up {100.0 * built_up_fraction(m):.1f} %")
    return 0
