"""The report's prose as data: the notes and the sentences of the sections, loaded from TOML files.

``notes/notes.toml`` holds the numbered notes (one table per family, id "[<family>-<position>]"),
``notes/sentences.toml`` every sentence the sections write (one table per section). Each is a
``str.format`` template whose figures are ``{placeholders}`` filled by the code from the data or
from the model's constants, so no figure is typed into the prose (``literal_text`` is what a test
checks for digits). ``{note_<family>_<key>}`` (dashes as underscores) is filled with a note's id
in every template.
"""

from __future__ import annotations

import functools
import string
import tomllib
from collections.abc import Mapping
from pathlib import Path
from typing import Any

NOTES_DIR = Path(__file__).resolve().parent / "notes"
NOTES_FILE = NOTES_DIR / "notes.toml"
SENTENCES_FILE = NOTES_DIR / "sentences.toml"


@functools.cache
def notes() -> dict[str, dict[str, str]]:
    """{family: {key: template}}, in the file's order."""
    return tomllib.loads(NOTES_FILE.read_text(encoding="utf-8"))


@functools.cache
def sentences() -> dict[str, dict[str, str]]:
    """{section: {key: template}}, in the file's order."""
    return tomllib.loads(SENTENCES_FILE.read_text(encoding="utf-8"))


def note_id(family: str, key: str) -> str:
    """'[family-N]', N the note's position (from 1) in its family's table."""
    return f"[{family}-{list(notes()[family]).index(key) + 1}]"


def note_refs() -> dict[str, str]:
    """{'note_<family>_<key>': '[family-N]'} for every note: the placeholders of cross references."""
    return {
        f"note_{fam}_{key}".replace("-", "_"): note_id(fam, key)
        for fam, keys in notes().items()
        for key in keys
    }


def literal_text(template: str) -> str:
    """The template without its placeholders: the text a reader gets whatever the data."""
    return "".join(lit for lit, _field, _spec, _conv in string.Formatter().parse(template))


def placeholders(template: str) -> set[str]:
    """The names of a template's placeholders."""
    return {field for _lit, field, _spec, _conv in string.Formatter().parse(template) if field}


def fill(template: str, values: Mapping[str, Any]) -> str:
    """The template with its placeholders filled from ``values`` and the note references; a
    missing value is a KeyError naming it."""
    return template.format_map({**note_refs(), **values})


def say(name: str, **values: Any) -> str:
    """The sentence ``'<section>.<key>'`` of sentences.toml, filled."""
    section, key = name.split(".", 1)
    return fill(sentences()[section][key], values)
