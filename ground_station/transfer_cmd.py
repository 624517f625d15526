"""``mav-gs transfer RUN_DIR ... --maps MAP ... --out DIR``: finished runs' teams flown on other maps.

Each RUN_DIR (a folder that is not a run directory stands for every run below it) is read, never
written: its team (best.npz, or best_ever.npz with --team best-ever) is flown on the same fresh
placements on every map of --maps (packaged names or .geojson files, e.g. the packaged oldtown and
cities from ``mav-gs map generate``), every other world key as the run had it
or as ``--set KEY=VALUE`` sets it (world keys only: e.g. a team evolved noiseless flown with
sensor noise; ``evolve.study.transfer``, docs/beyond.md). Each map is told apart as seen (its content is a map
the run trained on) or unseen. Written into DIR, each file atomically and only once every map is
flown (a Ctrl-C leaves DIR as it was): transfer.json (every number, the command and its wall time)
and TRANSFER.md (a table per experiment: success % mean ± 95 % t-interval over runs, the pooled
Wilson 95 % interval, and whether its lower bound reaches --target-pct). A progress line goes to
stderr.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from evolve.study.transfer import DEFAULT_TARGET_PCT, DEFAULT_TRANSFER_EPISODES, TEAMS
from ground_station.errors import UserError
from ground_station.reality_gap_cmd import resolve_runs
from ground_station.study_files import provenance, read_study_json
from sitl.cli_help import FORMATTER, examples


def resolve_maps(words: list[str]) -> list[str]:
    """The maps the words name, each loaded once to check it: a packaged name stays a name, a file
    becomes its absolute path. A map that cannot be loaded is a UserError naming it."""
    from maps.loader import MapError, load_map

    out: list[str] = []
    for w in words:
        is_file = w.endswith(".geojson") or "/" in w or "\\" in w
        ref = str(Path(w).expanduser().resolve()) if is_file else w
        try:
            load_map(ref)
        except MapError as exc:
            raise UserError(f"--maps {w}: {exc}") from None
        if ref in out:
            raise UserError(f"--maps {w}: given twice")
        out.append(ref)
    return out


def world_overrides(items: list[str]) -> dict:
    """``--set KEY=VALUE`` items as world keys (``gps_noise_m=2``): anything but a ``[world]`` key,
    or ``map`` / ``maps`` (which ``--maps`` gives), is a UserError naming it."""
    import dataclasses

    from evolve.config import WorldConfig
    from ground_station.experiments_cmd import parse_overrides

    settable = {f.name for f in dataclasses.fields(WorldConfig)} - {"map", "maps"}
    out = {}
    for key, value in parse_overrides(items).items():
        bare = key.removeprefix("world.")
        if bare not in settable:
            raise UserError(f"--set {key}: not a world key that transfer can set (the maps come from --maps)")
        out[bare] = value
    return out


def _progress(done: int, total: int, text: str) -> None:
    end = "\n" if done == total else ""
    print(f"\rtransfer: {done}/{total} maps flown  {text:<60}", end=end, file=sys.stderr, flush=True)


def _render_only(out: Path) -> int:
    from evolve.study.transfer import TRANSFER_FORMAT
    from evolve.study.transfer_report import TRANSFER_JSON, TRANSFER_MD, render_markdown
    from maps.files import atomic_write_text

    path = out / TRANSFER_JSON
    atomic_write_text(out / TRANSFER_MD, render_markdown(read_study_json(path, TRANSFER_FORMAT)) + "\n")
    print(f"wrote {out / TRANSFER_MD} from {path}")
    return 0


def cmd_transfer(args: argparse.Namespace) -> int:
    from evolve.config import ConfigError
    from evolve.study.transfer import study
    from evolve.study.transfer_report import TRANSFER_JSON, TRANSFER_MD, render_markdown
    from maps.files import atomic_write_json, atomic_write_text

    if args.episodes < 1:
        raise UserError(f"--episodes must be >= 1, got {args.episodes}")
    if not 0.0 <= args.target_pct <= 100.0:
        raise UserError(f"--target-pct must be in 0-100, got {args.target_pct:g}")
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise UserError(f"{out}: --out exists and is not a folder")
    if args.render_only:
        if args.run_dirs or args.maps:
            raise UserError("--render-only takes no RUN_DIR and no --maps: it reads DIR/transfer.json")
        return _render_only(out)
    if not args.run_dirs:
        raise UserError("no RUN_DIR given (or --render-only to rebuild the note)")
    if not args.maps:
        raise UserError("no --maps given: the maps to fly the teams on (e.g. --maps oldtown)")
    maps = resolve_maps(args.maps)
    world = world_overrides(args.overrides)
    runs = resolve_runs(args.run_dirs)
    missing = [d for d in runs if not (d / TEAMS[args.team]).is_file()]
    if missing:
        raise UserError(f"{missing[0]}: no {TEAMS[args.team]} (is the run finished?)")
    t0 = time.perf_counter()
    progress = None if args.quiet else _progress
    try:
        data = study(runs, maps, args.episodes, args.team, args.target_pct, progress, args.maps, world)
    except ConfigError as exc:
        raise UserError(f"--set: {exc}") from None
    words = ["mav-gs", "transfer", *args.run_dirs, "--maps", *args.maps, "--out", args.out]
    words += [w for item in args.overrides for w in ("--set", item)]
    words += ["--episodes", str(args.episodes), "--team", args.team, "--target-pct", f"{args.target_pct:g}"]
    data["provenance"] = provenance(words, t0)
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_json(out / TRANSFER_JSON, data)
    atomic_write_text(out / TRANSFER_MD, render_markdown(data) + "\n")
    print(f"wrote {out / TRANSFER_JSON}, {out / TRANSFER_MD} ({len(runs)} runs x {len(maps)} maps)")
    return 0


def register(sub) -> None:
    p = sub.add_parser(
        "transfer",
        help="fly finished runs' teams on other maps, seen or unseen (table)",
        description=__doc__,
        formatter_class=FORMATTER,
        epilog=examples(
            "mav-gs transfer runs/maps-fixed-s0 --maps oldtown unseen/city-101.geojson --out transfer"
            "   # unseen/: mav-gs map generate --seed 101 --count 4 --out unseen",
            "mav-gs transfer results/beyond/maps-fixed --maps downtown oldtown --episodes 200 --out t",
            "mav-gs transfer results/short/prelim-downtown --maps downtown --set gps_noise_m=2.1 --out noisy",
            "mav-gs transfer --out transfer --render-only   # the note from the JSON",
        ),
    )
    p.add_argument("run_dirs", nargs="*", metavar="RUN_DIR", help="run directories, or folders of them")
    p.add_argument(
        "--maps",
        nargs="+",
        default=[],
        metavar="MAP",
        help="maps to fly on: packaged names (mav-gs map list) or .geojson files",
    )
    p.add_argument(
        "--out", required=True, metavar="DIR", help="folder to write transfer.json and TRANSFER.md into"
    )
    p.add_argument(
        "--episodes",
        type=int,
        default=DEFAULT_TRANSFER_EPISODES,
        metavar="N",
        help="placements per run and map, half inside the enclosure (rounded up to even; default %(default)s)",
    )
    p.add_argument(
        "--team",
        choices=sorted(TEAMS),
        default="best",
        help="the run's team to fly: best.npz (the last generation's best) or best_ever.npz (default %(default)s)",
    )
    p.add_argument(
        "--target-pct",
        type=float,
        default=DEFAULT_TARGET_PCT,
        metavar="PCT",
        help="a map reaches it when its Wilson 95 %% lower bound is at least PCT (default %(default)g)",
    )
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        dest="overrides",
        help="a world key set over every run's own, as in an experiment file (repeatable): e.g. "
        "--set gps_noise_m=2.1 --set command_link_loss_p=0.1",
    )
    p.add_argument("--quiet", action="store_true", help="no progress line")
    p.add_argument(
        "--render-only", action="store_true", help="fly nothing: rebuild TRANSFER.md from DIR/transfer.json"
    )
    p.set_defaults(func=cmd_transfer)
