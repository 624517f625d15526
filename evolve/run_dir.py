"""The run directory of one evolution run: its files, checkpoints, history and replay lookups.

Layout of ``DIR`` (default ``runs/<experiment>-s<seed>``)::

    config.toml               the resolved experiment, every key written (``evolve.config.to_toml``)
    history.csv               one row per evaluated generation (columns: ``history_columns``)
    best.npz                  the best team of the last generation (``autopilot.genome_file``)
    best_ever.npz             the best team of any generation so far (the optimizer's best;
                              its generation and fitness in the provenance)
    map.geojson               a copy of the map file, when ``world.map`` names a file (not a
                              packaged map): config.toml then says ``map = "map.geojson"``, which
                              resolves against the run directory, so the directory replays and
                              resumes wherever it is moved
    map-K.geojson             the same for entry K of ``world.maps`` that names a file
    run.json                  provenance: run seed, status, versions, host, git commit, the map's
                              name and content digest, sessions and wall times; the only file
                              that holds wall-clock values
    evolution.rrd             rerun recording: fitness curves on a ``generation`` timeline, the
                              map, the best team's flight every ``record.flights_every`` generations
    checkpoints/gen-NNNNNN.npz  optimizer state after N generations (the population of
                              generation N), every ``record.checkpoint_every`` generations and at
                              the end; all are kept (about 8 bytes x population x genes each)

Determinism: history.csv, best.npz and best_ever.npz depend only on (config, run seed) and the code, never on
time, host, directory or interruptions. A checkpoint records the byte length and SHA-256 of
history.csv as it stood when the checkpoint was written, so a resume can check that prefix,
truncate the file to it and recompute the generations after it bit for bit; a checkpoint whose
prefix does not match is skipped for an earlier one (generation 0 needs no checkpoint: the
initial population is a pure function of the run seed).

Replaying a generation of a run (``resolve_replay``) lives in ``evolve/replay.py``: it needs the
trainer, which imports this module.
"""

from __future__ import annotations

import csv
import dataclasses
import hashlib
import io
import json
import os
import re
import tempfile
import zipfile
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from evolve.config import (
    ConfigError,
    ExperimentConfig,
    loads_experiment,
    map_is_file,
    to_dict,
    to_toml,
)
from evolve.opt_state import OptState, state_from_dict, state_to_dict
from maps.files import atomic_write_bytes, atomic_write_json, atomic_write_text

CONFIG_FILE = "config.toml"
HISTORY_FILE = "history.csv"
BEST_FILE = "best.npz"
BEST_EVER_FILE = "best_ever.npz"
MAP_FILE = "map.geojson"
_MAP_COPY_RE = re.compile(r"^map-\d+\.geojson$")  # copies of world.maps files (map_copy_name)
RUN_FILE = "run.json"
RECORDING_FILE = "evolution.rrd"
CHECKPOINT_DIR = "checkpoints"
LOCK_FILE = ".lock"
RUN_FILES = (CONFIG_FILE, HISTORY_FILE, BEST_FILE, BEST_EVER_FILE, MAP_FILE, RUN_FILE, RECORDING_FILE)

CHECKPOINT_FORMAT = "mavswarm-checkpoint"
CHECKPOINT_VERSION = 1
RUN_FORMAT = "mavswarm-run"
_CHECKPOINT_RE = re.compile(r"^gen-(\d{6,})\.npz$")

STATUS_RUNNING = "running"
STATUS_INTERRUPTED = "interrupted"
STATUS_FINISHED = "finished"


class RunDirError(ValueError):
    """A run directory that cannot be used as asked (finished, foreign, different config, ...);
    the CLI prints it as one line with exit status 2."""

    user_facing = True


def default_run_dir(experiment: str, run_seed: int) -> Path:
    """``runs/<experiment>-s<seed>``, relative to the working directory."""
    return Path("runs") / f"{experiment}-s{int(run_seed)}"


# Atomic writes: maps.files (re-exported here for the run directory's callers).
def npz_bytes(arrays: Mapping[str, np.ndarray]) -> bytes:
    """``np.savez`` into memory (entries dated 1980-01-01 by zipfile: the bytes depend only on the arrays)."""
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    return buf.getvalue()


