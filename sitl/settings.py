"""The world settings: one frozen value holding every world key, and the world flags of the CLIs.

``WorldSettings`` is built once -- from an experiment file (``evolve.config.world_settings``),
from the scenario flags (``sitl.scenario_args``) or from a genome file's metadata
(``with_genome``) -- and handed whole to the batch evaluator, replay, the vehicle and arbiter
processes, the launcher and the report. ``rules()`` turns it into ``sitl.world_rules.WorldRules``,
the plain NamedTuple of numbers that the numba kernels take as one argument. A key is declared
with ``sitl.settings_keys`` (its default, check, experiment-file entry and flag).

Adding a world key: a field here (``world_key``; its default is the rule's old behaviour; its flag in the
field's metadata, if the swarm's processes need it), its value in ``WorldRules`` if a kernel
reads it, the rule that reads it, and its tests. A key whose rule needs state of its own (a value
per MAV that lasts from step to step) also adds that field to ``sitl.state.EpisodeState`` and its
state 0 to ``sitl.world.initial_state``; the callers pass the record whole and need no edit. The CLI flags (``add_world_args``,
``world_from_args``, ``to_argv``) and the evaluator, replay, vehicle, arbiter and launcher pass
the settings through without naming keys. The experiment file's schema (``evolve.config``,
``[world]``) keeps its own copy of the key's documentation, since that text is part of every
run's config.toml and its digest.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any

from sitl.params import (
    COMPASS_NOISE_MAX_DEG,
    EVADER_CLEARANCE_MAX_M,
    GPS_NOISE_MAX_M,
    GPS_QUANTUM_MAX_M,
    SIGNAL_RANGE_MAX_M,
    SIGNALS_MAX,
    SONAR_BEAM_MAX_DEG,
    SONAR_NOISE_MAX_CM,
    STEP_LENGTH_M,
    TEAM_SIZE,
    TEAM_SIZE_MAX,
)
from sitl.settings_keys import (
    TAG_TRIGGERS,
    TARGET_MODES,
    check_tag_trigger,
    check_target,
    evader_clearance,
    impairment_key,
    link_key,
    range_check,
    signal_count,
    team_size,
    world_key,
)
from sitl.world_rules import WorldRules, sonar_beam


@dataclass(frozen=True)
class WorldSettings:
    """Every world key of one experiment or flight (``docs/MODEL.md``); compare two with ``==``.

    ``map`` is the map as the experiment names it (a packaged name or a .geojson path);
    ``map_data`` is that map loaded (given at construction, or loaded on first use)."""

    map: str = world_key(
        "downtown",
        toml=dict(kind=str, doc="map name (maps/NAME.geojson) or path to a .geojson file"),
        flag="--map",
        help="map name (plain, downtown, defense) or .geojson file",
    )
    target: str = world_key(
        "fixed",
        check=check_target,
        toml=dict(kind=str, doc="fixed, or evader (flees MAVs it detects)", choices=TARGET_MODES),
        flag="--target",
        help="fixed target or evader",
        choices=TARGET_MODES,
    )
    evader_speed_divisor: float | None = world_key(
        None,
        needs=("target", "evader"),
        toml=dict(
            kind=float, doc="evader speed = MAV speed / divisor; required for an evader", lo=1.0, lo_open=True
        ),
        flag="--evader-speed-divisor",
        help="evader speed = MAV speed / K (default 3 when --target evader)",
        type=float,
        metavar="K",
    )
    cooperative: bool = world_key(
        False,
        toml=dict(kind=bool, doc="two tags capture (experiment B); adds 2 inputs"),
        flag="--cooperative",
        help="two tags are needed (experiment B)",
    )
    sonar_beam_deg: float = world_key(
        0.0,
        check=lambda v: (sonar_beam(v), float(v))[1],
        toml=dict(
            kind=float,
            doc="full width of each sonar's beam for discs (teammates, the target), degrees; "
            "0 = a ray. Buildings are always cast along the axis",
            lo=0.0,
            hi=SONAR_BEAM_MAX_DEG,
            omit_default=True,
        ),
        flag="--sonar-beam-deg",
        help="sonars perceive teammates and the target in a beam this wide (0 to 90; the experiment key "
        "world.sonar_beam_deg); 0 = along rays",
        type=float,
        metavar="DEG",
    )
    evader_clearance_m: float = world_key(
        0.0,
        check=evader_clearance,
        needs=("target", "evader"),
        toml=dict(
            kind=float,
            doc="the evader never moves nearer than this to a building edge or the map edge, m; "
            "0 = right up to them (random targets are placed 5 m clear)",
            lo=0.0,
            hi=EVADER_CLEARANCE_MAX_M,
            omit_default=True,
        ),
        flag="--evader-clearance-m",
        help="the evader never moves nearer than M to a building or the map edge (0 to 10; the experiment key "
        "world.evader_clearance_m; default: right up to them)",
        type=float,
        metavar="M",
    )
    # MAVs in the team. No world flag: the swarm's processes take it as --count, which the
    # launcher defaults to the genome file's recorded team (sitl.swarm).
    team_size: int = world_key(
        TEAM_SIZE,
        check=team_size,
        toml=dict(
            kind=int,
            doc="MAVs in the team: start poses from the map's start_poses for that size if it has them, "
            "else around the corners; the inputs do not change",
            lo=1,
            hi=TEAM_SIZE_MAX,
            omit_default=True,
        ),
    )
    # The experiment file's network.tag_trigger (a key of the genome too: the swarm's autopilots
    # read it from the genome file, or from this flag, which the launcher passes them).
    tag_trigger: str = world_key(
        "level",
        check=check_tag_trigger,
        flag="--tag-trigger",
        help="when the genome's tag output fires: level (whenever it is high) or rising (only when it "
        "turns high)",
        choices=TAG_TRIGGERS,
    )
    # Sensor impairments (sitl.sensors, docs/MODEL.md "Sensor impairments"), each off at 0.
    gps_noise_m: float = impairment_key(
        "gps_noise_m",
        GPS_NOISE_MAX_M,
        " m",
        "GPS position noise: standard deviation per axis, m; 0 = exact",
        "--gps-noise-m",
        "M",
    )
    gps_quantum_m: float = impairment_key(
        "gps_quantum_m",
        GPS_QUANTUM_MAX_M,
        " m",
        "GPS position quantization: the fix is rounded to multiples of this, m; 0 = none",
        "--gps-quantum-m",
        "M",
    )
    compass_noise_deg: float = impairment_key(
        "compass_noise_deg",
        COMPASS_NOISE_MAX_DEG,
        " degrees",
        "compass heading noise: standard deviation, degrees; 0 = exact",
        "--compass-noise-deg",
        "DEG",
    )
    sonar_noise_cm: float = impairment_key(
        "sonar_noise_cm",
        SONAR_NOISE_MAX_CM,
        " cm",
        "sonar range noise on an echo: standard deviation, cm; 0 = exact",
        "--sonar-noise-cm",
        "CM",
    )
    sonar_dropout_p: float = impairment_key(
        "sonar_dropout_p",
        1.0,
        "",
        "probability that a sonar reading drops out (reads as no echo); 0 = never",
        "--sonar-dropout-p",
        "P",
    )
    # Link impairments between each vehicle and its autopilot (sitl.link_loss, docs/MODEL.md "Link
    # impairments"), each off at 0.
    sensor_link_loss_p: float = link_key(
        "sensor_link_loss_p",
        "probability that a step's sensor message to the autopilot is lost (it decides on the last one "
        "received); 0 = never",
        "--sensor-link-loss-p",
        delay=False,
    )
    sensor_link_delay_steps: int = link_key(
        "sensor_link_delay_steps",
        "steps a sensor message takes to reach the autopilot (state k's arrives at step k + d); 0 = at once",
        "--sensor-link-delay-steps",
        delay=True,
    )
    command_link_loss_p: float = link_key(
        "command_link_loss_p",
        "probability that a step's command (steering and tag) to the vehicle is lost (it holds the last "
        "steering); 0 = never",
        "--command-link-loss-p",
        delay=False,
    )
    command_link_delay_steps: int = link_key(
        "command_link_delay_steps",
        "steps a command takes to reach the vehicle (step k's is applied at step k + d); 0 = at once",
        "--command-link-delay-steps",
        delay=True,
    )
    # Signals between MAVs (autopilot.signals, docs/MODEL.md "Signals"), off at 0: the controller's
    # extra outputs and inputs, so a key of the genome's layout too (its outputs beyond 2).
    signals: int = world_key(
        0,
        check=signal_count,
        toml=dict(
            kind=int,
            doc="signal outputs of each MAV's controller (0 to 2), broadcast to its teammates: each MAV "
            "hears, as that many extra inputs at the next step, the strongest value its teammates sent on "
            "each channel; 0 = no signals",
            lo=0,
            hi=SIGNALS_MAX,
            omit_default=True,
        ),
        flag="--signals",
        help="signal channels of the genome's controller (0 to 2; the experiment key world.signals); "
        "mav-swarm up and mav-gs replay take it from the genome file",
        type=int,
        metavar="K",
    )
    signal_range_m: float = world_key(
        0.0,
        check=range_check("signal_range_m", SIGNAL_RANGE_MAX_M, " m"),
        toml=dict(
            kind=float,
            doc="a teammate's signal is heard only within this distance, m (between GPS fixes); "
            "0 = at any distance",
            lo=0.0,
            hi=SIGNAL_RANGE_MAX_M,
            omit_default=True,
        ),
        flag="--signal-range-m",
        help="a teammate's signal is heard only within M metres (the experiment key "
        "world.signal_range_m; default: at any distance)",
        type=float,
        metavar="M",
    )
    map_data: Any = field(default=None, compare=False, repr=False)  # maps.mapdata.MapData

    def __post_init__(self) -> None:
        for f in world_keys():
            check = f.metadata["check"]
            if check is not None:
                object.__setattr__(self, f.name, check(getattr(self, f.name)))
        object.__setattr__(self, "cooperative", bool(self.cooperative))
        # The world takes any evader speed (tests fly evaders faster than the MAVs); the experiment
        # file and the flags hold the paper's divisor > 1 and refuse a clearance without an evader.
        if self.target == "evader":
            d = self.evader_speed_divisor
            if d is None or not 0.0 < float(d) < math.inf:
                raise ValueError(f"an evader needs an evader_speed_divisor > 0, got {d!r}")
            object.__setattr__(self, "evader_speed_divisor", float(d))
        elif self.evader_speed_divisor is not None:
            raise ValueError("evader_speed_divisor applies only to target = 'evader'")
        if self.signal_range_m and not self.signals:
            raise ValueError("signal_range_m applies only with signals >= 1")

    # ------------------------------------------------------------ construction
    @classmethod
    def of(cls, map_data=None, *, evader_divisor: float | None = None, **keys: Any) -> WorldSettings:  # noqa: ANN001
        """Settings for ``map_data`` (a loaded map, or None) from keyword keys. ``evader_divisor``
        (the evaluator's and ``Episode``'s older word for ``evader_speed_divisor``) given and not
        None or 0 makes the target an evader."""
        if evader_divisor:  # None or 0: a fixed target, as the evaluator always read it
            keys.setdefault("evader_speed_divisor", evader_divisor)
        if keys.get("evader_speed_divisor") is not None:
            keys.setdefault("target", "evader")
        if map_data is not None:
            keys.setdefault("map", map_data.name)
        return cls(map_data=map_data, **keys)

    def replace(self, **keys: Any) -> WorldSettings:
        """A copy with some keys changed (the loaded map goes along when ``map`` is unchanged)."""
        if "map" in keys and keys["map"] != self.map and "map_data" not in keys:
            keys["map_data"] = None
        return dataclasses.replace(self, **keys)

    def with_genome(self, genome_file) -> WorldSettings:  # noqa: ANN001 - autopilot.genome_file.GenomeFile
        """The keys a genome file fixes (its tag trigger), taken from its metadata."""
        return self.replace(tag_trigger=genome_file.tag_trigger)

    def to_record(self) -> dict[str, Any]:
        """The settings as a JSON object: every world key, plus ``map_sha256``, the loaded map's
        content digest (``MapData.content_sha256``), so that a record names the map it flew even
        if a file of that name changes. What genome files (field ``scenario``) and outcome.json
        (key ``scenario``) hold; ``from_record`` reads it back."""
        out: dict[str, Any] = {f.name: getattr(self, f.name) for f in world_keys()}
        out["map_sha256"] = self.load_map().content_sha256
        return out

    @classmethod
    def from_record(cls, record: dict[str, Any]) -> WorldSettings:
        """The settings of a ``to_record`` object (the map not loaded, ``map_sha256`` not
        checked: see ``sitl.scenario_args.scenario_with_genome``). A key this version does not
        know, or a value its check refuses, is a ValueError naming the key; a key missing (a
        record of an older version) takes its default, the rule's old behaviour."""
        known = {f.name for f in world_keys()}
        unknown = sorted(set(record) - known - {"map_sha256"})
        if unknown:
            raise ValueError(f"scenario key {unknown[0]!r} is not one this mavswarm knows")
        keys = {k: v for k, v in record.items() if k in known}
        try:
            return cls(**keys)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"scenario {exc}") from None

    def describe(self) -> str:
        """The settings in words, for one line of a CLI (map and its digest's first 8 digits, then
        each key off its default)."""
        sha = self.load_map().content_sha256[:8] if self.map_data is not None else "?"
        words = [f"map {self.map} (sha256 {sha}…)"]
        if self.target == "evader":
            words.append(
                f"evader speed/{self.evader_speed_divisor:g}, clearance {self.evader_clearance_m:g} m"
            )
        else:
            words.append("fixed target")
        words.append(f"beam {self.sonar_beam_deg:g}°" if self.sonar_beam_deg else "rays")
        if self.cooperative:
            words.append("cooperative")
        if self.team_size != TEAM_SIZE:
            words.append(f"{self.team_size} MAVs")
        if self.tag_trigger != "level":
            words.append(f"tag trigger {self.tag_trigger}")
        if self.signals:
            reach = f" within {self.signal_range_m:g} m" if self.signal_range_m else ""
            words.append(f"{self.signals} signal{'s' if self.signals > 1 else ''}{reach}")
        for name, unit in _IMPAIRMENT_UNITS:
            if getattr(self, name):
                words.append(f"{name.rsplit('_', 1)[0].replace('_', ' ')} {getattr(self, name):g}{unit}")
        return ", ".join(words)

    # ------------------------------------------------------------ use
    def load_map(self):  # noqa: ANN201 - maps.mapdata.MapData
        """The map, loaded once (``maps.loader.load_map``) unless it was given."""
        if self.map_data is None:
            from maps.loader import load_map

            object.__setattr__(self, "map_data", load_map(self.map))
        return self.map_data

    @property
    def evader_speed_m(self) -> float:
        """m per step of the target: MAV step / divisor for an evader, 0.0 for a fixed target."""
        return STEP_LENGTH_M / self.evader_speed_divisor if self.target == "evader" else 0.0

    @property
    def evader_divisor(self) -> float | None:
        """The divisor of an evader, None for a fixed target."""
        return self.evader_speed_divisor if self.target == "evader" else None

    def rules(self) -> WorldRules:
        beam_cos, beam_sin = sonar_beam(self.sonar_beam_deg)
        return WorldRules(
            cooperative=bool(self.cooperative),
            evader_speed_m=float(self.evader_speed_m),
            evader_clearance_m=float(self.evader_clearance_m),
            beam_cos=float(beam_cos),
            beam_sin=float(beam_sin),
            tag_rising=self.tag_trigger == "rising",
            gps_sigma_m=float(self.gps_noise_m),
            gps_quantum_m=float(self.gps_quantum_m),
            compass_sigma_rad=math.radians(self.compass_noise_deg),
            sonar_sigma_cm=float(self.sonar_noise_cm),
            sonar_dropout_p=float(self.sonar_dropout_p),
            sensor_link_loss_p=float(self.sensor_link_loss_p),
            sensor_link_delay_steps=int(self.sensor_link_delay_steps),
            command_link_loss_p=float(self.command_link_loss_p),
            command_link_delay_steps=int(self.command_link_delay_steps),
            signals=int(self.signals),
            signal_range_m=float(self.signal_range_m),
        )

    def to_argv(self) -> list[str]:
        """The flags that give these settings to a swarm process (``world_from_args`` reads them)."""
        out = []
        for f in world_keys():
            flag, value = f.metadata["flag"], getattr(self, f.name)
            if flag is None or (value == f.default and f.name != "map"):
                continue
            if isinstance(value, bool):
                out.append(flag)
            else:
                out += [flag, value if isinstance(value, str) else repr(value)]
        return out


