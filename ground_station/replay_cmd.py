"""``mav-gs replay``: fly one episode of a genome in the batch world and report or record it.

The episode runs inside a batch of REPLAY_BATCH episodes (the others use the following seeds),
so a replay is exactly what evolution saw: batching can never change an episode. The source is
a genome file, or an evolution run directory with --generation and --test (the best team of
that generation on that test, recomputed exactly). A genome file is flown in the scenario it
records (the world it was evolved in: map, target, evader, beam, ...; one line on stderr says
which), each scenario flag given overriding its key with a warning; a file that records none
flies the flags' defaults. The outcome (--json, --record DIR's outcome.json) holds the scenario
flown and no NaN: a value that is not finite is null (``sitl.outcome``)."""

import argparse
import json
import shlex
import sys
from pathlib import Path

import numpy as np

from autopilot.genome_file import load_genome
from autopilot.network import layout_for
from ground_station.errors import UserError
from sitl.cli_help import FORMATTER, examples
from sitl.outcome import outcome_from_stats
from sitl.scenario_args import Scenario, add_scenario_args, scenario_for, scenario_with_genome
from sitl.settings import flag_of, world_flag_values

REPLAY_BATCH = 64


def run_replay(genome: np.ndarray, controller, scenario: Scenario, *, trace: bool = False):  # noqa: ANN001
    """(outcome dict, evaluator, stats, trace or None) of the scenario's episode, flown by
    ``controller`` (an ``autopilot.controller.Controller``) in the scenario's world settings."""
    from evolve.evaluator import BatchEvaluator

    ev = BatchEvaluator(scenario.world, n_hidden=controller.n_hidden, controller=controller)
    seeds = np.array([scenario.seed + i for i in range(REPLAY_BATCH)], dtype=np.uint64)
    targets = np.array([scenario.target_xy()] + [ev.target_for_seed(int(s)) for s in seeds[1:]])
    stats, tr = ev.evaluate(genome[None, :], seeds, targets=targets, trace_episodes=[0] if trace else ())
    out = outcome_from_stats(
        stats,
        0,
        map_name=scenario.map_data.name,
        seed=scenario.seed,
        cooperative=scenario.cooperative,
        scenario=scenario.world.to_record(),
    )
    return out, ev, stats, tr


def _source(args) -> tuple[np.ndarray, object, Scenario, str, list[str]]:
    """(genome, controller, scenario, label, lines for stderr) of a genome file or a run's test."""
    src = Path(args.source)
    if src.is_dir():
        if args.generation is None or args.test is None:
            raise UserError(f"{src} is a run directory: give --generation G and --test T")
        from evolve.replay import resolve_replay

        rs = resolve_replay(src, args.generation, args.test)
        ignored = [flag_of(k) for k, v in world_flag_values(args).items() if v is not None]
        notes = (
            [f"warning: {', '.join(ignored)} ignored: a run's test flies the run's scenario"]
            if ignored
            else []
        )
        scenario = scenario_for(
            rs.world, int(rs.seed), args.target_at
        )  # of the flags only --target-at applies
        return (
            np.asarray(rs.genome, dtype=np.float64),
            rs.layout,
            scenario,
            f"{src} gen {args.generation} test {args.test}",
            notes,
        )
    if args.generation is not None or args.test is not None:
        raise UserError("--generation and --test need a run directory, not a genome file")
    gf = load_genome(src)
    if args.cooperative and not gf.cooperative:
        raise UserError(
            f"{src}: a {gf.layout.describe()} genome needs no --cooperative "
            f"(layout {layout_for(True).describe()} was asked for)"
        )
    gs = scenario_with_genome(
        args,
        gf.scenario,
        source=str(src),
        tag_trigger=gf.tag_trigger,
        cooperative=gf.cooperative,
        signals=gf.signals,
    )
    return gf.genome, gf.make_controller(), gs.scenario, str(src), [gs.line, *gs.warnings]


def outcome_text(out: dict) -> str:
    """The outcome as JSON text: indented, and strict (no NaN: ``sitl.outcome`` writes null)."""
    return json.dumps(out, indent=2, allow_nan=False) + "\n"


def _f(value: float | None, spec: str) -> str:
    """A number of the outcome for the text report; null (not finite) reads "nan"."""
    return "nan" if value is None else format(value, spec)


def tag_words(distance_m: float) -> str:
    """A fired tag, worded by its outcome: within TAG_RADIUS_M of the target it hit (the world's
    rule, ``sitl.world.resolve_tags``), farther it missed."""
    from sitl.params import TAG_RADIUS_M

    if distance_m <= TAG_RADIUS_M:
        return f"hit the target: tag {distance_m:.2f} m from it (tag radius {TAG_RADIUS_M:g} m)"
    return f"missed: tag {distance_m:.2f} m from the target (tag radius {TAG_RADIUS_M:g} m)"


