"""What a run directory's run.json says about where a run came from: library versions, the host,
the git commit of the code and whether its tree was dirty, the map's name and content digest.
None of it enters history.csv, a checkpoint or a genome file (it holds wall-clock and host
values); run.json is the only file that carries it (``evolve.run_dir``)."""

from __future__ import annotations

import os
import platform
import subprocess
from datetime import UTC, datetime
from importlib import metadata
from pathlib import Path
from typing import Any

import numpy as np

UNKNOWN = "unknown"  # a commit or dirty flag that cannot be told (not a git checkout, no git)
GIT_TIMEOUT_S = 10.0  # a hung git (a network file system) must not hold up a run's start
# The checkout this code runs from: the folder above the ``evolve`` package.
CODE_ROOT = Path(__file__).resolve().parents[1]


def utc_now() -> str:
    return datetime.now(UTC).isoformat(timespec="seconds")


def version(dist: str) -> str | None:
    try:
        return metadata.version(dist)
    except metadata.PackageNotFoundError:
        return None


def versions() -> dict[str, str | None]:
    return {
        "python": platform.python_version(),
        "mavswarm": version("mavswarm"),
        "numpy": np.__version__,
        "numba": version("numba"),
        "llvmlite": version("llvmlite"),
        "rerun-sdk": version("rerun-sdk"),
        "cma": version("cma"),
        "ribs": version("ribs"),
    }


def host() -> dict[str, Any]:
    return {
        "hostname": platform.node(),
        "platform": platform.platform(),
        "machine": platform.machine(),
        "cpu_count": os.cpu_count(),
        "numba_threads": _numba_threads(),
    }


def _numba_threads() -> int | None:
    try:
        import numba

        return int(numba.get_num_threads())
    except Exception:  # noqa: BLE001 - provenance only
        return None


def _git(root: Path, *args: str) -> str | None:
    """git's stdout, stripped, or None when git is missing, fails or hangs."""
    try:
        done = subprocess.run(
            ["git", "-C", str(root), *args],
            capture_output=True,
            text=True,
            timeout=GIT_TIMEOUT_S,
            check=False,
        )
    except (OSError, subprocess.TimeoutExpired):
        return None
    return done.stdout.strip() if done.returncode == 0 else None


def git_revision(root: Path = CODE_ROOT) -> dict[str, Any]:
    """``{"commit": SHA, "dirty": bool}`` of the git checkout at ``root`` (the code's own: a
    checkout further up, e.g. a project that installed this package, is not it), or
    ``"unknown"`` for both when ``root`` is not the top of a git checkout. Dirty means a tracked
    file differs from the commit (untracked files, such as run directories, do not count)."""
    top = _git(root, "rev-parse", "--show-toplevel")
    if top is None or Path(top).resolve() != Path(root).resolve():
        return {"commit": UNKNOWN, "dirty": UNKNOWN}
    commit = _git(root, "rev-parse", "HEAD")
    status = _git(root, "status", "--porcelain", "--untracked-files=no")
    return {
        "commit": commit if commit else UNKNOWN,
        "dirty": bool(status) if status is not None else UNKNOWN,
    }


def map_record(map_data: Any, copied_file: str | None) -> dict[str, Any]:
    """run.json's "map": the map's name, its content digest (``MapData.content_sha256``: what
    the world reads of it) and the run directory's copy of the file (None for a packaged map)."""
    return {"name": map_data.name, "content_sha256": map_data.content_sha256, "file": copied_file}
