"""The report's prose templates (evolve/study/notes/*.toml): no figure typed into them, every one
used and fillable, and every experiment they name shipped."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from evolve.config import list_variants
from evolve.study import templates
from evolve.study.sections.notes import note_text, note_values

STUDY = Path(templates.__file__).resolve().parent


def _all_templates() -> dict[str, str]:
    out = {f"notes.{fam}.{key}": t for fam, keys in templates.notes().items() for key, t in keys.items()}
    out |= {
        f"sentences.{sec}.{key}": t for sec, keys in templates.sentences().items() for key, t in keys.items()
    }
    return out


def test_the_digit_check_can_fail() -> None:
    """The check reads only the text outside placeholders (format specs are inside them)."""
    assert re.search(r"\d", templates.literal_text("a tag within 2.2 m of {x}"))
    assert not re.search(
        r"\d", templates.literal_text("a tag within {radius:.1f} m of {note_success_tag_radius}")
    )


@pytest.mark.parametrize("name", sorted(_all_templates()))
def test_no_template_types_a_figure(name: str) -> None:
    """Every figure of a note or a sentence is a placeholder, filled from the data or the code."""
    text = templates.literal_text(_all_templates()[name])
    assert not re.search(r"\d", text), (name, re.findall(r".{0,30}\d.{0,30}", text))


def test_every_note_fills_from_the_code() -> None:
    """Each note's placeholders are all in ``note_values`` (or are note references): none is left
    to chance at render time."""
    known = set(note_values()) | set(templates.note_refs())
    for fam, keys in templates.notes().items():
        for i, (key, t) in enumerate(keys.items()):
            assert templates.placeholders(t) <= known, (fam, key, templates.placeholders(t) - known)
            text = note_text(f"[{fam}-{i + 1}]")
            assert "{" not in text and "}" not in text


def test_every_sentence_is_used_and_every_use_exists() -> None:
    """The sections say exactly the sentences of sentences.toml: none unused, none missing."""
    code = "\n".join(p.read_text(encoding="utf-8") for p in STUDY.rglob("*.py"))
    sections = set(templates.sentences())
    used = {f"{sec}.{key}" for sec, key in re.findall(r'"([a-z_]+)\.([a-z_]+)"', code) if sec in sections}
    defined = {f"{sec}.{key}" for sec, keys in templates.sentences().items() for key in keys}
    assert used == defined, (sorted(defined - used), sorted(used - defined))


def test_notes_name_only_shipped_variants() -> None:
    """Each '<experiment>-<kind>' or '-<kind>' a note names is the suffix of a shipped variant."""
    shipped = [n for n, _ in list_variants()]
    named = set()
    for keys in templates.notes().values():
        for t in keys.values():
            named |= set(re.findall(r"'(?:<experiment>)?(-[a-z-]+)'", t))
    assert named, "the notes name no variant: the pattern is stale"
    for suffix in named:
        assert any(n.endswith(suffix) for n in shipped), suffix
