"""``mav-gs runs``: list the evolution run directories under folders, and compare their curves.

``mav-gs runs [FOLDER ...]`` finds every run directory below the folders (default: runs/ and
results/, those that exist), at any depth, and prints one aligned row per run: its path,
experiment, run seed, generations done / planned, the last generation's population success
(%), the best fitness of any generation (and which), the best team's success on fresh
placements when the run has a summary.json (study runs), and its status. ``--json`` prints the
same as a JSON list.

``mav-gs runs compare RUN [RUN ...]`` reads each run's history.csv (a folder that is not a run
directory stands for every run below it) and prints, per run and quantity, the last value, the
best value and the generation of the best; ``--out FILE.png`` plots the curves, one panel per
quantity and one line per run (legend: experiment and seed).

Status: ``finished`` (run.json says so and history.csv has every planned generation),
``running`` (an ``mav-gs evolve`` holds the directory's lock now), ``interrupted`` (stopped by
Ctrl-C, resumable with --resume) or ``unfinished`` (anything else: killed, crashed, or not yet
written). Reading never writes into a run directory.
"""

from __future__ import annotations

import argparse
import fcntl
import json
import math
import os
import re
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ground_station.errors import UserError
from sitl.cli_help import FORMATTER, examples

DEFAULT_FOLDERS = ("runs", "results")
SKIP_DIRS = {"checkpoints", "flights", "plots", "logs", "__pycache__"}

# --quantity NAME: (history.csv column, the plot's title, its y-axis unit, the best is the max).
QUANTITIES: dict[str, tuple[str, str, str, bool]] = {
    "success": ("success_pct", "success (% of tests, population mean)", "%", True),
    "best-team-success": ("best_team_success_pct", "the best team's success (% of tests)", "%", True),
    "hit": ("hit_pct", "hit (% of tests, population mean)", "%", True),
    "approach": ("approach_pct", "approach (% of tests, population mean)", "%", True),
    "fitness": ("fitness_max", "best fitness of the generation", "fitness", True),
    "fitness-mean": ("fitness_mean", "mean fitness of the generation", "fitness", True),
    "fitness-best-so-far": ("fitness_best_so_far", "best fitness so far", "fitness", True),
    "tag-distance": ("tag_distance_mean_m", "closest tag distance (population mean)", "m", False),
    "steps": ("steps_mean", "episode length (mean)", "steps", True),
    "agent-steps": ("agent_steps", "MAV-steps flown in the generation", "steps", True),
}
DEFAULT_QUANTITIES = ("fitness", "success")


@dataclass
class RunInfo:
    """One run directory as ``mav-gs runs`` lists it (``to_json`` for --json)."""

    path: Path
    experiment: str
    seed: int | None
    generations_done: int
    generations_planned: int | None
    final_success_pct: float | None
    best_fitness: float | None
    best_fitness_generation: int | None
    fresh_success_pct: float | None
    status: str

    def to_json(self) -> dict[str, Any]:
        d = {k: getattr(self, k) for k in self.__dataclass_fields__}
        d["path"] = str(self.path)
        return d


# --------------------------------------------------------------------------------------------
# Finding and reading run directories


def find_run_dirs(folders: Iterable[Path]) -> Iterator[Path]:
    """Every run directory at or below each folder, in sorted order, each once; a run
    directory's own sub-folders (checkpoints) are not searched, nor hidden or temporary ones."""
    from evolve import run_dir as rd

    seen: set[Path] = set()
    for top in folders:
        for here, dirs, _ in os.walk(top):
            d = Path(here)
            if rd.is_run_dir(d):
                dirs[:] = []
                if d.resolve() not in seen:
                    seen.add(d.resolve())
                    yield d
                continue
            dirs[:] = sorted(
                (n for n in dirs if not n.startswith(".") and not n.endswith(".tmp") and n not in SKIP_DIRS),
                key=_natural,
            )


def _natural(name: str) -> tuple:
    """'s2' before 's10': digits compare as numbers."""
    return tuple(int(t) if t.isdigit() else t for t in re.split(r"(\d+)", name))