# ----------------------------------------------------------------------------------------------
# history.csv
# ----------------------------------------------------------------------------------------------
def history_columns(cooperative: bool) -> tuple[str, ...]:
    """history.csv columns. Fitness is higher-is-better. ``_pct`` columns and distances are
    population means of ``evolve.fitness.team_summary`` (per team over its tests), except
    ``tag_distance_min_m`` (the population's minimum) and the ``best_team_`` columns:

    generation           0-based
    fitness_max          best team's fitness this generation
    fitness_mean         population mean fitness
    fitness_best_so_far  highest fitness of any team in generations 0..g (optimizer bookkeeping)
    success_pct          population mean of the % of tests that captured the target
    hit_pct, approach_pct  (cooperative only) % of tests hit / approached
    tag_distance_mean_m  mean over teams (that tagged at all) of their mean closest-tag distance
    tag_distance_min_m   smallest closest-tag distance in the population; nan if nobody tagged
    best_team            index of the best team in the generation (first of ties)
    best_team_success_pct  its success %
    steps_mean           mean episode length, steps
    agent_steps          MAV-steps flown in the generation (sum of every MAV's end_step)
    """
    cols = ["generation", "fitness_max", "fitness_mean", "fitness_best_so_far", "success_pct"]
    if cooperative:
        cols += ["hit_pct", "approach_pct"]
    cols += [
        "tag_distance_mean_m",
        "tag_distance_min_m",
        "best_team",
        "best_team_success_pct",
        "steps_mean",
        "agent_steps",
    ]
    return tuple(cols)


def format_value(value: float | int) -> str:
    """A history.csv cell: integers as is, floats in Python's shortest round-tripping form."""
    if isinstance(value, (int, np.integer)):
        return str(int(value))
    return repr(float(value))


def history_line(columns: tuple[str, ...], row: Mapping[str, float | int]) -> str:
    return ",".join(format_value(row[c]) for c in columns) + "\n"


def history_header(columns: tuple[str, ...]) -> str:
    return ",".join(columns) + "\n"


def read_history(path: Path) -> list[dict[str, float]]:
    """The complete rows of a history.csv (a torn last line is dropped), values as floats
    (``generation``, ``best_team`` and ``agent_steps`` as ints)."""
    text = Path(path).read_text(encoding="utf-8")
    lines = text.split("\n")
    complete = lines[:-1]  # the part after the last newline is torn or empty
    rows: list[dict[str, float]] = []
    if not complete:
        return rows
    reader = csv.reader(complete)
    header = next(reader)
    for values in reader:
        if len(values) != len(header):
            break
        row: dict[str, float] = {}
        for name, v in zip(header, values):
            try:
                row[name] = int(v) if name in ("generation", "best_team", "agent_steps") else float(v)
            except ValueError:
                raise RunDirError(
                    f"{path}: row {len(rows) + 1}, column '{name}': not a number ({v!r})"
                ) from None
        rows.append(row)
    return rows


def sha256_prefix(path: Path, n_bytes: int) -> str | None:
    """SHA-256 hex of the first ``n_bytes`` of the file, or None if it is shorter or missing."""
    try:
        with open(path, "rb") as fh:
            data = fh.read(n_bytes)
    except OSError:
        return None
    if len(data) != n_bytes:
        return None
    return hashlib.sha256(data).hexdigest()


# ----------------------------------------------------------------------------------------------
# Checkpoints
# ----------------------------------------------------------------------------------------------
@dataclass(eq=False)
class Checkpoint:
    """What a run needs to continue after ``generation`` generations (0..generation-1 done).

    state             optimizer state holding the population of ``generation``
    run_seed          the run seed
    config_sha256     SHA-256 of config.toml's text
    history_bytes     length of history.csv (header + ``generation`` rows) when written
    history_sha256    SHA-256 of those bytes
    last_best_genome  (G,) best team of generation - 1 (empty at generation 0)
    last_best_fitness its fitness (nan at generation 0)
    last_best_generation  generation - 1
    flight_generations  (F,) int64 generations whose best team's flight is in evolution.rrd
    flight_genomes    (F, G) those teams' genomes, to re-simulate the flights on resume
    """

    state: OptState
    run_seed: int
    config_sha256: str
    history_bytes: int
    history_sha256: str
    last_best_genome: np.ndarray
    last_best_fitness: float
    flight_generations: np.ndarray
    flight_genomes: np.ndarray

    @property
    def generation(self) -> int:
        return int(self.state.generation)


def checkpoint_path(run_dir: Path, generation: int) -> Path:
    return Path(run_dir) / CHECKPOINT_DIR / f"gen-{int(generation):06d}.npz"


