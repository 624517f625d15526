"""Atomic file writes: the one way this project puts a file in place.

Every file a run, a flight or a report writes goes through here: the bytes go to a temporary
file beside the destination, which is renamed over it once complete, so a reader (or a resume
after ``kill -9``) sees the old file or the new one, never half of one, and a failed write leaves
no temporary file behind. ``durable`` also fsyncs the file and its directory before and after the
rename (run files a resume relies on); recordings and reports skip it.

``atomic_path`` serves writers that want a file name instead of bytes (``np.savez`` into a path,
rerun's ``RecordingStream.save``): it yields the temporary path and renames it on a clean exit.

It imports nothing of the project and sits in the bottom layer (beside ``maps.jit``), so every
layer may use it: the autopilot's genome files as much as the run directory and the processes.
"""

from __future__ import annotations

import json
import math
import os
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np


def _file_mode() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return 0o666 & ~mask


FILE_MODE = _file_mode()  # what open() would give; mkstemp's files are 0600


def named_os_error(exc: OSError, path: Path) -> OSError:
    """``exc`` again, naming ``path``: a write that fails mid-file (a full disk) names no path, and
    one that fails on the temporary file names the temporary path, not the file the user knows."""
    return type(exc)(exc.errno, exc.strerror or str(exc), str(path))


def fsync_dir(path: Path) -> None:
    """Flush the directory entry of ``path`` (its rename) to disk; best effort."""
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def finite_or_none(v: float) -> float | None:
    """``float(v)``, or None (JSON null) when it is NaN or infinite."""
    f = float(v)
    return f if math.isfinite(f) else None


def json_safe(obj):
    """A copy of a JSON-shaped document (dicts, lists, tuples, scalars) with every float that is
    not finite replaced by None, so ``json.dumps(..., allow_nan=False)`` always succeeds."""
    if isinstance(obj, dict):
        return {k: json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [json_safe(v) for v in obj]
    if isinstance(obj, (float, np.floating)):
        return finite_or_none(obj)
    if isinstance(obj, np.integer):
        return int(obj)
    if isinstance(obj, np.bool_):
        return bool(obj)
    return obj


@contextmanager
def atomic_path(path: Path | str, *, durable: bool = False, suffix: str = ".tmp") -> Iterator[Path]:
    """A temporary path beside ``path`` (ending in ``suffix``: some writers append or expect an
    extension), renamed over ``path`` when the block exits cleanly and removed when it raises.
    An OSError names ``path``."""
    path = Path(path)
    fd, tmp_name = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=suffix)
    os.close(fd)
    tmp = Path(tmp_name)
    try:
        yield tmp
        os.chmod(tmp, FILE_MODE)
        if durable:
            fd = os.open(tmp, os.O_RDONLY)
            try:
                os.fsync(fd)
            finally:
                os.close(fd)
        os.replace(tmp, path)
        if durable:
            fsync_dir(path.parent)
    except OSError as exc:
        raise named_os_error(exc, path) from exc
    finally:
        if tmp.exists():
            tmp.unlink()


def atomic_write_bytes(path: Path | str, data: bytes, *, durable: bool = True) -> None:
    """``data`` into ``path`` atomically (see the module docstring). When the write fails (full
    disk, read-only file system) the old file is untouched, the temporary file is removed and the
    OSError names ``path``."""
    path = Path(path)
    tmp = None
    try:
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
        with os.fdopen(fd, "wb") as fh:
            os.fchmod(fh.fileno(), FILE_MODE)
            fh.write(data)
            if durable:
                fh.flush()
                os.fsync(fh.fileno())
        os.replace(tmp, path)
    except OSError as exc:
        raise named_os_error(exc, path) from exc
    finally:
        if tmp is not None and os.path.exists(tmp):
            os.unlink(tmp)
    if durable:
        fsync_dir(path.parent)


def atomic_write_text(path: Path | str, text: str, *, durable: bool = True) -> None:
    atomic_write_bytes(path, text.encode("utf-8"), durable=durable)


def atomic_write_json(path: Path | str, obj: Any, *, durable: bool = True, sort_keys: bool = True) -> None:
    """``obj`` as indented JSON, every value that is not finite written as null
    (``json_safe``)."""
    text = json.dumps(json_safe(obj), indent=2, sort_keys=sort_keys, allow_nan=False)
    atomic_write_text(path, text + "\n", durable=durable)
