"""The errors of ``mav-gs`` that its command modules raise and ``ground_station.cli`` prints as
one line: a user's bad input (``UserError``) and a failed write of a rerun recording
(``recording_write``). A module of their own, so that the command modules need not import the
CLI that imports them."""

import contextlib
import errno
import os
import re
from pathlib import Path


class UserError(Exception):
    """An error in what the user gave us (a file, a flag, a value): printed without a traceback."""


_OS_ERROR_RE = re.compile(r"os error (\d+)")


@contextlib.contextmanager
def recording_write(path: str | Path):
    """Around the rerun SDK's writes of the recording ``path``: the SDK reports a failed write as
    a RuntimeError ("Failed to create file: Read-only file system (os error 30)", or after a full
    disk only "File-writer thread shut down prematurely"); turn it into an OSError naming the
    file, so the CLI prints it as one line. A full disk is named when the folder has no space."""
    try:
        yield
    except RuntimeError as exc:
        code = _OS_ERROR_RE.search(str(exc))
        err = int(code.group(1)) if code else None
        if err is None and _no_space_left(Path(path).parent):
            err = errno.ENOSPC
        reason = os.strerror(err) if err is not None else f"cannot write the recording ({exc})"
        raise OSError(err, reason, str(path)) from exc


def _no_space_left(folder: Path) -> bool:
    try:
        return os.statvfs(folder).f_bavail == 0
    except OSError:
        return False
