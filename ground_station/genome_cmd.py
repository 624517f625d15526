"""``mav-gs genome``: make and inspect genome files (random U[-1, 1] genomes to replay or fly)."""

import argparse
import json

import numpy as np

from autopilot.controller import make_controller
from autopilot.genome_file import GenomeFile, load_genome, save_genome
from autopilot.network import TAG_TRIGGERS, layout_for
from maps.constants import SIGNALS_MAX
from sitl.cli_help import FORMATTER, examples


def _random(args: argparse.Namespace) -> int:
    from evolve.config import HIDDEN_MAX
    from ground_station.errors import UserError

    if args.hidden is not None and not 1 <= args.hidden <= HIDDEN_MAX:
        raise UserError(
            f"--hidden must be in 1..{HIDDEN_MAX} (the bound of network.hidden), got {args.hidden}"
        )
    if not 0 <= args.signals <= SIGNALS_MAX:
        raise UserError(f"--signals must be in 0..{SIGNALS_MAX}, got {args.signals}")
    layout = layout_for(args.cooperative, args.hidden, args.signals)
    try:
        controller = make_controller(args.controller, layout.n_in, layout.n_hidden, layout.n_out)
    except ValueError as exc:
        raise UserError(f"--controller: {exc}") from None
    rng = np.random.default_rng(args.seed)
    genome = rng.uniform(-1.0, 1.0, controller.genome_length)
    path = save_genome(
        args.out,
        GenomeFile(
            genome=genome,
            layout=layout,
            experiment="random",
            provenance={"source": "mav-gs genome random", "seed": args.seed},
            tag_trigger=args.tag_trigger,
            controller=controller.name,
        ),
    )
    print(
        f"wrote {path}: random {controller.describe()} genome ({controller.genome_length} genes), seed "
        f"{args.seed}, tag trigger {args.tag_trigger}"
    )
    return 0


def _show(args: argparse.Namespace) -> int:
    gf = load_genome(args.genome)
    info = {
        "layout": gf.layout.describe(),
        "genes": int(gf.genome.size),
        "model_version": gf.model_version,
        "experiment": gf.experiment,
        "fitness": None if np.isnan(gf.fitness) else gf.fitness,
        "cooperative": gf.cooperative,
        "tag_trigger": gf.tag_trigger,
        "controller": gf.controller,
        "scenario": gf.scenario,  # null: not recorded (an older file, a random genome)
        "provenance": gf.provenance,
        "min": float(gf.genome.min()),
        "max": float(gf.genome.max()),
    }
    print(json.dumps(info, indent=2, allow_nan=False))
    return 0


def register(sub) -> None:
    p = sub.add_parser(
        "genome",
        help="make or inspect genome files",
        description=__doc__,
        formatter_class=FORMATTER,
        epilog=examples("mav-gs genome random --seed 1 --out g.npz", "mav-gs genome show g.npz"),
    )
    gsub = p.add_subparsers(dest="genome_command", metavar="ACTION")
    gsub.required = True
    r = gsub.add_parser(
        "random",
        help="write a random U[-1, 1] genome",
        description="Write a genome file of genes drawn uniformly from [-1, 1] (numpy's default "
        "generator, --seed),\nto replay (mav-gs replay) or fly (mav-swarm up --genome).",
        formatter_class=FORMATTER,
        epilog=examples(
            "mav-gs genome random --seed 1 --out g.npz",
            "mav-gs genome random --cooperative --out coop.npz   # for --cooperative",
            "mav-gs genome random --controller elman --tag-trigger rising --out elman.npz",
            "mav-gs genome random --cooperative --signals 1 --out comm.npz   # one signal channel",
        ),
    )
    r.add_argument("--seed", type=int, default=0, help="generator seed (default: %(default)s)")
    r.add_argument(
        "--cooperative", action="store_true", help="9-18-2 layout of experiment B (default 7-15-2)"
    )
    r.add_argument("--hidden", type=int, default=None, help="hidden neurons (default 15, or 18 cooperative)")
    r.add_argument(
        "--signals",
        type=int,
        default=0,
        metavar="K",
        help=f"signal channels to teammates (0 to {SIGNALS_MAX}; docs/MODEL.md, Signals): K more inputs "
        "and outputs (default: %(default)s)",
    )
    r.add_argument(
        "--tag-trigger",
        choices=TAG_TRIGGERS,
        default="level",
        help="when the tag fires: level (whenever its output is high) or rising (only when it turns "
        "high) (default: %(default)s)",
    )
    r.add_argument(
        "--controller",
        default="feedforward",
        help="feedforward (the paper's network), elman "
        "(recurrent), or module:Class of your own (default: %(default)s)",
    )
    r.add_argument("--out", required=True, metavar="FILE.npz", help="output .npz path")
    r.set_defaults(func=_random)
    s = gsub.add_parser(
        "show",
        help="print a genome file's layout and provenance",
        description="Print a genome file's layout, controller, tag trigger, experiment, fitness, "
        "scenario\n(the world it was evolved in; null: not recorded), provenance and gene range as JSON.",
        formatter_class=FORMATTER,
        epilog=examples("mav-gs genome show g.npz", "mav-gs genome show runs/A3-s0/best.npz"),
    )
    s.add_argument("genome", help="genome .npz")
    s.set_defaults(func=_show)
