"""The scenario options shared by ``mav-gs replay``, ``mav-swarm up`` and the target process:
--map, --target, --evader-speed-divisor, --evader-clearance-m, --cooperative, --sonar-beam-deg, --seed,
--target-at. One group, one
parser, one resolved ``Scenario``, so the commands can never read a flag differently."""

import argparse
from dataclasses import dataclass

from shapely.geometry import Point

from maps.loader import free_space, load_map
from maps.mapdata import MapData
from sitl.scenario import place_target
from sitl.world import evader_clearance, sonar_beam


class ScenarioError(ValueError):
    user_facing = True


@dataclass(frozen=True)
class Scenario:
    map_data: MapData
    seed: int
    cooperative: bool
    evader_divisor: float | None  # None: fixed target
    target_at: tuple[float, float] | None  # overrides the seed's placement only
    sonar_beam_deg: float = 0.0  # world.sonar_beam_deg: 0 = rays
    evader_clearance_m: float = 0.0  # world.evader_clearance_m: 0 = right up to walls

    @property
    def target_mode(self) -> str:
        return "fixed" if self.evader_divisor is None else "evader"

    def target_xy(self) -> tuple[float, float]:
        return self.target_at if self.target_at is not None else place_target(self.map_data, self.seed)


def _xy(text: str) -> tuple[float, float]:
    try:
        x, y = (float(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected X,Y in metres, got {text!r}") from None
    return x, y


def add_scenario_args(parser: argparse.ArgumentParser, *, map_default: str | None = "downtown") -> None:
    g = parser.add_argument_group("scenario")
    g.add_argument("--map", default=map_default, help="map name (plain, downtown, defense) or .geojson file "
                   "(default: %(default)s)")
    g.add_argument("--target", choices=("fixed", "evader"), default="fixed", help="fixed target or evader "
                   "(default: %(default)s)")
    g.add_argument("--evader-speed-divisor", type=float, default=None, metavar="K",
                   help="evader speed = MAV speed / K (default 3 when --target evader)")
    g.add_argument("--evader-clearance-m", type=float, default=0.0, metavar="M",
                   help="the evader never moves nearer than M to a building or the map edge (0 to 10; the "
                   "experiment key world.evader_clearance_m; default: %(default)s, right up to them)")
    g.add_argument("--cooperative", action="store_true", help="two tags are needed (experiment B)")
    g.add_argument("--sonar-beam-deg", type=float, default=0.0, metavar="DEG",
                   help="sonars perceive teammates and the target in a beam this wide (0 to 90; the "
                   "experiment key world.sonar_beam_deg); 0 = along rays (default: %(default)s)")
    g.add_argument("--seed", type=int, default=0, help="episode seed: target placement and the world's random "
                   "draws (default: %(default)s)")
    g.add_argument("--target-at", type=_xy, default=None, metavar="X,Y", help="place the target here (m), "
                   "overriding only the seed's placement")


def scenario_from_args(args: argparse.Namespace, map_override: str | None = None) -> Scenario:
    name = map_override or args.map
    if name is None:
        raise ScenarioError("no map given (--map)")
    map_data = load_map(name)
    if not 0 <= args.seed < 2**63:  # episode seeds are uint64 in the world and int64 on the wire of the outcome
        raise ScenarioError(f"--seed must be in [0, 2**63), got {args.seed}")
    divisor = args.evader_speed_divisor
    if args.target == "evader":
        divisor = 3.0 if divisor is None else divisor
        if not divisor > 1.0:
            raise ScenarioError(f"--evader-speed-divisor must be > 1, got {divisor}")
    elif divisor is not None:
        raise ScenarioError("--evader-speed-divisor needs --target evader")
    clearance = float(getattr(args, "evader_clearance_m", 0.0))
    if clearance and args.target != "evader":
        raise ScenarioError("--evader-clearance-m needs --target evader")
    try:
        evader_clearance(clearance)  # the world's own check
    except ValueError as exc:
        raise ScenarioError(f"--evader-clearance-m: {exc}") from None
    beam = float(getattr(args, "sonar_beam_deg", 0.0))
    try:
        sonar_beam(beam)  # the world's own check of the width
    except ValueError as exc:
        raise ScenarioError(f"--sonar-beam-deg: {exc}") from None
    if args.target_at is not None:
        x, y = args.target_at
        if not (0 <= x <= map_data.width_m and 0 <= y <= map_data.height_m):
            raise ScenarioError(f"--target-at {x},{y} is outside map {map_data.name!r} "
                                f"({map_data.width_m:g} x {map_data.height_m:g} m)")
        if not free_space(map_data).covers(Point(x, y)):  # where a MAV can be: the map minus its buildings
            raise ScenarioError(f"--target-at {x},{y} is inside a building of map {map_data.name!r}")
    return Scenario(map_data=map_data, seed=int(args.seed), cooperative=bool(args.cooperative),
                    evader_divisor=divisor, target_at=args.target_at, sonar_beam_deg=beam,
                    evader_clearance_m=clearance)
