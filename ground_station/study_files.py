"""The data file of a study command (``mav-gs reality-gap``, ``mav-gs signals``) read back for
``--render-only``: one line naming the file for anything that is not the study's own JSON."""

from __future__ import annotations

import json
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
