"""The checks of a resolved experiment that no single key can make: keys that need another key's
value (the evader's divisor, a reading of beta, the GA's population arithmetic), the bounds of
what a run records and flies (flights, MAV-episodes a generation), the maps its tests spread
over (``world.maps``), plugin names, and an
``[optimizer]`` with the GA keys it does not read (``check_consistency``). Each failure is a
``ConfigError`` naming the file and the key.
"""

import dataclasses
import re

from evolve.config_keys import ConfigError
from evolve.config_schema import (
    CONTROLLERS,
    DEFAULT_BETA_OF,
    FITNESS_KINDS,
    FLIGHTS_MAX,
    MAPS_MAX,
    MAV_EPISODES_MAX,
    N_OUTPUTS,
    VARIANT_C_ELITES,
    ExperimentConfig,
    GAConfig,
    WorldConfig,
)
from sitl.settings import unmet_needs

_PLUGIN_RE = re.compile(r"^[A-Za-z_][\w.]*:[A-Za-z_]\w*$")


def _check_optimizer(source: str, cfg: ExperimentConfig) -> None:
    """An ``[optimizer]`` reads ga.population only: another [ga] key off its default is refused."""
    opt = cfg.optimizer
    assert opt is not None
    for f in dataclasses.fields(GAConfig):
        if f.name != "population" and getattr(cfg.ga, f.name) != f.default:
            raise ConfigError(
                f"{source}: 'ga.{f.name}' is read only by the GA; [optimizer] '{opt.name}' reads "
                "ga.population alone (leave the other [ga] keys out)"
            )
    try:
        opt.params(cfg.ga.population)
    except ValueError as exc:
        raise ConfigError(
            f"{source}: [optimizer] '{opt.name}' with ga.population = {cfg.ga.population}: {exc}"
        ) from None


def _check_maps(source: str, cfg: ExperimentConfig) -> None:
    """``world.maps``: 2 to MAPS_MAX maps, world.map left at its default, a test for every map."""
    maps = cfg.world.maps
    if not maps:
        return
    if not 2 <= len(maps) <= MAPS_MAX:
        raise ConfigError(
            f"{source}: 'world.maps' must list 2 to {MAPS_MAX} maps, got {len(maps)} "
            "(for one map, set world.map instead)"
        )
    default_map = next(f.default for f in dataclasses.fields(WorldConfig) if f.name == "map")
    if cfg.world.map != default_map:
        raise ConfigError(
            f"{source}: 'world.map' = {cfg.world.map!r} with 'world.maps': give every map in world.maps "
            "(its first is the run's main map) and leave world.map out"
        )
    if cfg.budget.tests < len(maps):
        raise ConfigError(
            f"{source}: budget.tests = {cfg.budget.tests} is fewer than the {len(maps)} maps of "
            "'world.maps' (test j flies on map j mod M: a map would fly no test)"
        )


