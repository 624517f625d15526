"""``mav-gs demo``: the main job on its defaults, end to end, in about a minute.

1. evolves a team briefly (experiment prelim-plain, a few dozen generations, run seed 0) into
   DIR/run (history.csv, best.npz, evolution.rrd, checkpoints);
2. flies the best team as a swarm of SITL processes (``mav-swarm up --record``) into DIR/flight;
   with ``--batch``, in the batch world instead (``mav-gs replay --record``);
3. prints where the recordings are and how to open them in rerun.

If the swarm cannot fly, the demo says so and exits non-zero: the batch world is no silent
stand-in for the main job (``--batch`` runs it when that is what is wanted).

DIR (default runs/demo) is replaced on every run: it is a demonstration, not a result.
"""

import argparse
import shutil
import subprocess
import sys
from pathlib import Path

from sitl.cli_help import FORMATTER, examples


def _gs(argv: list[str]) -> int:
    """``mav-gs ARGV`` in a child process, as the swarm step runs ``mav-swarm`` (the CLI imports
    this module, so this module does not import the CLI); a signal's death reads as exit 1."""
    rc = subprocess.call([sys.executable, "-m", "ground_station.cli", *argv])
    return rc if rc >= 0 else 1


def _demo(args: argparse.Namespace) -> int:
    out = Path(args.out)
    if out.exists():
        shutil.rmtree(out)
    run_dir, flight_dir = out / "run", out / "flight"
    evolve = [
        "evolve",
        "--experiment",
        args.experiment,
        "--generations",
        str(args.generations),
        "--seed",
        str(args.seed),
        "--out",
        str(run_dir),
    ]
    print(f"[1/2] mav-gs {' '.join(evolve)}", flush=True)
    rc = _gs(evolve)
    if rc:
        return rc
    genome = run_dir / "best.npz"
    if args.batch:
        replay = [
            "replay",
            str(genome),
            "--map",
            args.map,
            "--seed",
            str(args.episode_seed),
            "--record",
            str(flight_dir),
        ]
        print(f"[2/2] mav-gs {' '.join(replay)}", flush=True)
        rc = _gs(replay)
        if rc:
            return rc
    else:
        fly = [
            sys.executable,
            "-m",
            "sitl.swarm",
            "up",
            "--count",
            "4",
            "--genome",
            str(genome),
            "--map",
            args.map,
            "--seed",
            str(args.episode_seed),
            "--lockstep",
            "--record",
            str(flight_dir),
        ]
        print(f"[2/2] mav-swarm {' '.join(fly[3:])}", flush=True)
        rc = subprocess.call(fly)
        if rc:
            print(
                f"mav-gs demo: error: the swarm did not fly (mav-swarm exit {rc}); its logs are in "
                f"{flight_dir / 'logs'}. `mav-gs demo --batch` flies the team in the batch world instead.",
                file=sys.stderr,
            )
            return rc if rc > 0 else 1
    print("\nRecordings:")
    print(f"  evolution: {run_dir / 'evolution.rrd'}   (open: mav-gs view {run_dir / 'evolution.rrd'})")
    print(f"  flight:    {flight_dir / 'flight.rrd'}   (open: mav-gs view {flight_dir / 'flight.rrd'})")
    print(f"  outcome:   {flight_dir / 'outcome.json'}")
    return 0


def register(sub) -> None:
    p = sub.add_parser(
        "demo",
        help="evolve a team briefly, fly it, write the recordings (the main job)",
        description=__doc__,
        formatter_class=FORMATTER,
        epilog=examples(
            "mav-gs demo                     # runs/demo: the run and the swarm's flight",
            "mav-gs demo --batch             # the flight in the batch world instead",
            "mav-gs demo --generations 20 --out runs/quick-demo",
        ),
    )
    p.add_argument("--out", default="runs/demo", help="output directory, replaced (default: %(default)s)")
    p.add_argument("--experiment", default="prelim-plain", help="experiment to evolve (default: %(default)s)")
    p.add_argument("--generations", type=int, default=60, help="generations (default: %(default)s)")
    p.add_argument("--seed", type=int, default=0, help="run seed (default: %(default)s)")
    p.add_argument("--map", default="plain", help="map to fly on (default: %(default)s)")
    p.add_argument(
        "--episode-seed", type=int, default=1, help="episode seed of the flight (default: %(default)s)"
    )
    p.add_argument(
        "--batch",
        action="store_true",
        help="fly the team in the batch world (mav-gs replay) instead of the swarm of processes",
    )
    p.set_defaults(func=_demo)
