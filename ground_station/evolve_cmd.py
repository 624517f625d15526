"""``mav-gs evolve``: evolution runs of an experiment, each into its own run directory.

    mav-gs evolve --experiment NAME|FILE.toml [--set KEY=VALUE ...] [--generations N]
                  [--seed S | --seeds LIST] [--out DIR] [--resume] [--force] [--quiet]
    mav-gs evolve --resume DIR [--generations N]      (experiment and seed from DIR)

S is the run seed (default 0): with the same experiment and seed, history.csv, best.npz and
best_ever.npz are byte-identical, interrupted and resumed or not. DIR defaults to
``runs/<experiment>-s<seed>``; its files are described in docs/file-formats.md. A map file of the
experiment (a path relative to the experiment file; one given by --set relative to the working
directory) is copied into DIR, so DIR replays and resumes wherever it is moved. Nothing is created
before the experiment, its map and its controller are checked. A finished run is never
overwritten without --force; ``--resume DIR --generations N`` extends it to N generations,
exactly as if it had been started with N (docs/workflow.md). ``--seeds 0-9`` (or ``0,3,5``) runs
one seed after the other, each into its own ``runs/<experiment>-s<seed>``, under one progress bar.
Ctrl-C finishes the current generation, writes a checkpoint, prints how to resume and exits 130
(finished seeds stay finished). A write the system refuses (a full disk, a read-only folder) ends
the run with one line naming the file and how to resume, and exit status 1; the run's files stay
consistent. The progress bar (stderr) shows the generation, best and mean fitness, the
population's success % and the ETA; --quiet turns it off.
"""

from __future__ import annotations

import argparse
import shlex
import sys
from pathlib import Path

from evolve.config import RUNS_MAX, ExperimentConfig, load_experiment, with_overrides
from ground_station.experiments_cmd import SET_HELP, parse_overrides
from sitl.cli_help import FORMATTER, examples