def recorded_flights(generations: int, flights_every: int) -> int:
    """How many best-team flights a run records: generations 0, every, 2 * every, ... and the last
    one (``evolve.trainer``); only the last when ``flights_every`` is 0."""
    if flights_every <= 0:
        return 1
    every_k = -(-generations // flights_every)  # generations g < generations with g % every == 0
    return every_k + (0 if (generations - 1) % flights_every == 0 else 1)


def check_consistency(source: str, cfg: ExperimentConfig) -> None:
    w, ga = cfg.world, cfg.ga
    if w.target == "evader" and w.evader_speed_divisor is None:
        raise ConfigError(
            f"{source}: 'world.evader_speed_divisor' is required when world.target = 'evader' "
            "(the evader moves at MAV speed / divisor; the paper's A1..A5 use 2..6)"
        )
    for key, other, value in unmet_needs(
        {f.name: getattr(w, f.name) for f in dataclasses.fields(WorldConfig)}
    ):
        raise ConfigError(f"{source}: 'world.{key}' applies only to world.{other} = '{value}'")
    _check_maps(source, cfg)
    ctrl = cfg.network.controller
    if ctrl not in CONTROLLERS and not _PLUGIN_RE.match(ctrl):
        raise ConfigError(
            f"{source}: 'network.controller' must be one of {', '.join(CONTROLLERS)} or "
            f"module:Class of your own, got {ctrl!r}"
        )
    flights = recorded_flights(cfg.budget.generations, cfg.record.flights_every)
    if flights > FLIGHTS_MAX:
        raise ConfigError(
            f"{source}: 'record.flights_every' = {cfg.record.flights_every} records {flights} flights over "
            f"budget.generations = {cfg.budget.generations}; at most {FLIGHTS_MAX} (each flight's genome is kept "
            "in memory and in every checkpoint)"
        )
    mav_episodes = cfg.ga.population * cfg.budget.tests * cfg.world.team_size
    if mav_episodes > MAV_EPISODES_MAX:
        raise ConfigError(
            f"{source}: ga.population x budget.tests x world.team_size = {cfg.ga.population} x "
            f"{cfg.budget.tests} x {cfg.world.team_size} = {mav_episodes:,} MAV-episodes a generation; "
            f"at most {MAV_EPISODES_MAX:,} (memory grows with each)"
        )
    fit = cfg.fitness
    if fit.kind not in FITNESS_KINDS:
        if not _PLUGIN_RE.match(fit.kind):
            raise ConfigError(
                f"{source}: 'fitness.kind' must be one of {', '.join(FITNESS_KINDS)} or module:function "
                f"of your own, got {fit.kind!r}"
            )
        if fit.beta_of != "closest_tag" or fit.beta_without_tag != "zero" or fit.beta_approached_only:
            raise ConfigError(
                f"{source}: the fitness.beta_* keys are readings of the paper's formulas; "
                f"fitness.kind = {fit.kind!r} takes none"
            )
    elif fit.beta_of == "capturer":
        for key, value, default in (
            ("beta_without_tag", fit.beta_without_tag, "zero"),
            ("beta_approached_only", fit.beta_approached_only, False),
        ):
            if value != default:
                raise ConfigError(
                    f"{source}: 'fitness.{key}' is a reading of the closest tagger's beta; it needs "
                    f"fitness.beta_of = 'closest_tag' (the {fit.kind} fitness defaults to "
                    f"'{DEFAULT_BETA_OF[fit.kind]}')"
                )
    if cfg.optimizer is not None:
        _check_optimizer(source, cfg)
        return
    if ga.algorithm == "paper":
        if ga.parents > ga.population:
            raise ConfigError(
                f"{source}: 'ga.parents' ({ga.parents}) exceeds ga.population ({ga.population})"
            )
        if ga.parents * ga.copies != ga.population:
            raise ConfigError(
                f"{source}: ga.parents * ga.copies ({ga.parents} * {ga.copies} = {ga.parents * ga.copies}) "
                f"must equal ga.population ({ga.population}) for algorithm 'paper'"
            )
        if ga.sigma_scaling:
            raise ConfigError(f"{source}: 'ga.sigma_scaling' applies only to algorithm 'variant_c'")
    else:
        total = VARIANT_C_ELITES + ga.pairs + ga.immigrants
        if total != ga.population:
            raise ConfigError(
                f"{source}: 1 elite + ga.pairs + ga.immigrants (1 + {ga.pairs} + {ga.immigrants} = {total}) "
                f"must equal ga.population ({ga.population}) for algorithm 'variant_c'"
            )
        if ga.pairs < 1:
            raise ConfigError(f"{source}: 'ga.pairs' must be >= 1 for algorithm 'variant_c', got {ga.pairs}")
        neurons = cfg.network.hidden + N_OUTPUTS
        if ga.mutated_neurons > neurons:
            raise ConfigError(
                f"{source}: 'ga.mutated_neurons' ({ga.mutated_neurons}) exceeds the network's "
                f"{neurons} non-input neurons ({cfg.network.hidden} hidden + {N_OUTPUTS} outputs)"
            )
