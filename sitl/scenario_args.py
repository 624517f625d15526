"""The scenario options shared by ``mav-gs replay``, ``mav-gs fly`` and ``mav-swarm up``: the world
keys' flags (``sitl.settings.add_world_args``: --map, --target, --evader-speed-divisor,
--evader-clearance-m, --cooperative, --sonar-beam-deg), --seed and --target-at. One group, one
parser, one resolved ``Scenario`` (the world settings, the episode seed and a target override), so
the commands can never read a flag differently."""

import argparse
from dataclasses import dataclass

from shapely.geometry import Point

from maps.loader import free_space
from maps.mapdata import MapData
from sitl.scenario import place_target
from sitl.settings import WorldSettings, add_world_args, flag_of, unmet_needs, world_flag_values, world_keys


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


def add_scenario_args(parser: argparse.ArgumentParser, *, map_default: str | None = "downtown") -> None:
    g = parser.add_argument_group("scenario")
    add_world_args(g, map_default=map_default)
    g.add_argument(
        "--seed",
        type=int,
        default=0,
        help="episode seed: target placement and the world's random draws (default: %(default)s)",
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
    keys = world_flag_values(args)
    if map_override:
        keys["map"] = map_override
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
