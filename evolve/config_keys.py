"""The machinery of an experiment file's keys: a key's spec (``KeySpec``: kind, doc, limits, how
``to_toml`` writes it), the dataclass field that carries it (``key_field``), the check of one value
against its spec (``check_value``), the closest known name to a misspelt one (``suggest``), and
``ConfigError``, the one error every bad experiment file or override raises.
"""

import difflib
import math
from dataclasses import dataclass, field
from typing import Any


class ConfigError(ValueError):
    """A bad experiment file or override; the CLI prints it as one line, without a traceback."""

    user_facing = True


@dataclass(frozen=True)
class KeySpec:
    """What one key of an experiment file takes and how ``to_toml`` writes it."""

    kind: type  # str, int, float, bool, or tuple (an array of strings)
    doc: str
    lo: float | None = None
    hi: float | None = None
    lo_open: bool = False  # lo itself is refused
    choices: tuple[str, ...] | None = None
    # Keys added after run directories existed: to_toml writes them only when not at their
    # default, so the config.toml (and the checkpoints' config digest) of every earlier run is
    # unchanged and such runs resume and compare as before.
    omit_default: bool = False
    # A key whose default changed after run directories existed: the value an absent key had
    # before (a record without the key reads as this; to_toml leaves the key out at this value).
    legacy: Any = None
    hi_why: str = ""  # why ``hi`` is the bound (the error message says it)


def key_field(default: Any, kind: type, doc: str, **limits: Any) -> Any:
    """A section dataclass's field for a key: its default, with its ``KeySpec`` as metadata."""
    return field(default=default, metadata={"spec": KeySpec(kind, doc, **limits)})


def suggest(word: str, candidates: list[str] | tuple[str, ...]) -> str | None:
    """The candidate closest to ``word`` (difflib, case-insensitive), None when none is close."""
    lowered = {c.lower(): c for c in candidates}
    hit = difflib.get_close_matches(word.lower(), list(lowered), n=1, cutoff=0.6)
    return lowered[hit[0]] if hit else None


def describe_value(value: Any) -> str:
    """A TOML value as an error message names it: its TOML type and its repr."""
    kind = {
        bool: "boolean",
        int: "integer",
        float: "float",
        str: "string",
        dict: "table",
        list: "array",
        tuple: "array",
    }
    return f"{kind.get(type(value), type(value).__name__)} {value!r}"


def check_value(source: str, dotted: str, value: Any, spec: KeySpec) -> Any:
    """The value converted to spec.kind, or a ConfigError saying what is wrong with it."""
    if spec.kind is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{source}: '{dotted}' must be true or false, got {describe_value(value)}")
        return value
    if spec.kind is tuple:  # an array of strings (world.maps)
        if not isinstance(value, (list, tuple)) or not all(isinstance(v, str) and v for v in value):
            raise ConfigError(
                f"{source}: '{dotted}' must be an array of non-empty strings, got {describe_value(value)}"
            )
        return tuple(value)
    if spec.kind is str:
        if not isinstance(value, str):
            raise ConfigError(f"{source}: '{dotted}' must be a string, got {describe_value(value)}")
        if spec.choices is not None and value not in spec.choices:
            options = ", ".join(f"'{c}'" for c in spec.choices)
            guess = suggest(value, spec.choices)
            hint = f" (did you mean '{guess}'?)" if guess else ""
            raise ConfigError(f"{source}: '{dotted}' must be one of {options}, got '{value}'{hint}")
        return value
    if spec.kind is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{source}: '{dotted}' must be an integer, got {describe_value(value)}")
    else:  # float: an integer is accepted and converted
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{source}: '{dotted}' must be a number, got {describe_value(value)}")
        value = float(value)
        if not math.isfinite(value):
            raise ConfigError(f"{source}: '{dotted}' must be finite, got {value!r}")
    if spec.lo is not None and (value < spec.lo or (spec.lo_open and value == spec.lo)):
        op = ">" if spec.lo_open else ">="
        raise ConfigError(f"{source}: '{dotted}' must be {op} {spec.lo:g}, got {value!r}")
    if spec.hi is not None and value > spec.hi:
        why = f" ({spec.hi_why})" if spec.hi_why else ""
        raise ConfigError(f"{source}: '{dotted}' must be <= {spec.hi:g}{why}, got {value!r}")
    return value