def run_name(source: Path, generation: int | None) -> str:
    """What flew, for the recording's name: '<experiment>-s<run seed> gen <G>' of a run
    directory or an evolved genome file (its provenance), else the genome file's stem."""
    if source.is_dir():
        from evolve import run_dir as rd

        return f"{rd.read_run_config(source).name}-s{rd.run_seed_of(source)} gen {generation}"
    gf = load_genome(source)
    prov = gf.provenance
    if not gf.experiment or "run_seed" not in prov:
        return source.stem
    gen = f" gen {prov['generation']}" if "generation" in prov else ""
    return f"{gf.experiment}-s{prov['run_seed']}{gen}"


def write_record(rec: Path, scenario: Scenario, tr, out: dict, run: str | None = None) -> Path:  # noqa: ANN001
    """DIR/flight.rrd, then DIR/outcome.json (its presence says the record is complete), each
    written whole or not at all; the recording is named after ``run`` and the episode seed. An
    OSError (full disk, read-only) names the file, and a DIR this call made is removed again.
    Returns the .rrd's path."""
    from ground_station.errors import recording_write
    from ground_station.recording import write_flight_rrd
    from maps.files import atomic_write_text

    if rec.exists() and not rec.is_dir():
        raise UserError(f"--record {rec}: not a directory")
    made = not rec.exists()
    rec.mkdir(parents=True, exist_ok=True)
    try:
        with recording_write(rec / "flight.rrd"):
            rrd = write_flight_rrd(rec / "flight.rrd", scenario.map_data, tr, 0, out, run=run)
        atomic_write_text(rec / "outcome.json", outcome_text(out), durable=False)
    except OSError:
        if made and not any(rec.iterdir()):
            rec.rmdir()
        raise
    return rrd


def _replay(args: argparse.Namespace) -> int:
    genome, controller, scenario, label, notes = _source(args)
    out, ev, stats, tr = run_replay(genome, controller, scenario, trace=args.record is not None)
    if args.record is not None:
        rrd = write_record(Path(args.record), scenario, tr, out, run_name(Path(args.source), args.generation))
    # On stderr, so that stdout stays the report (or the JSON); once the flight is done, so that an
    # error is the one line a failed command prints.
    for line in notes:
        print(f"mav-gs replay: {line}", file=sys.stderr)
    if args.json:
        sys.stdout.write(outcome_text(out))
    else:
        t = out["target"]
        print(
            f"{label} on {out['map']} seed {out['seed']}: {out['steps']} steps, target {t['state']}, "
            f"ending at ({_f(t['position_m'][0], '.1f')}, {_f(t['position_m'][1], '.1f')})"
        )
        for m in out["mavs"]:
            extra = f"; {tag_words(m['tag_distance_m'])}" if m["tag_distance_m"] is not None else ""
            print(
                f"  MAV {m['id']}: {m['end_reason']} at step {m['end_step']}, energy "
                f"{_f(m['energy_left'], '.2f')}{extra}"
            )
        if args.record is not None:
            print(f"recorded {rrd} (open with: mav-gs view {shlex.quote(str(rrd))})")
    return 0


def register(sub) -> None:
    p = sub.add_parser(
        "replay",
        help="fly one episode of a genome in the batch world",
        description=__doc__,
        formatter_class=FORMATTER,
        epilog=examples(
            "mav-gs replay runs/A3-s0/best.npz --seed 1     # in the scenario it was evolved in",
            "mav-gs replay g.npz --map plain --seed 1",
            "mav-gs replay runs/A3-s0/best.npz --target evader --evader-speed-divisor 4 --seed 7 "
            "--record flights/a3",
            "mav-gs replay runs/A3-s0 --generation 120 --test 2 --json",
            "mav-gs replay g.npz --map plain --target-at 300,200 --json",
        ),
    )
    p.add_argument("source", help="genome .npz, or an evolution run directory (with --generation and --test)")
    p.add_argument("--generation", type=int, default=None, help="run directory: generation to replay")
    p.add_argument("--test", type=int, default=None, help="run directory: test index within the generation")
    add_scenario_args(p, map_default="downtown", from_genome=True)
    p.add_argument("--record", metavar="DIR", default=None, help="write DIR/flight.rrd and DIR/outcome.json")
    p.add_argument("--json", action="store_true", help="print the outcome as JSON")
    p.set_defaults(func=_replay)
