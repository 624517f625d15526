"""history.csv while a run writes it: open for appending (``open_history``), an OSError of an
append named by the file (``history_errors``), and truncation to a checkpoint's prefix on resume
(``truncate_history``). Its columns, lines and reading are ``evolve.run_history``'s.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from evolve import run_dir as rd
from maps.files import atomic_write_bytes, named_os_error


@contextlib.contextmanager
def open_history(path: Path) -> Iterator[Any]:
    """history.csv open for appending. Closing it after a failed write (its buffer still
    holds the line) fails again: that second error must not hide the first."""
    hist = open(path, "a", encoding="utf-8")  # noqa: SIM115 - closed below
    try:
        yield hist
    except BaseException:
        with contextlib.suppress(OSError):
            hist.close()
        raise
    with history_errors(path):
        hist.close()


@contextlib.contextmanager
def history_errors(path: Path) -> Iterator[None]:
    """An OSError while appending to history.csv (a full disk fails the write or the flush,
    with no path) names history.csv."""
    try:
        yield
    except OSError as exc:
        if exc.filename is not None:
            raise
        raise named_os_error(exc, path) from exc


def truncate_history(path: Path, columns: tuple[str, ...], n_bytes: int) -> None:
    """Cut history.csv to its first ``n_bytes`` (a checkpoint's prefix); a file whose header is
    not ``columns``' is cut to the header alone."""
    header = rd.history_header(columns).encode()
    if n_bytes == len(header) and rd.sha256_prefix(path, n_bytes) is None:
        atomic_write_bytes(path, header)
        return
    with open(path, "r+b") as fh:
        if fh.read(len(header)) != header:
            fh.seek(0)
            fh.write(header)
            n_bytes = len(header)
        fh.truncate(n_bytes)