def _locked(run: Path) -> bool:
    """Whether a process holds the run's lock (``evolve.trainer`` takes it for a run's lifetime)."""
    from evolve import run_dir as rd

    try:
        fh = open(run / rd.LOCK_FILE, "rb")  # noqa: SIM115 - closed below
    except OSError:
        return False
    with fh:
        try:
            fcntl.flock(fh.fileno(), fcntl.LOCK_SH | fcntl.LOCK_NB)
        except BlockingIOError:
            return True
        fcntl.flock(fh.fileno(), fcntl.LOCK_UN)
    return False


def _summary_success(run: Path) -> float | None:
    from evolve.study.summary import SUMMARY_FILE, SUMMARY_FORMAT

    try:
        data = json.loads((run / SUMMARY_FILE).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    if not isinstance(data, dict) or data.get("format") != SUMMARY_FORMAT:
        return None
    value = (data.get("fresh") or {}).get("success_pct")
    return _finite(value)


def read_run(run: Path) -> RunInfo:
    """What ``mav-gs runs`` shows of one run directory (a part it cannot read stays empty)."""
    from evolve import run_dir as rd

    meta = rd.read_run_json(run) or {}
    try:
        cfg = rd.read_run_config(run)
    except rd.RunDirError:
        cfg = None
    history = run / rd.HISTORY_FILE
    cols = rd.read_history_columns(history, ("success_pct", "fitness_max")) if history.is_file() else {}
    success, fitness = cols.get("success_pct"), cols.get("fitness_max")
    done = 0 if fitness is None else int(fitness.size)
    planned = cfg.budget.generations if cfg is not None else meta.get("generations")
    best_g = None if not done else int(fitness.argmax())
    state = meta.get("status")
    if state == rd.STATUS_FINISHED and planned is not None and done >= planned:
        status = "finished"
    elif _locked(run):
        status = "running"
    elif state == rd.STATUS_INTERRUPTED:
        status = "interrupted"
    else:
        status = "unfinished"
    seed = meta.get("run_seed")
    return RunInfo(
        path=run,
        experiment=str(meta.get("experiment") or (cfg.name if cfg is not None else run.name)),
        seed=int(seed) if isinstance(seed, int) else None,
        generations_done=done,
        generations_planned=None if planned is None else int(planned),
        final_success_pct=None if success is None or not success.size else _finite(success[-1]),
        best_fitness=None if best_g is None else _finite(fitness[best_g]),
        best_fitness_generation=best_g,
        fresh_success_pct=_summary_success(run),
        status=status,
    )


def list_runs(folders: Sequence[str | Path]) -> list[RunInfo]:
    """The runs below ``folders`` (default: those of DEFAULT_FOLDERS that exist)."""
    if folders:
        missing = [str(f) for f in folders if not Path(f).is_dir()]
        if missing:
            raise UserError(f"runs: no such folder: {', '.join(missing)}")
        tops = [Path(f) for f in folders]
    else:
        tops = [Path(f) for f in DEFAULT_FOLDERS if Path(f).is_dir()]
    return [read_run(d) for d in find_run_dirs(tops)]


# --------------------------------------------------------------------------------------------
# Comparing runs


@dataclass
class Curve:
    """One run's curve of one quantity: generations and values (NaN where not defined)."""

    run: Path
    label: str
    generations: list[int]
    values: list[float]
    best_is_max: bool

    @property
    def final(self) -> float | None:
        return _finite(self.values[-1]) if self.values else None

    def best(self) -> tuple[float | None, int | None]:
        """(the best finite value, its first generation), or (None, None)."""
        ok = [(v, g) for g, v in zip(self.generations, self.values) if math.isfinite(v)]
        if not ok:
            return None, None
        return (max if self.best_is_max else min)(ok, key=lambda vg: vg[0])  # the first of ties


@dataclass
class Comparison:
    """Per quantity (``QUANTITIES`` name), one ``Curve`` per run, in the runs' order."""

    runs: list[RunInfo]
    curves: dict[str, list[Curve]] = field(default_factory=dict)


def compare_runs(sources: Sequence[str | Path], quantities: Sequence[str]) -> Comparison:
    """The curves of ``quantities`` of every run named (a folder that is not a run directory
    stands for the runs below it). A run without a quantity's column (hit % of a run that is not
    cooperative) has no curve for it."""
    from evolve import run_dir as rd

    runs: list[Path] = []
    for src in sources:
        p = Path(src)
        if not p.is_dir():
            raise UserError(f"runs compare: {src}: no such run directory")
        found = list(find_run_dirs([p]))
        if not found:
            raise UserError(f"runs compare: {src}: no run directory (no config.toml or run.json) in it")
        runs += [d for d in found if d not in runs]
    infos = [read_run(d) for d in runs]
    labels = _labels(infos)
    out = Comparison(infos)
    for q in quantities:
        column, _, _, best_is_max = QUANTITIES[q]
        out.curves[q] = []
        for info, label in zip(infos, labels):
            history = info.path / rd.HISTORY_FILE
            rows = rd.read_history(history) if history.is_file() else []
            if rows and column in rows[0]:
                out.curves[q].append(
                    Curve(
                        info.path,
                        label,
                        [int(r["generation"]) for r in rows],
                        [float(r[column]) for r in rows],
                        best_is_max,
                    )
                )
    return out


def _labels(infos: Sequence[RunInfo]) -> list[str]:
    """'<experiment> s<seed>' per run; the run's path where two runs would read the same."""
    base = [f"{i.experiment} s{'?' if i.seed is None else i.seed}" for i in infos]
    return [str(i.path) if base.count(b) > 1 else b for i, b in zip(infos, base)]


def comparison_panels(comp: Comparison) -> list:
    """One ``evolve.study.plots.Panel`` per quantity with curves, one line per curve."""
    from evolve.study.plots import PALETTE, Panel, Series

    color = {
        info.path: PALETTE[i % len(PALETTE)] for i, info in enumerate(comp.runs)
    }  # a run's in every panel
    panels = []
    for q, curves in comp.curves.items():
        if not curves:
            continue
        _, title, unit, _ = QUANTITIES[q]
        panel = Panel(f"{title} per generation", "generation", unit, integer_x=True)
        for c in curves:
            panel.series.append(
                Series(c.label, _array(c.generations), _array(c.values), color[c.run], width=1)
            )
        panels.append(panel)
    return panels


def write_comparison_png(path: Path, comp: Comparison) -> list:
    """Plot ``comp`` into ``path`` (written whole or not at all); returns the panels drawn."""
    from evolve.study.plots import figure_png_bytes
    from maps.files import atomic_write_bytes

    panels = comparison_panels(comp)
    if not panels:
        raise UserError("runs compare: nothing to plot (the runs have no history rows of these quantities)")
    title = f"{len(comp.runs)} runs compared"
    atomic_write_bytes(path, figure_png_bytes(panels, title=title), durable=False)
    return panels


# --------------------------------------------------------------------------------------------
# Output


def _finite(v: Any) -> float | None:
    try:
        f = float(v)
    except (TypeError, ValueError):
        return None
    return f if math.isfinite(f) else None


def _array(values: Sequence[float]):  # noqa: ANN202 - a numpy array
    import numpy as np

    return np.asarray(values, dtype=np.float64)


def _num(v: float | None, spec: str = ".1f") -> str:
    return "-" if v is None else format(v, spec)


def aligned(header: Sequence[str], rows: Sequence[Sequence[str]], right: set[int]) -> str:
    """A plain-text table: columns padded to their widest cell, those in ``right`` right-aligned."""
    widths = [max(len(str(r[i])) for r in [header, *rows]) for i in range(len(header))]

    def line(cells: Sequence[str]) -> str:
        return "  ".join(
            (str(c).rjust(w) if i in right else str(c).ljust(w))
            for i, (c, w) in enumerate(zip(cells, widths))
        ).rstrip()

    return "\n".join([line(header), *(line(r) for r in rows)])


def runs_table(runs: Sequence[RunInfo]) -> str:
    header = (
        "run",
        "experiment",
        "seed",
        "generations",
        "success %",
        "best fitness",
        "(gen)",
        "fresh %",
        "status",
    )
    rows = [
        (
            str(r.path),
            r.experiment,
            "-" if r.seed is None else str(r.seed),
            f"{r.generations_done}/{'?' if r.generations_planned is None else r.generations_planned}",
            _num(r.final_success_pct),
            _num(r.best_fitness, ".2f"),
            "-" if r.best_fitness_generation is None else str(r.best_fitness_generation),
            _num(r.fresh_success_pct),
            r.status,
        )
        for r in runs
    ]
    return aligned(header, rows, right={2, 3, 4, 5, 6, 7})


def comparison_table(comp: Comparison) -> str:
    """Per run and quantity: generations, the last value, the best and the generation of the best."""
    header = ("run", "quantity", "generations", "final", "best", "best at gen")
    rows = []
    for q, curves in comp.curves.items():
        for c in curves:
            best, gen = c.best()
            rows.append(
                (c.label, q, str(len(c.values)), _num(c.final, ".2f"), _num(best, ".2f"), _num(gen, "d"))
            )
    return aligned(header, rows, right={2, 3, 4, 5})


def _json_text(obj: Any) -> str:
    from maps.files import json_safe

    return json.dumps(json_safe(obj), indent=2, allow_nan=False)


def cmd_runs(args: argparse.Namespace) -> int:
    words = list(args.words)
    if words[:1] == ["compare"]:
        return _compare(args, words[1:])
    if args.out is not None or args.quantity:
        raise UserError("runs: --out and --quantity belong to `mav-gs runs compare RUN ...`")
    runs = list_runs(words)
    if args.json:
        print(_json_text([r.to_json() for r in runs]))
    elif not runs:
        where = ", ".join(words) if words else " or ".join(f"{f}/" for f in DEFAULT_FOLDERS)
        print(f"no run directories under {where}")
    else:
        print(runs_table(runs))
    return 0


def _compare(args: argparse.Namespace, sources: list[str]) -> int:
    if not sources:
        raise UserError("runs compare: give one or more run directories (or folders of runs)")
    out = None if args.out is None else Path(args.out)
    if out is not None:
        if out.suffix.lower() != ".png":
            raise UserError(f"--out {out}: give a .png file name")
        if not out.parent.is_dir():
            raise UserError(f"--out {out}: no directory {out.parent}")
    quantities = list(dict.fromkeys(args.quantity or DEFAULT_QUANTITIES))
    comp = compare_runs(sources, quantities)
    if args.json:
        doc = {
            q: [
                dict(zip(("best", "best_generation"), c.best()), run=str(c.run), label=c.label, final=c.final)
                | {"values": c.values}
                for c in curves
            ]
            for q, curves in comp.curves.items()
        }
        print(_json_text(doc))
    else:
        print(comparison_table(comp))
    if out is not None:
        write_comparison_png(out, comp)
        if not args.json:
            print(f"plotted {out}")
    return 0


def register(sub) -> None:
    p = sub.add_parser(
        "runs",
        help="list run directories; `runs compare` their curves (table, PNG)",
        description=__doc__,
        formatter_class=FORMATTER,
        epilog=examples(
            "mav-gs runs                                    # every run under runs/ and results/",
            "mav-gs runs results/paper/A1 --json",
            "mav-gs runs compare runs/A3-s0 runs/A3-s1",
            "mav-gs runs compare results/paper/A1 results/paper/A2 --quantity success --out a1-a2.png",
        ),
    )
    p.add_argument(
        "words",
        nargs="*",
        metavar="FOLDER | compare RUN",
        help="folders to search for run directories (default: runs/ and results/); or `compare` "
        "followed by run directories (a folder of runs stands for every run in it)",
    )
    p.add_argument(
        "--json", action="store_true", help="print the list (or the comparison, with each curve) as JSON"
    )
    p.add_argument(
        "--quantity",
        action="append",
        choices=sorted(QUANTITIES),
        default=None,
        help="compare: a history quantity to compare, repeatable "
        f"(default: {' and '.join(DEFAULT_QUANTITIES)}); percentages are 0..100",
    )
    p.add_argument(
        "--out",
        metavar="FILE.png",
        default=None,
        help="compare: plot the curves into this PNG, one panel per quantity and one line per run",
    )
    p.set_defaults(func=cmd_runs)
