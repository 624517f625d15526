"""What a world key is and which values it takes: the key declaration (``world_key``: default,
check, what it needs, its experiment-file entry, its flag) with its two shapes for the sensor and
link impairments, and the checks of the keys' values (each value -> value, or a ValueError that
names the key). ``sitl.settings.WorldSettings`` declares its keys with them.
"""

from __future__ import annotations

import operator
from dataclasses import field
from typing import Any

from sitl.params import (
    EVADER_CLEARANCE_MAX_M,
    LINK_DELAY_MAX_STEPS,
    SIGNALS_MAX,
    TEAM_SIZE_MAX,
)

TARGET_MODES = ("fixed", "evader")
TAG_TRIGGERS = ("level", "rising")  # autopilot.network.TAG_TRIGGERS (a test checks they agree)


def evader_clearance(clearance_m: float) -> float:
    """``clearance_m`` checked as the evader kernels take it: metres in [0, EVADER_CLEARANCE_MAX_M]
    (0: the evader may move right up to walls and the map edge)."""
    clearance_m = float(clearance_m)
    if not 0.0 <= clearance_m <= EVADER_CLEARANCE_MAX_M:
        raise ValueError(
            f"evader clearance must be in [0, {EVADER_CLEARANCE_MAX_M:g}] m, got {clearance_m!r}"
        )
    return clearance_m


def team_size(n: int) -> int:
    """``n`` checked as a team size: an integer (Python's or numpy's) in [1, TEAM_SIZE_MAX]."""
    try:
        value = operator.index(n)
    except TypeError:
        value = None
    if isinstance(n, bool) or value is None or not 1 <= value <= TEAM_SIZE_MAX:
        raise ValueError(f"team_size must be an integer in [1, {TEAM_SIZE_MAX}], got {n!r}")
    return value


def range_check(name: str, hi: float, unit: str):
    """The check of a sensor impairment key: a float in [0, hi] (0 = off)."""

    def check(value: float) -> float:
        v = float(value)
        if not 0.0 <= v <= hi:
            raise ValueError(f"{name} must be in [0, {hi:g}]{unit}, got {value!r}")
        return v

    return check


def impairment_key(name: str, hi: float, unit: str, doc: str, flag: str, metavar: str) -> Any:
    """A sensor impairment key (``sitl.sensors``): default 0.0 (off: no draw, today's bits), an
    experiment key left out of config.toml at its default, and a flag of the swarm's processes."""
    return world_key(
        0.0,
        check=range_check(name, hi, unit),
        toml=dict(kind=float, doc=doc, lo=0.0, hi=hi, omit_default=True),
        flag=flag,
        help=f"{doc} (0 to {hi:g}; the experiment key world.{name})",
        type=float,
        metavar=metavar,
    )


def delay_check(name: str):
    """The check of a link delay key: an integer in [0, LINK_DELAY_MAX_STEPS] (0 = off)."""

    def check(value: int) -> int:
        try:
            v = operator.index(value)
        except TypeError:
            v = None
        if isinstance(value, bool) or v is None or not 0 <= v <= LINK_DELAY_MAX_STEPS:
            raise ValueError(f"{name} must be an integer in [0, {LINK_DELAY_MAX_STEPS}] steps, got {value!r}")
        return v

    return check


def link_key(name: str, doc: str, flag: str, delay: bool) -> Any:
    """A link impairment key (``sitl.link_loss``): a loss probability (float) or a delay in steps
    (int), default 0 (off: no draw, today's bits), left out of config.toml at its default, and a
    flag of the swarm's processes."""
    if not delay:
        return impairment_key(name, 1.0, "", doc, flag, "P")
    return world_key(
        0,
        check=delay_check(name),
        toml=dict(kind=int, doc=doc, lo=0, hi=LINK_DELAY_MAX_STEPS, omit_default=True),
        flag=flag,
        help=f"{doc} (0 to {LINK_DELAY_MAX_STEPS}; the experiment key world.{name})",
        type=int,
        metavar="STEPS",
    )


def signal_count(k: int) -> int:
    """``k`` checked as a number of signal channels: an integer in [0, SIGNALS_MAX]."""
    try:
        value = operator.index(k)
    except TypeError:
        value = None
    if isinstance(k, bool) or value is None or not 0 <= value <= SIGNALS_MAX:
        raise ValueError(f"signals must be an integer in [0, {SIGNALS_MAX}], got {k!r}")
    return value


def check_tag_trigger(value: str) -> str:
    if value not in TAG_TRIGGERS:
        raise ValueError(f"tag_trigger must be one of {TAG_TRIGGERS}, got {value!r}")
    return value


def check_target(value: str) -> str:
    if value not in TARGET_MODES:
        raise ValueError(f"target must be one of {TARGET_MODES}, got {value!r}")
    return value


def world_key(
    default: Any,
    *,
    check=None,
    needs: tuple[str, Any] | None = None,
    toml: dict | None = None,
    flag: str | None = None,
    help: str = "",
    **cli: Any,
) -> Any:  # noqa: A002
    """A world key: its default; its check (value -> value, or ValueError); ``needs``: (key,
    value) that an experiment file or the flags must also give when this key is off its default
    (the world itself takes any combination); ``toml``: its entry in the experiment file's
    [world] table (``evolve.config_keys.KeySpec`` fields: kind, doc, limits; the doc is written into
    every run's config.toml, so it never changes); and, for the keys the swarm's processes take
    on their command line, its flag (``cli``: argparse options)."""
    return field(
        default=default,
        metadata={"check": check, "needs": needs, "toml": toml, "flag": flag, "help": help, "cli": cli},
    )
