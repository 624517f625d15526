"""The scenario options shared by ``mav-gs replay``, ``mav-gs fly`` and ``mav-swarm up`` (and the
swarm's processes): the world keys' flags (``sitl.settings.add_world_args``: --map, --target,
--evader-speed-divisor, --evader-clearance-m, --cooperative, --sonar-beam-deg, --tag-trigger),
--seed and --target-at. One group, one parser, one resolved ``Scenario`` (the world settings,
the episode seed and a target override), so the commands can never read a flag differently.

A command that flies a genome file (replay, ``mav-swarm up``) takes the flags with "not given"
defaults and resolves them over the scenario the file records (``scenario_with_genome``): the
file's scenario by default, each flag given over it with a warning, a map digest that differs
warned about, and one line saying what is flown."""

import argparse
from dataclasses import dataclass, field
from typing import Any

from shapely.geometry import Point

from maps.loader import MapError, free_space
from maps.mapdata import MapData
from sitl.scenario import place_target
from sitl.settings import (
    WorldSettings,
    add_world_args,
    dependents,
    flag_of,
    unmet_needs,
    world_flag_values,
    world_keys,
)


class ScenarioError(ValueError):
    user_facing = True


@dataclass(frozen=True)
class Scenario:
    """One episode to fly: the world settings, the episode seed and, optionally, where the target starts."""

    world: WorldSettings
    seed: int
    target_at: tuple[float, float] | None = None  # overrides the seed's placement only

    @property
    def map_data(self) -> MapData:
        return self.world.load_map()

    @property
    def cooperative(self) -> bool:
        return self.world.cooperative

    def target_xy(self) -> tuple[float, float]:
        return self.target_at if self.target_at is not None else place_target(self.map_data, self.seed)

    def to_argv(self) -> list[str]:
        """The flags that give this scenario to another process (``scenario_from_args`` reads them)."""
        out = [*self.world.to_argv(), "--seed", str(self.seed)]
        if self.target_at is not None:
            out += ["--target-at", f"{self.target_at[0]!r},{self.target_at[1]!r}"]
        return out