_IMPAIRMENT_UNITS = (
    ("gps_noise_m", " m"),
    ("gps_quantum_m", " m"),
    ("compass_noise_deg", "°"),
    ("sonar_noise_cm", " cm"),
    ("sonar_dropout_p", ""),
    ("sensor_link_loss_p", ""),
    ("sensor_link_delay_steps", " steps"),
    ("command_link_loss_p", ""),
    ("command_link_delay_steps", " steps"),
)


def world_keys() -> tuple[dataclasses.Field, ...]:
    """The world keys (every field of ``WorldSettings`` but the loaded map), in order."""
    return tuple(f for f in dataclasses.fields(WorldSettings) if f.name != "map_data")


def add_world_args(group, *, map_default: str | None = "downtown", from_genome: bool = False) -> None:  # noqa: ANN001
    """Every world key that has a flag, as an option of ``group`` (a parser or argument group).
    ``from_genome``: the flags of a command that flies a genome file, whose recorded scenario is
    the default: every flag defaults to None ("not given"; ``sitl.scenario_args`` fills it in
    from the genome, or from the key's default for a file that records none)."""
    for f in world_keys():
        flag = f.metadata["flag"]
        if flag is None:
            continue
        default = map_default if f.name == "map" else f.default
        opts = dict(f.metadata["cli"])
        if isinstance(f.default, bool):
            opts["action"] = "store_true"
        help_text = f.metadata["help"]
        if from_genome:
            shown = "on" if default is True else "off" if default is False else default
            help_text += (
                f" (default: the genome's, else {shown})" if shown is not None else " (default: the genome's)"
            ).replace("%", "%%")
            default = None
        elif f.default is not None or f.name == "map":
            help_text += " (default: %(default)s)"
        group.add_argument(flag, default=default, help=help_text, **opts)


def world_flag_values(args: argparse.Namespace) -> dict[str, Any]:
    """{key: value} of the world flags in ``args`` (``add_world_args``)."""
    return {
        f.name: getattr(args, f.name)
        for f in world_keys()
        if f.metadata["flag"] is not None and hasattr(args, f.name)
    }


def unmet_needs(keys: dict[str, Any]) -> list[tuple[str, str, Any]]:
    """(key, needed key, needed value) of every key in ``keys`` that is off its default while the
    key it needs (its ``needs``) does not have the needed value."""
    out = []
    for f in world_keys():
        need = f.metadata["needs"]
        if need is not None and f.name in keys and keys[f.name] != f.default and keys.get(need[0]) != need[1]:
            out.append((f.name, need[0], need[1]))
    return out


def dependents(key: str) -> tuple[str, ...]:
    """The keys that need ``key`` (to have some value)."""
    return tuple(f.name for f in world_keys() if (f.metadata["needs"] or (None,))[0] == key)


def flag_of(key: str) -> str | None:
    return next(f.metadata["flag"] for f in world_keys() if f.name == key)
