"""``mav-gs reality-gap RUN_DIR ... --out DIR``: finished runs' best teams flown with impairments.

Each RUN_DIR (a folder that is not a run directory stands for every run below it) is read, never
written: its best team is flown on the same held-out placements at every level of one impairment
at a time (GPS, compass and sonar noise, sonar dropouts, sensor and command link loss and delay;
``evolve.study.reality_gap``, docs/reality-gap.md). Written into DIR, each file atomically and only
once every point is flown (a Ctrl-C leaves DIR as it was): reality-gap.json (every number, the
command and its wall time), REALITY-GAP.md (a table per experiment and impairment: success %
mean ± 95 % t-interval over runs, and the pooled Wilson 95 % interval) and reality-gap.png (success
vs level, one panel per impairment, one line per experiment). A progress line goes to stderr.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from evolve.study.reality_gap import DEFAULT_GAP_EPISODES
from ground_station.errors import UserError
from ground_station.study_files import provenance
from sitl.cli_help import FORMATTER, examples


def resolve_runs(words: list[str]) -> list[Path]:
    """The run directories the words name: a run directory itself, or every run below a folder;
    each must hold a best.npz. A path that is neither is a UserError naming it."""
    from evolve import run_dir as rd
    from ground_station.runs_cmd import find_run_dirs

    out: list[Path] = []
    for w in words:
        p = Path(w)
        if not p.is_dir():
            raise UserError(f"{p}: no such run directory")
        found = [p] if rd.is_run_dir(p) else list(find_run_dirs([p]))
        if not found:
            raise UserError(f"{p}: not a run directory and no run directory below it")
        for d in found:
            if not (d / rd.BEST_FILE).is_file():
                raise UserError(f"{d}: no {rd.BEST_FILE} (is the run finished?)")
            if d.resolve() not in {o.resolve() for o in out}:
                out.append(d)
    return out


def _progress(done: int, total: int, text: str) -> None:
    end = "\n" if done == total else ""
    print(f"\rreality-gap: {done}/{total} points  {text:<60}", end=end, file=sys.stderr, flush=True)


def _render_only(out: Path) -> int:
    """REALITY-GAP.md and reality-gap.png rebuilt from ``out/reality-gap.json`` (nothing flown)."""
    from evolve.study.reality_gap import GAP_FORMAT
    from evolve.study.reality_gap_report import GAP_JSON, GAP_MD, GAP_PNG, render_markdown, render_png
    from ground_station.study_files import read_study_json
    from maps.files import atomic_write_bytes, atomic_write_text

    path = out / GAP_JSON
    data = read_study_json(path, GAP_FORMAT)
    atomic_write_text(out / GAP_MD, render_markdown(data) + "\n")
    atomic_write_bytes(out / GAP_PNG, render_png(data))
    print(f"wrote {out / GAP_MD}, {out / GAP_PNG} from {path}")
    return 0


def cmd_reality_gap(args: argparse.Namespace) -> int:
    from evolve.study.reality_gap import study
    from evolve.study.reality_gap_report import GAP_JSON, GAP_MD, GAP_PNG, render_markdown, render_png
    from maps.files import atomic_write_bytes, atomic_write_json, atomic_write_text

    if args.episodes < 1:
        raise UserError(f"--episodes must be >= 1, got {args.episodes}")
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise UserError(f"{out}: --out exists and is not a folder")
    if args.render_only:
        if args.run_dirs:
            raise UserError("--render-only takes no RUN_DIR: it reads DIR/reality-gap.json")
        return _render_only(out)
    if not args.run_dirs:
        raise UserError("no RUN_DIR given (or --render-only to rebuild the note and plot)")
    runs = resolve_runs(args.run_dirs)
    t0 = time.perf_counter()
    data = study(runs, args.episodes, progress=None if args.quiet else _progress)
    words = ["mav-gs", "reality-gap", *args.run_dirs, "--out", args.out, "--episodes", str(args.episodes)]
    data["provenance"] = provenance(words, t0)
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_json(out / GAP_JSON, data)
    atomic_write_text(out / GAP_MD, render_markdown(data) + "\n")
    atomic_write_bytes(out / GAP_PNG, render_png(data))
    print(f"wrote {out / GAP_JSON}, {out / GAP_MD}, {out / GAP_PNG} ({len(runs)} runs)")
    return 0


def register(sub) -> None:
    p = sub.add_parser(
        "reality-gap",
        help="fly finished runs' best teams with sensor noise and link loss (table, plot)",
        description=__doc__,
        formatter_class=FORMATTER,
        epilog=examples(
            "mav-gs reality-gap results/paper/prelim-downtown results/paper/B-fixed-beta-closest "
            "--out results/reality-gap",
            "mav-gs reality-gap runs/A3-s0 --out gap --episodes 100",
            "mav-gs reality-gap --out results/reality-gap --render-only   # the note and plot from the JSON",
        ),
    )
    p.add_argument("run_dirs", nargs="*", metavar="RUN_DIR", help="run directories, or folders of them")
    p.add_argument("--out", required=True, metavar="DIR", help="folder to write the three files into")
    p.add_argument(
        "--episodes",
        type=int,
        default=DEFAULT_GAP_EPISODES,
        metavar="N",
        help="placements per run and level (rounded up to whole blocks of the experiment's tests; default %(default)s)",
    )
    p.add_argument("--quiet", action="store_true", help="no progress line")
    p.add_argument(
        "--render-only",
        action="store_true",
        help="fly nothing: rebuild REALITY-GAP.md and reality-gap.png from DIR/reality-gap.json",
    )
    p.set_defaults(func=cmd_reality_gap)
