"""The names of a run directory's files (its layout: ``evolve.run_dir``), run.json's format and a
run's statuses, the error of a run directory that cannot be used as asked (``RunDirError``),
the default directory of a run, and ``npz_bytes`` (arrays to the bytes of a .npz file).
"""

from __future__ import annotations

import io
from collections.abc import Mapping
from pathlib import Path

import numpy as np

CONFIG_FILE = "config.toml"
HISTORY_FILE = "history.csv"
BEST_FILE = "best.npz"
BEST_EVER_FILE = "best_ever.npz"
MAP_FILE = "map.geojson"
RUN_FILE = "run.json"
RECORDING_FILE = "evolution.rrd"
CHECKPOINT_DIR = "checkpoints"
LOCK_FILE = ".lock"
RUN_FILES = (CONFIG_FILE, HISTORY_FILE, BEST_FILE, BEST_EVER_FILE, MAP_FILE, RUN_FILE, RECORDING_FILE)

RUN_FORMAT = "mavswarm-run"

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
