"""``mav-gs evolve`` (one evolution run into a run directory) and ``mav-gs experiments``.

    mav-gs evolve --experiment NAME|FILE.toml [--generations N] [--seed S] [--out DIR]
                  [--resume] [--force] [--quiet]
    mav-gs evolve --resume --out DIR          (experiment and seed from DIR)
    mav-gs experiments

S is the run seed (default 0): with the same experiment and seed, history.csv and best.npz are
byte-identical, interrupted and resumed or not. DIR defaults to ``runs/<experiment>-s<seed>``; its
files are described in ``evolve.run_dir``. A finished run is never overwritten without --force.
Ctrl-C finishes the current generation, writes a checkpoint, prints how to resume and exits 130.
A write the system refuses (a full disk, a read-only folder) ends the run with one line naming the
file and how to resume, and exit status 1; the run's files stay consistent.
The progress bar (stderr) shows the generation, best and mean fitness, the population's success %
and the ETA; --quiet turns it off.
"""

from __future__ import annotations

import argparse
import shlex
import sys
from pathlib import Path

from evolve.config import (
    ExperimentConfig,
    list_experiments,
    list_optimizer_experiments,
    list_variants,
    load_experiment,
    with_overrides,
)
from sitl.cli_help import FORMATTER, examples


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add ``evolve`` and ``experiments`` to the ``mav-gs`` parser."""
    p = subparsers.add_parser(
        "evolve",
        help="evolve a team controller (one run of an experiment)",
        description=__doc__,
        formatter_class=FORMATTER,
        epilog=examples(
            "mav-gs evolve --experiment A3 --seed 0         # into runs/A3-s0",
            "mav-gs evolve --resume --out runs/A3-s0        # continue where it stopped",
            "mav-gs evolve --experiment prelim-plain --set controller=elman --generations 50",
            "mav-gs evolve --experiment my_experiment.toml --out runs/mine --force",
        ),
    )
    p.add_argument(
        "--experiment",
        "-e",
        metavar="NAME|FILE.toml",
        default=None,
        help="a shipped experiment (see `mav-gs experiments`) or an experiment TOML file; "
        "optional with --resume (DIR's config.toml is used)",
    )
    p.add_argument("--generations", type=int, default=None, metavar="N", help="override budget.generations")
    p.add_argument(
        "--seed",
        type=int,
        default=None,
        metavar="S",
        help="run seed (default 0; with --resume, the run's own)",
    )
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        dest="overrides",
        help="change one key of the experiment, as in its file (repeatable): e.g. --set controller=elman, "
        "--set world.map=plain, --set population=40; the run's config.toml records it",
    )
    p.add_argument(
        "--out",
        type=Path,
        default=None,
        metavar="DIR",
        help="run directory (default runs/<experiment>-s<seed>)",
    )
    p.add_argument(
        "--resume",
        action="store_true",
        help="continue the run in DIR from its latest checkpoint (exactly as if never stopped)",
    )
    p.add_argument("--force", action="store_true", help="replace a run already in DIR, finished or not")
    p.add_argument("--quiet", "-q", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_evolve)

    e = subparsers.add_parser(
        "experiments",
        help="list the shipped experiments",
        description="List the shipped experiments (evolve/experiments/*.toml: the paper's) and "
        "their variants\n(evolve/experiments/variants/*.toml), one line each: the name to give "
        "`mav-gs evolve --experiment`\nand what it is.",
        formatter_class=FORMATTER,
        epilog=examples("mav-gs experiments           # then: mav-gs evolve --experiment NAME"),
    )
    e.set_defaults(func=cmd_experiments)


def cmd_experiments(args: argparse.Namespace) -> int:
    entries, variants, optimizers = list_experiments(), list_variants(), list_optimizer_experiments()
    width = max(len(name) for name, _ in entries + variants + optimizers)
    for name, description in entries:
        print(f"{name:<{width}}  {description}")
    if variants:
        print("\nVariants (evolve/experiments/variants/; not part of `--experiments all`):")
        for name, description in variants:
            print(f"{name:<{width}}  {description}")
    if optimizers:
        print(
            "\nOther optimizers (evolve/experiments/optimizers/; docs/optimizers.md; not part of `--experiments all`):"
        )
        for name, description in optimizers:
            print(f"{name:<{width}}  {description}")
    return 0


def parse_overrides(items: list[str]) -> dict:
    """``KEY=VALUE`` strings as config overrides; VALUE is read as a TOML value (``40``, ``0.5``,
    ``true``, ``"text"``) and, if it is not one, taken as a bare string (``elman``)."""
    import tomllib

    from ground_station.errors import UserError

    out = {}
    for item in items:
        key, sep, raw = item.partition("=")
        if not sep or not key.strip():
            raise UserError(f"--set {item!r}: expected KEY=VALUE (e.g. --set controller=elman)")
        try:
            value = tomllib.loads(f"v = {raw.strip()}")["v"]
        except tomllib.TOMLDecodeError:
            value = raw.strip()
        out[key.strip()] = value
    return out


def _resolve(args: argparse.Namespace) -> tuple[ExperimentConfig, int, Path]:
    from evolve import run_dir as rd
    from ground_station.errors import UserError

    if args.generations is not None and args.generations < 1:
        raise UserError(f"--generations must be >= 1, got {args.generations}")
    if args.seed is not None and not 0 <= args.seed < 1 << 63:
        raise UserError(f"--seed must be in [0, 2**63), got {args.seed}")
    if args.experiment is None:
        if not (args.resume and args.out is not None):
            raise UserError("give --experiment NAME|FILE.toml (or --resume --out DIR to continue a run)")
        cfg = rd.read_run_config(args.out)
        seed = rd.run_seed_of(args.out) if args.seed is None else args.seed
    else:
        cfg = load_experiment(args.experiment)
        seed = 0 if args.seed is None else args.seed
        if args.resume and args.seed is None and args.out is not None and rd.is_run_dir(args.out):
            seed = rd.run_seed_of(args.out)
    cfg = with_overrides(cfg, generations=args.generations, **parse_overrides(args.overrides))
    out = args.out if args.out is not None else rd.default_run_dir(cfg.name, seed)
    return cfg, seed, out


class _Progress:
    """tqdm bar on stderr: generation, best / mean fitness, success %, ETA. The bar starts when
    the trainer knows its first generation (a resume starts mid-way)."""

    def __init__(self, total: int, name: str, quiet: bool) -> None:
        self.total, self.name, self.quiet = total, name, quiet
        self.bar = None

    def start(self, generation: int) -> None:
        from tqdm import tqdm

        self.bar = tqdm(
            total=self.total,
            initial=generation,
            desc=self.name,
            unit="gen",
            file=sys.stderr,
            disable=self.quiet,
            dynamic_ncols=True,
            smoothing=0.1,
        )

    def __call__(self, row: dict, timings: object) -> None:
        if self.bar is None:
            self.start(int(row["generation"]))
        self.bar.set_postfix_str(
            f"gen {int(row['generation'])} best {row['fitness_max']:.1f} "
            f"mean {row['fitness_mean']:.1f} success {row['success_pct']:.1f}%",
            refresh=False,
        )
        self.bar.update(1)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


class _Recording:
    """``ground_station.recording.EvolutionRecorder`` whose failed writes (the rerun SDK raises a
    RuntimeError) are OSErrors naming evolution.rrd (``ground_station.errors.recording_write``)."""

    def __init__(self, path: Path, map_data, name: str, recording_id: str) -> None:  # noqa: ANN001
        from ground_station.errors import recording_write
        from ground_station.recording import EvolutionRecorder

        self.path, self._guard = path, recording_write
        with recording_write(path):
            self._rec = EvolutionRecorder(path, map_data, name, recording_id=recording_id)

    def log_generation(self, generation: int, row: dict) -> None:
        with self._guard(self.path):
            self._rec.log_generation(generation, row)

    def log_flight(self, generation: int, trace, slot: int, outcome: dict) -> None:  # noqa: ANN001
        with self._guard(self.path):
            self._rec.log_flight(generation, trace, slot, outcome)

    def close(self) -> None:
        with self._guard(self.path):
            self._rec.close()


def cmd_evolve(args: argparse.Namespace) -> int:
    from evolve import run_dir as rd
    from evolve.trainer import Trainer
    from sitl.cli_errors import EXIT_RUNTIME, os_error_line

    cfg, seed, out = _resolve(args)
    progress = _Progress(cfg.budget.generations, cfg.name, args.quiet)
    trainer = Trainer(
        cfg,
        seed,
        out,
        resume=args.resume,
        force=args.force,
        recorder_factory=_Recording,
        on_start=progress.start,
        on_generation=progress,
    )
    resume_cmd = f"mav-gs evolve --resume --out {shlex.quote(str(out))}"
    try:
        result = trainer.run()
    except KeyboardInterrupt:  # a second Ctrl-C: stopped mid-generation, the files are still consistent
        progress.close()
        print(f"mav-gs evolve: aborted; resume with: {resume_cmd}", file=sys.stderr)
        return 130
    except OSError as exc:  # a full disk or a read-only folder: the files are as a kill leaves them
        progress.close()
        # --force redoes everything; otherwise a run that got as far as run.json resumes (even
        # one killed before its config.toml: the trainer then starts it afresh).
        then = (
            f"resume with: {resume_cmd}"
            if rd.is_run_dir(out) and not args.force
            else "then run the same command again"
        )
        print(
            f"mav-gs evolve: error: {os_error_line(exc)}; the run's files are consistent: fix that, {then}",
            file=sys.stderr,
        )
        return EXIT_RUNTIME
    finally:
        progress.close()
    if result.already_finished:
        print(
            f"{out}: the run of {cfg.name} (seed {seed}) is already finished ({result.generations} "
            "generations); nothing to do (--force starts it over)"
        )
        return 0
    if result.interrupted:
        print(
            f"mav-gs evolve: stopped after generation {result.generations_done - 1} of {result.generations} "
            f"(checkpoint written); resume with: {resume_cmd}",
            file=sys.stderr,
        )
        return 130
    row = result.last_row or {}
    success = f", success {row['success_pct']:.1f}%" if "success_pct" in row else ""
    print(
        f"{cfg.name} seed {seed}: {result.generations} generations done in {result.wall_s:.1f} s; "
        f"best fitness {result.best_fitness:.2f} (generation {result.best_generation}){success}; {out}"
    )
    return 0