__all__ = ["parse_overrides", "parse_seeds", "register"]
_SEED_LIMIT = 1 << 63


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add ``evolve`` to the ``mav-gs`` parser."""
    p = subparsers.add_parser(
        "evolve",
        help="evolve a team controller (runs of an experiment)",
        description=__doc__,
        formatter_class=FORMATTER,
        epilog=examples(
            "mav-gs evolve --experiment A3 --seed 0         # into runs/A3-s0",
            "mav-gs evolve --resume runs/A3-s0              # continue where it stopped",
            "mav-gs evolve --resume runs/A3-s0 --generations 5000   # extend a finished run",
            "mav-gs evolve --experiment A3 --set world.map=my.geojson --set budget.generations=500",
            "mav-gs evolve --experiment prelim-plain --seeds 0-9 --generations 50",
            "mav-gs evolve --experiment prelim-plain --seeds 0-9 --generations 50 --resume  # after Ctrl-C",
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
    p.add_argument(
        "--generations",
        type=int,
        default=None,
        metavar="N",
        help="override budget.generations; with --resume of a finished run, N larger than its "
        "generations extends it",
    )
    p.add_argument(
        "--seed",
        type=int,
        default=None,
        metavar="S",
        help="run seed (default 0; with --resume, the run's own)",
    )
    p.add_argument(
        "--seeds",
        default=None,
        metavar="LIST",
        help="several runs, one per seed, one after the other: 0-9, 0,3,5 or 0-3,7; each into "
        "runs/<experiment>-s<seed> (not with --seed or --out)",
    )
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        dest="overrides",
        help=SET_HELP + "; the run's config.toml records it",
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
        nargs="?",
        const=True,
        default=False,
        metavar="DIR",
        help="continue the run in DIR (or --out's) from its latest checkpoint, exactly as if never "
        "stopped; with --seeds, continue each seed's run (and start those not begun)",
    )
    p.add_argument("--force", action="store_true", help="replace a run already in DIR, finished or not")
    p.add_argument("--quiet", "-q", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_evolve)


def parse_seeds(text: str) -> list[int]:
    """``--seeds``: comma-separated seeds and inclusive ranges (``0-9``, ``0,3,5``, ``0-3,7``),
    in the order given, each once; a UserError names what is wrong."""
    from ground_station.errors import UserError

    seeds: list[int] = []
    for part in text.split(","):
        lo_text, dash, hi_text = part.strip().partition("-")
        try:
            lo = int(lo_text)
            hi = int(hi_text) if dash else lo
        except ValueError:
            raise UserError(
                f"--seeds {text!r}: {part.strip()!r} is not a seed or a range A-B (e.g. 0-9 or 0,3,5)"
            ) from None
        if not (0 <= lo < _SEED_LIMIT and 0 <= hi < _SEED_LIMIT) or hi < lo:
            raise UserError(f"--seeds {text!r}: {part.strip()!r} must be seeds in [0, 2**63), low to high")
        if hi - lo + 1 + len(seeds) > RUNS_MAX:
            raise UserError(f"--seeds {text!r}: more than {RUNS_MAX} runs")
        seeds += [s for s in range(lo, hi + 1) if s not in seeds]
    return seeds


def _normalise_resume(args: argparse.Namespace) -> None:
    """``--resume DIR`` is ``--resume --out DIR``."""
    from ground_station.errors import UserError

    if isinstance(args.resume, str):
        if args.out is not None and Path(args.out) != Path(args.resume):
            raise UserError(f"--resume {args.resume} and --out {args.out} name two directories; give one")
        args.out, args.resume = Path(args.resume), True


def _resolve(args: argparse.Namespace) -> tuple[ExperimentConfig, int, Path]:
    from evolve import run_dir as rd
    from ground_station.errors import UserError

    if args.generations is not None and args.generations < 1:
        raise UserError(f"--generations must be >= 1, got {args.generations}")
    if args.seed is not None and not 0 <= args.seed < _SEED_LIMIT:
        raise UserError(f"--seed must be in [0, 2**63), got {args.seed}")
    if args.experiment is None:
        if not (args.resume and args.out is not None):
            raise UserError("give --experiment NAME|FILE.toml (or --resume DIR to continue a run)")
        cfg = rd.read_run_config(args.out)
        seed = rd.run_seed_of(args.out) if args.seed is None else args.seed
    else:
        cfg = load_experiment(args.experiment)
        seed = 0 if args.seed is None else args.seed
        if args.resume and args.seed is None and args.out is not None and rd.is_run_dir(args.out):
            seed = rd.run_seed_of(args.out)
    overrides = parse_overrides(args.overrides)
    if args.generations is not None:  # the flag is budget.generations, whichever spelling --set used
        overrides = {k: v for k, v in overrides.items() if k not in ("generations", "budget.generations")}
        overrides["budget.generations"] = args.generations
    cfg = with_overrides(cfg, **overrides)
    out = args.out if args.out is not None else rd.default_run_dir(cfg.name, seed)
    if args.resume and args.generations is not None and rd.is_finished(out):
        done = int((rd.read_run_json(out) or {}).get("generations_done", 0))
        if args.generations <= done:
            raise UserError(
                f"{out}: the run is finished with {done} generations; --generations {args.generations} "
                f"does not extend it (give more than {done})"
            )
    return cfg, seed, out


class _Progress:
    """One tqdm bar on stderr for every run of the command: generation, best / mean fitness,
    success %, ETA. It starts when the first trainer knows its first generation (a resume starts
    mid-way); a later run's resumed or finished generations are counted when it starts."""

    def __init__(self, total: int, name: str, quiet: bool) -> None:
        self.total, self.name, self.quiet = total, name, quiet
        self.bar = None

    def start(self, generation: int) -> None:
        from tqdm import tqdm

        if self.bar is not None:  # a later seed: skip the generations it had done
            if generation:
                self.bar.update(generation)
            return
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

    def describe(self, name: str) -> None:
        self.name = name
        if self.bar is not None:
            self.bar.set_description_str(name, refresh=False)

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
    from ground_station.errors import UserError

    _normalise_resume(args)
    if args.seeds is None:
        cfg, seed, out = _resolve(args)
        resume_cmd = f"mav-gs evolve --resume --out {shlex.quote(str(out))}"
        return _evolve_seeds(args, cfg, [(seed, out, bool(args.resume))], resume_cmd)
    if args.seed is not None or args.out is not None:
        raise UserError(
            "--seeds names each run's seed and directory (runs/<experiment>-s<seed>): not with --seed or --out"
        )
    if args.experiment is None:
        raise UserError("--seeds needs --experiment NAME|FILE.toml")
    seeds = parse_seeds(args.seeds)
    cfg, _, _ = _resolve(args)
    return _evolve_seeds(args, cfg, _plan_seeds(args, cfg, seeds), _seeds_resume_command(args))