def write_checkpoint(run_dir: Path, ckpt: Checkpoint) -> Path:
    """Atomically write ``checkpoints/gen-NNNNNN.npz`` and return its path."""
    arrays: dict[str, np.ndarray] = {
        "format": np.array(CHECKPOINT_FORMAT),
        "version": np.array(CHECKPOINT_VERSION, dtype=np.int64),
        "run_seed": np.array(ckpt.run_seed, dtype=np.uint64),
        "config_sha256": np.array(ckpt.config_sha256),
        "history_bytes": np.array(ckpt.history_bytes, dtype=np.int64),
        "history_sha256": np.array(ckpt.history_sha256),
        "last_best_genome": np.asarray(ckpt.last_best_genome, dtype=np.float64),
        "last_best_fitness": np.array(ckpt.last_best_fitness, dtype=np.float64),
        "flight_generations": np.asarray(ckpt.flight_generations, dtype=np.int64),
        "flight_genomes": np.asarray(ckpt.flight_genomes, dtype=np.float64),
    }
    for key, value in state_to_dict(ckpt.state).items():
        arrays[f"opt_{key}"] = value
    path = checkpoint_path(run_dir, ckpt.generation)
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(path, npz_bytes(arrays))
    return path


def read_checkpoint(path: Path) -> Checkpoint:
    """Load one checkpoint; a RunDirError names the file if it is not a valid one."""
    try:
        with np.load(path, allow_pickle=False) as z:
            d = {k: z[k] for k in z.files}
        if str(d["format"]) != CHECKPOINT_FORMAT or int(d["version"]) != CHECKPOINT_VERSION:
            raise ValueError(f"format {str(d['format'])!r} version {int(d['version'])}")
        state = state_from_dict({k[4:]: v for k, v in d.items() if k.startswith("opt_")})
        flights = np.asarray(d["flight_genomes"], dtype=np.float64)
        if flights.ndim != 2:
            flights = flights.reshape(0, state.population.shape[1])
        return Checkpoint(
            state=state,
            run_seed=int(d["run_seed"]),
            config_sha256=str(d["config_sha256"]),
            history_bytes=int(d["history_bytes"]),
            history_sha256=str(d["history_sha256"]),
            last_best_genome=np.asarray(d["last_best_genome"], dtype=np.float64),
            last_best_fitness=float(d["last_best_fitness"]),
            flight_generations=np.asarray(d["flight_generations"], dtype=np.int64),
            flight_genomes=flights,
        )
    except (OSError, KeyError, ValueError, zipfile.BadZipFile, EOFError) as exc:
        raise RunDirError(f"{path}: not a valid checkpoint: {exc}") from None


def checkpoint_generations(run_dir: Path) -> list[int]:
    """Generations that have a checkpoint file, ascending (temporary files are ignored)."""
    folder = Path(run_dir) / CHECKPOINT_DIR
    if not folder.is_dir():
        return []
    gens = [int(m.group(1)) for p in folder.iterdir() if (m := _CHECKPOINT_RE.match(p.name))]
    return sorted(gens)


def iter_checkpoints_desc(run_dir: Path, at_most: int | None = None) -> Iterator[tuple[int, Path]]:
    for g in reversed(checkpoint_generations(run_dir)):
        if at_most is None or g <= at_most:
            yield g, checkpoint_path(run_dir, g)


def config_sha256(cfg: ExperimentConfig) -> str:
    return hashlib.sha256(to_toml(cfg).encode("utf-8")).hexdigest()


def latest_resumable(run_dir: Path, cfg: ExperimentConfig, run_seed: int) -> Checkpoint | None:
    """The latest checkpoint that belongs to this (config, seed) and whose history.csv prefix is
    intact; None if there is none (the run restarts from generation 0)."""
    want_cfg = config_sha256(cfg)
    history = Path(run_dir) / HISTORY_FILE
    for _, path in iter_checkpoints_desc(run_dir):
        try:
            ckpt = read_checkpoint(path)
        except RunDirError:
            continue
        if ckpt.run_seed != run_seed or ckpt.config_sha256 != want_cfg:
            continue
        if sha256_prefix(history, ckpt.history_bytes) != ckpt.history_sha256:
            continue
        return ckpt
    return None


