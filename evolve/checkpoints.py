"""A run's checkpoints (``checkpoints/gen-NNNNNN.npz``): what one holds (``Checkpoint``: the
optimizer state, the run seed, the config digest, the history.csv prefix it continues), writing
and reading one, the checkpoints a run directory holds, the latest one a resume can continue,
and rewriting them for a changed budget.
"""

from __future__ import annotations

import hashlib
import re
import zipfile
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from evolve.config import ExperimentConfig, to_toml
from evolve.opt_state import OptState, state_from_dict, state_to_dict
from evolve.run_files import CHECKPOINT_DIR, HISTORY_FILE, RunDirError, npz_bytes
from evolve.run_history import sha256_prefix
from maps.files import atomic_write_bytes

CHECKPOINT_FORMAT = "mavswarm-checkpoint"
CHECKPOINT_VERSION = 1
CHECKPOINT_NAME_RE = re.compile(r"^gen-(\d{6,})\.npz$")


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
    gens = [int(m.group(1)) for p in folder.iterdir() if (m := CHECKPOINT_NAME_RE.match(p.name))]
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