def _plan_seeds(
    args: argparse.Namespace, cfg: ExperimentConfig, seeds: list[int]
) -> list[tuple[int, Path, bool]]:
    """(seed, run directory, resume) of every seed, checked before any run starts: without
    --resume or --force a directory that already holds a run is refused; with --resume a seed
    not begun yet is started."""
    from evolve import run_dir as rd
    from ground_station.errors import UserError

    plan = []
    for seed in seeds:
        out = rd.default_run_dir(cfg.name, seed)
        exists = rd.is_run_dir(out)
        if exists and not (args.resume or args.force):
            state = "a finished run" if rd.is_finished(out) else "an unfinished run"
            raise UserError(
                f"{out} holds {state}: add --resume to continue the seeds' runs (finished ones are kept), "
                "or --force to start them all over"
            )
        plan.append((seed, out, bool(args.resume) and exists))
    return plan


def _seeds_resume_command(args: argparse.Namespace) -> str:
    words = ["mav-gs", "evolve", "--experiment", str(args.experiment), "--seeds", args.seeds]
    for item in args.overrides:
        words += ["--set", item]
    if args.generations is not None:
        words += ["--generations", str(args.generations)]
    return shlex.join([*words, "--resume"])


def _evolve_seeds(
    args: argparse.Namespace, cfg: ExperimentConfig, plan: list[tuple[int, Path, bool]], resume_cmd: str
) -> int:
    """Run every (seed, directory, resume) of ``plan`` in turn under one progress bar; stop at the
    first interruption or error (the runs before it are complete and stay so)."""
    from evolve import run_dir as rd
    from evolve.trainer import Trainer
    from sitl.cli_errors import EXIT_RUNTIME, os_error_line

    n_gen = cfg.budget.generations
    progress = _Progress(n_gen * len(plan), cfg.name, args.quiet)
    several = len(plan) > 1
    try:
        for i, (seed, out, resume) in enumerate(plan):
            if several:
                progress.describe(f"{cfg.name} s{seed} ({i + 1}/{len(plan)})")
            trainer = Trainer(
                cfg,
                seed,
                out,
                resume=resume,
                force=args.force,
                recorder_factory=_Recording,
                on_start=progress.start,
                on_generation=progress,
            )
            try:
                result = trainer.run()
            except KeyboardInterrupt:  # a second Ctrl-C: stopped mid-generation, the files are consistent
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
            if result.already_finished:
                if progress.bar is None:
                    progress.start(0)
                progress.bar.update(n_gen)
                progress.bar.clear()
                print(
                    f"{out}: the run of {cfg.name} (seed {seed}) is already finished ({result.generations} "
                    "generations); nothing to do (--force starts it over)"
                )
                continue
            if result.interrupted:
                progress.close()
                print(
                    f"mav-gs evolve: stopped after generation {result.generations_done - 1} of "
                    f"{result.generations} of seed {seed} (checkpoint written); resume with: {resume_cmd}",
                    file=sys.stderr,
                )
                return 130
            row = result.last_row or {}
            success = f", success {row['success_pct']:.1f}%" if "success_pct" in row else ""
            if progress.bar is not None:
                progress.bar.clear()
            print(
                f"{cfg.name} seed {seed}: {result.generations} generations done in {result.wall_s:.1f} s; "
                f"best fitness {result.best_fitness:.2f} (generation {result.best_generation}){success}; {out}"
            )
    except KeyboardInterrupt:  # Ctrl-C between two runs: every run before is complete
        progress.close()
        print(f"mav-gs evolve: interrupted; resume with: {resume_cmd}", file=sys.stderr)
        return 130
    finally:
        progress.close()
    return 0