def retarget_checkpoints(
    run_dir: Path, old_sha256: str, new_sha256: str, is_flight_generation: Callable[[int], bool]
) -> int:
    """Make the checkpoints of a run whose budget changed (``mav-gs evolve --resume --generations
    N``) what a run with the new budget writes: each one written under the old config digest gets
    the new one, and keeps the flights the new budget records (``is_flight_generation``: a shorter
    budget also flies its last generation, a longer one does not). The optimizer state, the
    history prefix and the last best team depend on (run seed, generation) only and stay as they
    are. Checkpoints already rewritten are left alone, so a repeat after a kill is harmless.
    Returns how many were rewritten."""
    count = 0
    for _, path in iter_checkpoints_desc(run_dir):
        try:
            ckpt = read_checkpoint(path)
        except RunDirError:
            continue
        if ckpt.config_sha256 != old_sha256:
            continue
        keep = np.array([is_flight_generation(int(g)) for g in ckpt.flight_generations], dtype=bool)
        ckpt.config_sha256 = new_sha256
        ckpt.flight_generations = ckpt.flight_generations[keep]
        ckpt.flight_genomes = ckpt.flight_genomes[keep]
        write_checkpoint(run_dir, ckpt)
        count += 1
    return count


# ----------------------------------------------------------------------------------------------
# Run metadata, config comparison, directory state
# ----------------------------------------------------------------------------------------------
def read_run_json(run_dir: Path) -> dict[str, Any] | None:
    path = Path(run_dir) / RUN_FILE
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError):
        return None
    return data if isinstance(data, dict) and data.get("format") == RUN_FORMAT else None


def read_run_config(run_dir: Path) -> ExperimentConfig:
    """The run's config.toml; a relative map path in it (``map.geojson``) is relative to the run
    directory, wherever that now is."""
    path = Path(run_dir) / CONFIG_FILE
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise RunDirError(
            f"{run_dir}: no readable {CONFIG_FILE} ({exc.strerror or exc}); is this a run directory?"
        ) from None
    try:
        return loads_experiment(text, source=str(path), record=True, base_dir=Path(run_dir).absolute())
    except ConfigError as exc:
        raise RunDirError(str(exc)) from None


def map_copy_name(k: int, several: bool) -> str:
    """The run directory's copy of map file k: ``map.geojson`` for ``world.map``, ``map-K.geojson``
    for entry K of ``world.maps`` (``several``)."""
    return f"map-{k}.geojson" if several else MAP_FILE


def run_form(cfg: ExperimentConfig, run_dir: Path) -> ExperimentConfig:
    """``cfg`` as the run in ``run_dir`` records it: a map file becomes the run directory's copy
    (``map = "map.geojson"``; ``map-K.geojson`` in ``world.maps``), so config.toml (and the config
    digest of every checkpoint) does not depend on where the maps or the run directory were."""
    if cfg.world.maps:
        maps = tuple(map_copy_name(k, True) if map_is_file(v) else v for k, v in enumerate(cfg.world.maps))
        cfg = dataclasses.replace(cfg, world=dataclasses.replace(cfg.world, maps=maps))
    elif map_is_file(cfg.world.map):
        cfg = dataclasses.replace(cfg, world=dataclasses.replace(cfg.world, map=MAP_FILE))
    return dataclasses.replace(cfg, base_dir=Path(run_dir).absolute())


def run_seed_of(run_dir: Path) -> int:
    meta = read_run_json(run_dir)
    if meta is None or not isinstance(meta.get("run_seed"), int):
        raise RunDirError(f"{run_dir}: no valid {RUN_FILE} with the run seed; is this a run directory?")
    return int(meta["run_seed"])


