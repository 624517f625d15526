"""What the study commands (``mav-gs reality-gap``, ``mav-gs signals``, ``mav-gs transfer``) share
about their files: the provenance they record, and their data file read back for ``--render-only``
(one line naming the file for anything that is not the study's own JSON)."""

from __future__ import annotations

import json
import shlex
import time
from collections.abc import Sequence
from datetime import UTC, datetime
from pathlib import Path

from ground_station.errors import UserError


def read_study_json(path: Path, fmt: str) -> dict:
    """The JSON object of ``path`` whose ``format`` is ``fmt``; else a ``UserError`` naming it."""
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except OSError as exc:
        raise UserError(f"{path}: cannot read the study's data ({exc.strerror or exc})") from None
    except ValueError as exc:
        raise UserError(f"{path}: not JSON ({exc})") from None
    if not isinstance(data, dict) or data.get("format") != fmt:
        raise UserError(f"{path}: not a {path.name} (format is not {fmt!r})")
    return data


def provenance(words: Sequence[str], t0: float) -> dict:
    """The study's ``provenance``: the command line that reproduces it (``words``, shell-quoted),
    the wall time since ``t0`` (a ``time.perf_counter()`` reading) and when it finished, in UTC."""
    return {
        "command": " ".join(shlex.quote(w) for w in words),
        "wall_s": round(time.perf_counter() - t0, 1),
        "when_utc": datetime.now(UTC).strftime("%Y-%m-%d %H:%M UTC"),
    }