def _xy(text: str) -> tuple[float, float]:
    try:
        x, y = (float(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected X,Y in metres, got {text!r}") from None
    return x, y


def add_scenario_args(
    parser: argparse.ArgumentParser,
    *,
    map_default: str | None = "downtown",
    from_genome: bool = False,
    seed_from: str | None = None,
) -> None:
    """The scenario flags; ``from_genome``: of a command that flies a genome file, where a flag not
    given takes the genome's recorded value (``scenario_with_genome``). ``seed_from``: where the
    seed comes from when --seed is not given (its default is then None), in the help's words."""
    g = parser.add_argument_group(
        "scenario (default: the genome file's, as it was evolved)" if from_genome else "scenario"
    )
    add_world_args(g, map_default=map_default, from_genome=from_genome)
    g.add_argument(
        "--seed",
        type=int,
        default=None if seed_from else 0,
        help="episode seed: target placement and the world's random draws (default: "
        + (f"{seed_from}, else 0)" if seed_from else "%(default)s)"),
    )
    g.add_argument(
        "--target-at",
        type=_xy,
        default=None,
        metavar="X,Y",
        help="place the target here (m), overriding only the seed's placement",
    )


def world_from_args(args: argparse.Namespace, map_override: str | None = None) -> WorldSettings:
    """The world settings of the flags in ``args`` (``add_world_args``), checked with the flags'
    names in the messages; the map is loaded."""
    keys = {k: v for k, v in world_flag_values(args).items() if v is not None}  # None: not given
    if map_override:
        keys["map"] = map_override
    return _world_of(keys)


def swarm_world(
    args: argparse.Namespace, recorded: dict | None, *, source: str
) -> tuple[WorldSettings, list[str]]:
    """The world of a tool attached to a running swarm (``mav-gs fly --credentials``): the swarm's
    own scenario ``recorded`` (its credentials' ``swarm.scenario``, a ``WorldSettings.to_record``
    object, written by ``mav-swarm up --export-credentials``) when no world flag is given off its
    default; the flags' world otherwise, with a warning that it replaces the swarm's. Without a
    recorded scenario, the flags' world. Returns (world, warnings)."""
    flags_world = world_from_args(args)
    if recorded is None:
        return flags_world, []
    try:
        swarm = WorldSettings.from_record(recorded)
    except ValueError as exc:
        raise ScenarioError(f"{source}: 'swarm.scenario': {exc}") from None
    defaults = {f.name: f.default for f in world_keys()}
    given = sorted(k for k, v in world_flag_values(args).items() if v is not None and v != defaults[k])
    if not given:
        swarm.load_map()
        return swarm, []
    return flags_world, [
        f"warning: {', '.join(flag_of(k) for k in given)} given: recording the flags' scenario, not the "
        f"swarm's from {source} ({swarm.describe()})"
    ]


def _world_of(keys: dict[str, Any]) -> WorldSettings:
    """The world settings of these keys (by the flags' rules), with the flags' names in the messages."""
    if keys.get("map") is None:
        raise ScenarioError("no map given (--map)")
    divisor = keys.get("evader_speed_divisor")
    if keys.get("target") == "evader":
        divisor = keys["evader_speed_divisor"] = 3.0 if divisor is None else divisor
        if not divisor > 1.0:
            raise ScenarioError(f"--evader-speed-divisor must be > 1, got {divisor}")
    for key, other, value in unmet_needs(keys):
        raise ScenarioError(f"{flag_of(key)} needs {flag_of(other)} {value}")
    for f in world_keys():  # each key's own check, named by its flag
        check = f.metadata["check"]
        if f.name in keys and check is not None:
            try:
                check(keys[f.name])
            except ValueError as exc:
                raise ScenarioError(f"{flag_of(f.name)}: {exc}") from None
    world = WorldSettings(**keys)
    world.load_map()
    return world


def scenario_for(world: WorldSettings, seed: int, target_at: tuple[float, float] | None) -> Scenario:
    """The episode ``seed`` of ``world`` (with the target at ``target_at`` if given), checked."""
    map_data = world.load_map()
    if not 0 <= seed < 2**63:  # episode seeds are uint64 in the world and int64 on the wire of the outcome
        raise ScenarioError(f"--seed must be in [0, 2**63), got {seed}")
    if target_at is not None:
        x, y = target_at
        if not (0 <= x <= map_data.width_m and 0 <= y <= map_data.height_m):
            raise ScenarioError(
                f"--target-at {x},{y} is outside map {map_data.name!r} "
                f"({map_data.width_m:g} x {map_data.height_m:g} m)"
            )
        if not free_space(map_data).covers(Point(x, y)):  # where a MAV can be: the map minus its buildings
            raise ScenarioError(f"--target-at {x},{y} is inside a building of map {map_data.name!r}")
    return Scenario(world=world, seed=int(seed), target_at=target_at)


def scenario_from_args(args: argparse.Namespace, map_override: str | None = None) -> Scenario:
    return scenario_for(world_from_args(args, map_override), args.seed, args.target_at)


@dataclass(frozen=True)
class GenomeScenario:
    """The scenario a genome file is flown in, and what a command says about it (on stderr)."""

    scenario: Scenario
    line: str  # "scenario from FILE: map plain (sha256 1a2b…), ..."
    # Each one line: a flag over a recorded value, a map whose digest is not the recorded one.
    warnings: list[str] = field(default_factory=list)


def _shown(value: Any) -> str:
    return "none" if value is None else f"{value:g}" if isinstance(value, float) else str(value)


def scenario_with_genome(
    args: argparse.Namespace,
    recorded: dict | None,
    *,
    source: str,
    tag_trigger: str,
    cooperative: bool,
    signals: int = 0,
) -> GenomeScenario:
    """The scenario of the flags in ``args`` (``add_scenario_args(from_genome=True)``: None = not
    given) over a genome file's recorded scenario ``recorded`` (its field ``scenario``, a
    ``WorldSettings.to_record`` object; None for a file from before scenarios were recorded:
    the keys' defaults, the flags' defaults of before, with the genome's ``tag_trigger`` and
    ``cooperative`` and ``signals`` (its layout), which every genome file has). A flag given with another value
    than the recorded one wins, with a warning; turning an evader into a fixed target drops the
    recorded evader keys. The map is looked up by its recorded name; a map of that name (given
    or not) whose content digest differs from the recorded one is flown, with a warning naming
    both digests."""
    given = {k: v for k, v in world_flag_values(args).items() if v is not None}
    if recorded is not None:
        try:
            base_world = WorldSettings.from_record(recorded)
        except ValueError as exc:
            raise ScenarioError(f"{source}: field 'scenario': {exc}") from None
        base = {f.name: getattr(base_world, f.name) for f in world_keys()}
    else:
        base = {f.name: f.default for f in world_keys()}
    base["tag_trigger"], base["cooperative"] = tag_trigger, bool(cooperative)  # what the genome itself says
    base["signals"] = int(signals)
    warnings = []
    if recorded is not None:
        for key, value in given.items():
            if value != base[key]:
                warnings.append(
                    f"warning: {flag_of(key)} {_shown(value)} overrides the {key} {_shown(base[key])} "
                    f"recorded in {source}"
                )
    keys = dict(base)
    if given.get("target", base["target"]) != "evader":
        for dep in dependents("target"):  # an evader's keys do not carry over to a fixed target
            keys[dep] = next(f.default for f in world_keys() if f.name == dep)
    keys.update(given)
    try:
        world = _world_of(keys)
    except MapError as exc:
        if "map" in given or recorded is None:
            raise
        raise ScenarioError(
            f"{source}: its recorded map {keys['map']!r} cannot be loaded here ({exc}); give --map"
        ) from None
    overridden = bool(warnings)
    recorded_sha = (recorded or {}).get("map_sha256")
    found_sha = world.load_map().content_sha256
    if recorded_sha and world.map == base["map"] and recorded_sha != found_sha:  # that name, given or not
        warnings.append(
            f"warning: map {world.map!r} found here has sha256 {found_sha}, but {source} was evolved on "
            f"sha256 {recorded_sha}; flying the map found here"
        )
    if recorded is None:
        line = (
            f"scenario from {source}: not recorded (a genome file from before mavswarm recorded it); "
            f"flying the flags' scenario: {world.describe()}"
        )
    else:
        line = f"scenario from {source}{' and flags' if overridden else ''}: {world.describe()}"
    return GenomeScenario(scenario_for(world, args.seed, args.target_at), line, warnings)