def _flatten(d: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in d.items():
        if isinstance(v, Mapping):
            out.update(_flatten(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def config_differences(saved: ExperimentConfig, given: ExperimentConfig) -> list[str]:
    """'key (run: X, given: Y)' for every dotted key whose value differs, sorted."""
    a, b = _flatten(to_dict(saved)), _flatten(to_dict(given))
    out = []
    for key in sorted(set(a) | set(b)):
        va, vb = a.get(key, "(not set)"), b.get(key, "(not set)")
        if va != vb:
            out.append(f"{key} (run: {va!r}, given: {vb!r})")
    return out


def is_run_dir(run_dir: Path) -> bool:
    return (Path(run_dir) / CONFIG_FILE).is_file() or (Path(run_dir) / RUN_FILE).is_file()


def is_finished(run_dir: Path) -> bool:
    meta = read_run_json(run_dir)
    return meta is not None and meta.get("status") == STATUS_FINISHED


def clear_run_files(run_dir: Path) -> None:
    """Remove this project's run files (not anything else a user put in the directory)."""
    run_dir = Path(run_dir)
    for name in RUN_FILES:
        (run_dir / name).unlink(missing_ok=True)
    for p in run_dir.glob("map-*.geojson"):
        if _MAP_COPY_RE.match(p.name):
            p.unlink(missing_ok=True)
    folder = run_dir / CHECKPOINT_DIR
    if folder.is_dir():
        for p in folder.iterdir():
            if _CHECKPOINT_RE.match(p.name) or (p.name.startswith(".gen-") and p.name.endswith(".tmp")):
                p.unlink(missing_ok=True)
        try:
            folder.rmdir()
        except OSError:
            pass


# ----------------------------------------------------------------------------------------------
# Renaming a finished run's experiment
# ----------------------------------------------------------------------------------------------
def rename_experiment(run_dir: Path, dest: Path, cfg: ExperimentConfig) -> Path:
    """Move the finished run ``run_dir`` to ``dest`` as a run of experiment ``cfg``, which may
    differ from the run's config in name and description only (a reading that became a variant
    keeps its runs under the variant's name). config.toml, run.json's "experiment", best.npz's (and best_ever.npz's)
    experiment and provenance (name, config digest) and summary.json's "experiment" and best.npz
    digest are rewritten; history.csv and the genome are untouched. The new directory is built
    beside ``dest`` and renamed into place, so a kill leaves either the old run or the new one."""
    import shutil

    from autopilot.genome_file import load_genome, save_genome

    run_dir, dest = Path(run_dir), Path(dest)
    old = read_run_config(run_dir)
    diffs = [d for d in config_differences(old, cfg) if not d.startswith(("name ", "description "))]
    if diffs:
        raise RunDirError(
            f"{run_dir}: its config differs from {cfg.name}'s beyond the name ({'; '.join(diffs[:3])})"
        )
    if not is_finished(run_dir) or checkpoint_generations(run_dir):
        raise RunDirError(
            f"{run_dir}: only a finished run without checkpoints can be renamed "
            "(a checkpoint's config digest would no longer match)"
        )
    if dest.exists():
        raise RunDirError(f"{dest}: already exists")
    dest.parent.mkdir(parents=True, exist_ok=True)
    work = Path(tempfile.mkdtemp(dir=dest.parent, prefix=f".{dest.name}.", suffix=".tmp"))
    try:
        for p in run_dir.iterdir():
            if p.is_file():
                shutil.copy2(p, work / p.name)
        atomic_write_text(work / CONFIG_FILE, to_toml(cfg))
        meta = read_run_json(work)
        meta["experiment"] = cfg.name
        atomic_write_json(work / RUN_FILE, meta)
        best = work / BEST_FILE
        for team in (best, work / BEST_EVER_FILE):
            if not team.is_file():
                continue
            gf = load_genome(team)
            gf.experiment = cfg.name
            if "experiment" in gf.provenance:
                gf.provenance["experiment"] = cfg.name
            if "config_sha256" in gf.provenance:
                gf.provenance["config_sha256"] = config_sha256(cfg)
            save_genome(team, gf)
        summary = work / "summary.json"
        if summary.is_file():
            data = json.loads(summary.read_text(encoding="utf-8"))
            data["experiment"] = cfg.name
            if best.is_file():
                data["best_sha256"] = hashlib.sha256(best.read_bytes()).hexdigest()
            atomic_write_json(summary, data)
        os.replace(work, dest)
    except BaseException:
        shutil.rmtree(work, ignore_errors=True)
        raise
    shutil.rmtree(run_dir)
    return dest


# ----------------------------------------------------------------------------------------------
# A quick look at many runs (``mav-gs runs``)
# ----------------------------------------------------------------------------------------------
def read_history_columns(path: Path, columns: tuple[str, ...]) -> dict[str, np.ndarray]:
    """Only ``columns`` of a history.csv's complete rows (as ``read_history`` reads them: a torn
    last line is dropped), as float64 arrays; a column the file lacks is left out. Parses a few
    numbers a row, for listing hundreds of runs at once."""
    lines = Path(path).read_text(encoding="utf-8").split("\n")[:-1]
    if not lines:
        return {}
    header = lines[0].split(",")
    wanted = [(c, header.index(c)) for c in columns if c in header]
    values: dict[str, list[float]] = {c: [] for c, _ in wanted}
    for n, line in enumerate(lines[1:], start=1):
        cells = line.split(",")
        if len(cells) != len(header):
            break
        for c, i in wanted:
            try:
                values[c].append(float(cells[i]))
            except ValueError:
                raise RunDirError(f"{path}: row {n}, column '{c}': not a number ({cells[i]!r})") from None
    return {c: np.asarray(v, dtype=np.float64) for c, v in values.items()}
