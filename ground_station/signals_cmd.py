"""``mav-gs signals RUN_DIR ... --out DIR``: what the signals of finished runs' teams carry.

Each RUN_DIR (a folder that is not a run directory stands for every run below it) is read, never
written; its experiment must have signals (``[world] signals`` >= 1), a run without them is
refused. Its best-ever team is flown in the batch world on held-out placements
(``evolve.study.signal_info``, docs/signals.md): the mutual information between a MAV's signal and
its own state and between the signal heard and the receiver's turn, each against a shuffled null,
and the captured % with the heard signals clamped to 0 and shuffled in time. Written into DIR,
each file atomically and only once every run is flown (a Ctrl-C leaves DIR as it was):
signals.json (every number, the command and its wall time), SIGNALS.md (the tables) and
signals.png (the ablation and the information). A progress line goes to stderr.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from evolve.study.signal_info import DEFAULT_SIGNAL_EPISODES, SHUFFLES
from ground_station.errors import UserError
from ground_station.study_files import provenance
from sitl.cli_help import FORMATTER, examples


def signal_runs(words: list[str]) -> list[Path]:
    """The run directories the words name (``reality_gap_cmd.resolve_runs``), each of an experiment
    with signals and a best_ever.npz; anything else is a UserError naming it."""
    from evolve import run_dir as rd
    from ground_station.reality_gap_cmd import resolve_runs

    runs = resolve_runs(words)
    for d in runs:
        try:
            cfg = rd.read_run_config(d)
        except (rd.RunDirError, OSError, ValueError) as exc:
            raise UserError(f"{d}: cannot read its {rd.CONFIG_FILE}: {exc}") from None
        if not cfg.world.signals:
            raise UserError(
                f"{d}: experiment {cfg.name} has no signals (world.signals = 0): nothing for mav-gs signals to study"
            )
        if not (d / rd.BEST_EVER_FILE).is_file():
            raise UserError(f"{d}: no {rd.BEST_EVER_FILE} (is the run finished?)")
    return runs


def _progress(done: int, total: int, text: str) -> None:
    end = "\n" if done == total else ""
    print(f"\rsignals: {done}/{total} steps  {text:<60}", end=end, file=sys.stderr, flush=True)


def _render_only(out: Path) -> int:
    """SIGNALS.md and signals.png rebuilt from ``out/signals.json`` (nothing flown)."""
    from evolve.study.signal_info import SIGNALS_FORMAT
    from evolve.study.signal_info_report import (
        SIGNALS_JSON,
        SIGNALS_MD,
        SIGNALS_PNG,
        render_markdown,
        render_png,
    )
    from ground_station.study_files import read_study_json
    from maps.files import atomic_write_bytes, atomic_write_text

    path = out / SIGNALS_JSON
    data = read_study_json(path, SIGNALS_FORMAT)
    atomic_write_text(out / SIGNALS_MD, render_markdown(data) + "\n")
    atomic_write_bytes(out / SIGNALS_PNG, render_png(data))
    print(f"wrote {out / SIGNALS_MD}, {out / SIGNALS_PNG} from {path}")
    return 0


def cmd_signals(args: argparse.Namespace) -> int:
    from evolve.study.signal_info import study
    from evolve.study.signal_info_report import (
        SIGNALS_JSON,
        SIGNALS_MD,
        SIGNALS_PNG,
        render_markdown,
        render_png,
    )
    from maps.files import atomic_write_bytes, atomic_write_json, atomic_write_text

    if args.episodes < 1:
        raise UserError(f"--episodes must be >= 1, got {args.episodes}")
    if args.shuffles < 1:
        raise UserError(f"--shuffles must be >= 1, got {args.shuffles}")
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise UserError(f"{out}: --out exists and is not a folder")
    if args.render_only:
        if args.run_dirs:
            raise UserError("--render-only takes no RUN_DIR: it reads DIR/signals.json")
        return _render_only(out)
    if not args.run_dirs:
        raise UserError("no RUN_DIR given (or --render-only to rebuild the note and plot)")
    runs = signal_runs(args.run_dirs)
    t0 = time.perf_counter()
    data = study(runs, args.episodes, args.shuffles, progress=None if args.quiet else _progress)
    words = ["mav-gs", "signals", *args.run_dirs, "--out", args.out, "--episodes", str(args.episodes)]
    if args.shuffles != SHUFFLES:
        words += ["--shuffles", str(args.shuffles)]
    data["provenance"] = provenance(words, t0)
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_json(out / SIGNALS_JSON, data)
    atomic_write_text(out / SIGNALS_MD, render_markdown(data) + "\n")
    atomic_write_bytes(out / SIGNALS_PNG, render_png(data))
    print(f"wrote {out / SIGNALS_JSON}, {out / SIGNALS_MD}, {out / SIGNALS_PNG} ({len(runs)} runs)")
    return 0


def register(sub) -> None:
    p = sub.add_parser(
        "signals",
        help="what finished runs' signals carry: mutual information, shuffled nulls, ablation (table, plot)",
        description=__doc__,
        formatter_class=FORMATTER,
        epilog=examples(
            "mav-gs signals runs/B-fixed-comm-s0 runs/B-fixed-comm-s1 --out results/signals",
            "mav-gs signals runs --out sig --episodes 48      # every run below runs/ (all with signals)",
            "mav-gs signals --out results/signals --render-only   # the note and plot from the JSON",
        ),
    )
    p.add_argument("run_dirs", nargs="*", metavar="RUN_DIR", help="run directories, or folders of them")
    p.add_argument("--out", required=True, metavar="DIR", help="folder to write the three files into")
    p.add_argument(
        "--episodes",
        type=int,
        default=DEFAULT_SIGNAL_EPISODES,
        metavar="N",
        help="placements per run (rounded up to whole blocks of the experiment's tests; default %(default)s)",
    )
    p.add_argument(
        "--shuffles",
        type=int,
        default=SHUFFLES,
        metavar="S",
        help="shuffles of each null (default %(default)s)",
    )
    p.add_argument("--quiet", action="store_true", help="no progress line")
    p.add_argument(
        "--render-only",
        action="store_true",
        help="fly nothing: rebuild SIGNALS.md and signals.png from DIR/signals.json",
    )
    p.set_defaults(func=cmd_signals)
