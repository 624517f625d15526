"""The run directory of one evolution run: its files, checkpoints, history and metadata.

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

This module owns reading a run's metadata and config, comparing configs, the directory's state
(a run? finished?), clearing its files and renaming a finished run; its parts own the rest:
``evolve.run_files`` (the files' names, the statuses, ``RunDirError``), ``evolve.run_history``
(history.csv's format) and ``evolve.checkpoints``. Every public name of the parts is importable
from here too, the one namespace its callers use (``from evolve import run_dir as rd``).

Replaying a generation of a run (``resolve_replay``) lives in ``evolve/replay.py``: it needs the
trainer, which imports this module.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import re
import tempfile
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from evolve.checkpoints import (
    CHECKPOINT_FORMAT,
    CHECKPOINT_NAME_RE,
    CHECKPOINT_VERSION,
    Checkpoint,
    checkpoint_generations,
    checkpoint_path,
    config_sha256,
    iter_checkpoints_desc,
    latest_resumable,
    read_checkpoint,
    retarget_checkpoints,
    write_checkpoint,
)
from evolve.config import (
    ConfigError,
    ExperimentConfig,
    loads_experiment,
    map_is_file,
    to_dict,
    to_toml,
)
from evolve.run_files import (
    BEST_EVER_FILE,
    BEST_FILE,
    CHECKPOINT_DIR,
    CONFIG_FILE,
    HISTORY_FILE,
    LOCK_FILE,
    MAP_FILE,
    RECORDING_FILE,
    RUN_FILE,
    RUN_FILES,
    RUN_FORMAT,
    STATUS_FINISHED,
    STATUS_INTERRUPTED,
    STATUS_RUNNING,
    RunDirError,
    default_run_dir,
    npz_bytes,
)
from evolve.run_history import (
    format_value,
    history_columns,
    history_header,
    history_line,
    read_history,
    read_history_columns,
    sha256_prefix,
)
from maps.files import atomic_write_json, atomic_write_text

# The parts' names, importable from here (see the module docstring), and this module's own.
__all__ = [
    "CONFIG_FILE",
    "HISTORY_FILE",
    "BEST_FILE",
    "BEST_EVER_FILE",
    "MAP_FILE",
    "RUN_FILE",
    "RECORDING_FILE",
    "CHECKPOINT_DIR",
    "LOCK_FILE",
    "RUN_FILES",
    "RUN_FORMAT",
    "STATUS_RUNNING",
    "STATUS_INTERRUPTED",
    "STATUS_FINISHED",
    "RunDirError",
    "default_run_dir",
    "npz_bytes",
    "history_columns",
    "format_value",
    "history_line",
    "history_header",
    "read_history",
    "sha256_prefix",
    "read_history_columns",
    "CHECKPOINT_FORMAT",
    "CHECKPOINT_VERSION",
    "CHECKPOINT_NAME_RE",
    "Checkpoint",
    "checkpoint_path",
    "write_checkpoint",
    "read_checkpoint",
    "checkpoint_generations",
    "iter_checkpoints_desc",
    "config_sha256",
    "latest_resumable",
    "retarget_checkpoints",
    "read_run_json",
    "read_run_config",
    "map_copy_name",
    "run_form",
    "run_seed_of",
    "config_differences",
    "is_run_dir",
    "is_finished",
    "clear_run_files",
    "rename_experiment",
]

_MAP_COPY_RE = re.compile(r"^map-\d+\.geojson$")  # copies of world.maps files (map_copy_name)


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
            if CHECKPOINT_NAME_RE.match(p.name) or (p.name.startswith(".gen-") and p.name.endswith(".tmp")):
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
