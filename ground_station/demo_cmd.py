"""``mav-gs demo``: the main job on its defaults, end to end, in about a minute.

1. evolves a team briefly (experiment prelim-plain, a few dozen generations, run seed 0) into
   DIR/run (history.csv, best.npz, evolution.rrd, checkpoints);
2. flies the best team as a swarm of SITL processes (``mav-swarm up --record``) when the swarm is
   available, else in the batch world (``mav-gs replay --record``), into DIR/flight;
3. prints where the recordings are and how to open them in rerun.

DIR (default runs/demo) is replaced on every run: it is a demonstration, not a result.
"""

import argparse
import importlib.util
import shutil
import subprocess
import sys
from pathlib import Path


def _demo(args: argparse.Namespace) -> int:
    from ground_station.cli import main as gs_main

    out = Path(args.out)
    if out.exists():
        shutil.rmtree(out)
    run_dir, flight_dir = out / "run", out / "flight"
    evolve = ["evolve", "--experiment", args.experiment, "--generations", str(args.generations), "--seed",
              str(args.seed), "--out", str(run_dir)]
    print(f"[1/2] mav-gs {' '.join(evolve)}", flush=True)
    rc = gs_main(evolve)
    if rc:
        return rc
    genome = run_dir / "best.npz"
    fly = None
    if importlib.util.find_spec("sitl.swarm") is not None and not args.batch:
        fly = [sys.executable, "-m", "sitl.swarm", "up", "--count", "4", "--genome", str(genome), "--map", args.map,
               "--seed", str(args.episode_seed), "--lockstep", "--record", str(flight_dir)]
        print(f"[2/2] mav-swarm {' '.join(fly[3:])}", flush=True)
        rc = subprocess.call(fly)
        if rc:
            print(f"mav-gs demo: the swarm failed (exit {rc}); flying the team in the batch world instead",
                  file=sys.stderr)
            fly = None
    if fly is None:
        replay = ["replay", str(genome), "--map", args.map, "--seed", str(args.episode_seed), "--record", str(flight_dir)]
        print(f"[2/2] mav-gs {' '.join(replay)}", flush=True)
        rc = gs_main(replay)
        if rc:
            return rc
    print("\nRecordings:")
    print(f"  evolution: {run_dir / 'evolution.rrd'}   (open: mav-gs view {run_dir / 'evolution.rrd'})")
    print(f"  flight:    {flight_dir / 'flight.rrd'}   (open: mav-gs view {flight_dir / 'flight.rrd'})")
    print(f"  outcome:   {flight_dir / 'outcome.json'}")
    return 0


def register(sub) -> None:
    p = sub.add_parser("demo", help="evolve a team briefly, fly it, write the recordings (the main job)",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", default="runs/demo", help="output directory, replaced (default: %(default)s)")
    p.add_argument("--experiment", default="prelim-plain", help="experiment to evolve (default: %(default)s)")
    p.add_argument("--generations", type=int, default=60, help="generations (default: %(default)s)")
    p.add_argument("--seed", type=int, default=0, help="run seed (default: %(default)s)")
    p.add_argument("--map", default="plain", help="map to fly on (default: %(default)s)")
    p.add_argument("--episode-seed", type=int, default=1, help="episode seed of the flight (default: %(default)s)")
    p.add_argument("--batch", action="store_true", help="fly in the batch world even if the swarm is available")
    p.set_defaults(func=_demo)
