"""Experiment configs: the schema, loading and checking of experiment TOML files, and writing back.

An experiment is a small TOML file (docs/file-formats.md, "Experiment files"); the paper's experiments
ship as ``evolve/experiments/NAME.toml`` and a user may copy and edit one, or pass any path.
Schema (every key has the default shown, except ``world.evader_speed_divisor``)::

    name = "A1"                      # defaults to the file's stem; letters, digits, . _ -
    description = "..."
    [world]   map = "downtown"  target = "fixed" | "evader"  evader_speed_divisor (evader only, > 1)
              cooperative = false  sonar_beam_deg = 0.0 (0 = rays; up to 90)
              evader_clearance_m = 0.0 (evader only; up to 10)
    [network] hidden = 15            # inputs (7, or 9 when cooperative) are derived, not a key
              tag_trigger = "level" | "rising"
              controller = "feedforward" | "elman" | "module:Class" (autopilot.controller)
    [fitness] kind = "individual" | "cooperative" | "generalization"
              beta_of = "capturer" | "closest_tag" (default: capturer for cooperative, else closest_tag)
              beta_without_tag = "zero" | "team_energy"  beta_approached_only = false
    [ga]      algorithm = "paper" | "variant_c"  population = 100  parents = 20  copies = 5
              mutation_rate = 0.25  mutation_range = 0.5  sigma_scaling = false
              pairs = 94  immigrants = 5  mutated_neurons = 3
    [budget]  generations = 2500  tests = 4  runs = 10
    [record]  checkpoint_every = 25  flights_every = 250
    [optimizer] name = "cma_es" | "sep_cma_es" | "openai_es" | "cma_me"  + its hyper-parameters
              (optional: without it the run uses the GA of [ga]; docs/optimizers.md)

Which GA keys an algorithm reads: "paper" (truncation: the best ``parents`` each make ``copies``
copies, every gene mutated with probability ``mutation_rate`` by uniform
[-mutation_range, +mutation_range], the best's first copy unmutated) reads population, parents,
copies, mutation_rate, mutation_range; it needs parents * copies == population. "variant_c" (one
elite, ``pairs`` roulette pairs each giving one neuron-wise crossover child whose
``mutated_neurons`` random non-input neurons are shifted by uniform [-mutation_range,
+mutation_range], ``immigrants`` new random individuals; roulette on sigma-scaled expected values
when ``sigma_scaling``) reads population, pairs, immigrants, mutated_neurons, mutation_range,
sigma_scaling; it needs 1 + pairs + immigrants == population. The keys an algorithm does not read
keep their defaults harmlessly; ``sigma_scaling = true`` with "paper" is refused.
``record.checkpoint_every`` and ``record.flights_every`` are in generations; 0 means "only at the
end of the run".

Upper bounds: the keys that size a run's memory have one (``_Spec.hi`` with its reason in
``_Spec.hi_why``; see "Memory bounds" below): ga.population <= 10,000, budget.tests <= 1,000,
network.hidden <= 1,000, budget.generations <= 100,000, budget.runs <= 1,000, at most 1,000
recorded flights per run (generations / record.flights_every), ga.mutation_range <= 1,000. Each
is at least 20 times the paper's value (population 100, tests 12, hidden 18, generations 5,000,
21 flights); a value above one is refused, naming the file and the key, before anything is
allocated.

Run records and experiment files: ``to_toml`` writes a run's resolved config (a *record*, first
line ``RECORD_HEADER``) with every key except those added after runs existed, which it writes only
off the value an absent key had before the key existed (``_Spec.legacy``, or the default where the
key's default never changed). A record therefore reads back as the run used it, whatever a key's
default is today: ``fitness.beta_of``, absent from every record written before the key existed,
reads as "closest_tag" in a record and as the kind's default in an experiment file.

Map paths: ``world.map`` is a packaged map's bare name or a .geojson path. A relative path is
relative to the folder of the file it is written in (``ExperimentConfig.base_dir``: the
experiment file's, or the run directory's for its config.toml), one given to ``with_overrides``
(``--set world.map=...``) to the working directory; ``resolved_map`` gives the path the world
loads. The value is kept as written, so ``to_toml`` does not depend on where the file is.

Anything wrong is a ``ConfigError`` naming the file and the dotted key: an unknown key (with the
closest known one, by difflib), a wrong type, a value out of range, a missing required key.
"""

import dataclasses
import difflib
import math
import re
import tomllib
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

from evolve.optimizer_params import OPTIMIZER_PARAMS, toml_fields
from sitl.params import TEAM_SIZE
from sitl.settings import WorldSettings, dependents, unmet_needs, world_keys

TARGET_MODES = ("fixed", "evader")
FITNESS_KINDS = ("individual", "cooperative", "generalization")  # evolve.fitness.FITNESS keys
BETA_WITHOUT_TAG = ("zero", "team_energy")  # beta of a test without a tag (evolve.fitness)
# Whose energy beta reads (evolve.fitness): the MAV whose tag captured the target (fitness (2) as the
# paper writes it), or the MAV that tagged closest (formula (1)'s beta; (2) as read before).
BETA_OF = ("capturer", "closest_tag")
DEFAULT_BETA_OF = {"individual": "closest_tag", "cooperative": "capturer", "generalization": "closest_tag"}
RECORD_HEADER = "# Resolved mavswarm experiment config"  # first line of every run's config.toml
TAG_TRIGGERS = ("level", "rising")  # autopilot.network.TAG_TRIGGERS (a test checks they agree)
CONTROLLERS = ("feedforward", "elman")  # autopilot.controller.BUILT_IN (a test checks they agree)
_PLUGIN_RE = re.compile(r"^[A-Za-z_][\w.]*:[A-Za-z_]\w*$")
ALGORITHMS = ("paper", "variant_c")
VARIANT_C_ELITES = 1  # the paper's experiment C keeps exactly one elite
N_OUTPUTS = 2  # steering and tag
VARIANTS_DIR = "variants"  # evolve/experiments/variants/: shipped variants, not part of "all"
OPTIMIZERS_DIR = "optimizers"  # evolve/experiments/optimizers/: other optimizers, not part of "all"
_NAME_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]*$")
_BARE_MAP_RE = re.compile(r"^[A-Za-z0-9_-]+$")  # a packaged map's name (maps.loader.resolve_map_path)


# Memory bounds. Measured with tracemalloc over one generation (evaluate + fitness + history row +
# tell): about 550 bytes per episode (population x tests: the evaluator's per-episode outputs,
# the distances derived from them and the fitness's per-episode summaries) plus about 40 bytes per
# gene of the population (five float64 copies of the genomes: the optimizer's state, ask's
# output, tell's children). With every key at its bound, 10,000 teams x 1,000 tests x 550 B =
# 5.5 GB plus 10,000 x 12,002 genes (a 9-1000-2 network) x 40 B = 4.8 GB: about 10 GB, which
# fits this project's 24 GiB machine beside the OS and a second process.
POPULATION_MAX = 10_000  # the paper's 100, x 100
TESTS_MAX = 1_000  # the paper's 12 (B and C), x 83
HIDDEN_MAX = 1_000  # the paper's 18 (B), x 55
# history.csv is read whole on resume, by replay and by the report (about 0.7 KB per row in memory).
GENERATIONS_MAX = 100_000  # the paper's 5,000 (B and C), x 20
RUNS_MAX = 1_000  # the paper's 10, x 100: a report holds every run's history (1,000 x 5,000 rows = 3.5 GB)
# Each recorded flight's genome is kept in memory and in every checkpoint, and every flight is
# flown again when a run resumes; the paper's budget records 21 (5,000 generations, every 250).
FLIGHTS_MAX = 1_000
# The per-episode outputs grow with the team: a generation's MAV-episodes are bounded so that
# the estimate above holds with a team of TEAM_SIZE (population and tests at their bounds).
MAV_EPISODES_MAX = POPULATION_MAX * TESTS_MAX * TEAM_SIZE
# Genes move by at most this per mutation; a huge range overflows genes to infinity, and a genome
# with an infinite gene can be neither flown nor saved (autopilot.genome_file refuses it).
MUTATION_RANGE_MAX = 1_000.0  # the paper's 0.5, x 2,000


class ConfigError(ValueError):
    """A bad experiment file or override; the CLI prints it as one line, without a traceback."""

    user_facing = True


@dataclass(frozen=True)
class _Spec:
    kind: type  # str, int, float or bool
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


def _key(default: Any, kind: type, doc: str, **limits: Any) -> Any:
    return field(default=default, metadata={"spec": _Spec(kind, doc, **limits)})


def _world_config() -> type:
    """The [world] table: one key per world key that ``sitl.settings.WorldSettings`` gives a
    ``toml`` entry (its kind, doc and limits), in the settings' order."""
    fields = [
        (f.name, f.type, _key(f.default, **f.metadata["toml"]))
        for f in world_keys()
        if f.metadata["toml"] is not None
    ]
    cls = dataclasses.make_dataclass("WorldConfig", fields, frozen=True)
    cls.__module__ = __name__
    cls.__doc__ = "The [world] table of an experiment file (the keys of ``sitl.settings.WorldSettings``)."
    return cls


WorldConfig = _world_config()


@dataclass(frozen=True)
class NetworkConfig:
    hidden: int = _key(
        15,
        int,
        "hidden neurons; inputs (7, or 9 if cooperative) are derived",
        lo=1,
        hi=HIDDEN_MAX,
        hi_why="the population's genomes must fit in memory",
    )
    tag_trigger: str = _key(
        "level",
        str,
        "the tag fires: level (whenever its output is high) or rising (only when it turns high)",
        choices=TAG_TRIGGERS,
        omit_default=True,
    )
    controller: str = _key(
        "feedforward",
        str,
        "the controller: feedforward (the paper's network), elman (recurrent: the hidden layer also "
        "sees its values of the last step), or module:Class of your own (autopilot.controller)",
        omit_default=True,
    )


@dataclass(frozen=True)
class FitnessConfig:
    kind: str = _key(
        "individual",
        str,
        "formula (1) individual, (2) cooperative, (3) generalization, or module:function of your "
        "own (evolve.fitness.register_fitness)",
    )
    # Not given (None): the kind's default (DEFAULT_BETA_OF), set on construction.
    beta_of: str | None = _key(
        None,
        str,
        "whose energy beta reads: capturer (the MAV whose tag captured the target; a test without a "
        "capture adds 0) or closest_tag (the MAV that tagged closest); default capturer for "
        "cooperative, else closest_tag",
        choices=BETA_OF,
        legacy="closest_tag",
    )
    beta_without_tag: str = _key(
        "zero",
        str,
        "beta of a test in which no MAV tagged: zero, or team_energy (the team's mean energy left)",
        choices=BETA_WITHOUT_TAG,
        omit_default=True,
    )
    beta_approached_only: bool = _key(
        False,
        bool,
        "beta counts the closest tag only when it approached (within 56 m); a farther one counts as no tag",
        omit_default=True,
    )

    def __post_init__(self) -> None:
        if self.beta_of is None:
            object.__setattr__(self, "beta_of", DEFAULT_BETA_OF.get(self.kind, "closest_tag"))


@dataclass(frozen=True)
class GAConfig:
    algorithm: str = _key(
        "paper", str, "paper (truncation + copies) or variant_c (roulette + crossover)", choices=ALGORITHMS
    )
    population: int = _key(
        100,
        int,
        "teams (genomes) per generation",
        lo=2,
        hi=POPULATION_MAX,
        hi_why="a generation's episodes and genomes must fit in memory",
    )
    parents: int = _key(20, int, "paper: best teams that reproduce", lo=1)
    copies: int = _key(5, int, "paper: copies per parent (parents * copies = population)", lo=1)
    mutation_rate: float = _key(
        0.25, float, "paper: probability that a gene of a copy mutates", lo=0.0, hi=1.0
    )
    mutation_range: float = _key(
        0.5,
        float,
        "mutation adds uniform [-range, +range]",
        lo=0.0,
        hi=MUTATION_RANGE_MAX,
        hi_why="genes must stay finite",
    )
    sigma_scaling: bool = _key(False, bool, "variant_c: sigma-scale the roulette's expected values")
    pairs: int = _key(94, int, "variant_c: roulette parent pairs, one child each", lo=0)
    immigrants: int = _key(5, int, "variant_c: new random individuals per generation", lo=0)
    mutated_neurons: int = _key(3, int, "variant_c: non-input neurons mutated per child", lo=0)


@dataclass(frozen=True)
class BudgetConfig:
    generations: int = _key(
        2500,
        int,
        "generations per run",
        lo=1,
        hi=GENERATIONS_MAX,
        hi_why="history.csv is read whole on resume, replay and report",
    )
    tests: int = _key(
        4,
        int,
        "episodes per team per generation (half inside the enclosure)",
        lo=1,
        hi=TESTS_MAX,
        hi_why="a generation's episodes must fit in memory",
    )
    runs: int = _key(
        10,
        int,
        "independent runs (replications) of the experiment",
        lo=1,
        hi=RUNS_MAX,
        hi_why="a report holds every run's history",
    )


@dataclass(frozen=True)
class RecordConfig:
    checkpoint_every: int = _key(25, int, "generations between checkpoints (0: only at the end)", lo=0)
    flights_every: int = _key(
        250, int, "generations between recorded best-team flights (0: only at the end)", lo=0
    )


_SECTIONS: dict[str, type] = {
    "world": WorldConfig,
    "network": NetworkConfig,
    "fitness": FitnessConfig,
    "ga": GAConfig,
    "budget": BudgetConfig,
    "record": RecordConfig,
}
_TOP_KEYS = ("name", "description")


@dataclass(frozen=True)
class OptimizerConfig:
    """The ``[optimizer]`` table: an optimizer of ``evolve.optimizer_params.OPTIMIZER_PARAMS`` and
    every one of its hyper-parameters, (key, value) in the params class's order."""

    name: str
    settings: tuple[tuple[str, Any], ...]

    def params(self, population: int) -> Any:
        """The optimizer's params object for ``population`` genomes per generation."""
        return OPTIMIZER_PARAMS[self.name](pop_size=population, **dict(self.settings))


@dataclass(frozen=True)
class ExperimentConfig:
    """A resolved experiment: every key has its value; compare two with ``==``."""

    name: str
    description: str = ""
    world: WorldConfig = field(default_factory=WorldConfig)
    network: NetworkConfig = field(default_factory=NetworkConfig)
    fitness: FitnessConfig = field(default_factory=FitnessConfig)
    ga: GAConfig = field(default_factory=GAConfig)
    budget: BudgetConfig = field(default_factory=BudgetConfig)
    record: RecordConfig = field(default_factory=RecordConfig)
    # The folder a relative ``world.map`` path is relative to: the experiment file's (or the run
    # directory's, for its config.toml). Not a key: never written, not compared.
    base_dir: Path | None = field(default=None, compare=False, repr=False)
    optimizer: OptimizerConfig | None = None  # None: the GA of [ga] (every run made before the key)

    @property
    def n_inputs(self) -> int:
        """7 network inputs (distance, 3 bearing bits, 3 sonars), 9 in cooperative mode."""
        return 9 if self.world.cooperative else 7

    @property
    def network_layout(self) -> tuple[int, int, int]:
        """(inputs, hidden, outputs) of the team's feed-forward network."""
        return (self.n_inputs, self.network.hidden, N_OUTPUTS)


def map_is_file(map_value: str) -> bool:
    """Whether a ``world.map`` value names a file (anything but a packaged map's bare name)."""
    return not _BARE_MAP_RE.match(map_value)


def resolved_map(cfg: ExperimentConfig) -> str:
    """``world.map`` as the world loads it: a packaged name as is, a file path made absolute
    against ``cfg.base_dir`` (the experiment file's folder) when it is relative."""
    value = cfg.world.map
    if not map_is_file(value):
        return value
    path = Path(value).expanduser()
    if not path.is_absolute() and cfg.base_dir is not None:
        path = Path(cfg.base_dir) / path
    return str(path)


def world_settings(cfg: ExperimentConfig) -> WorldSettings:
    """The experiment's world keys as the one settings value every consumer takes: the [world]
    section key for key (same names, the map path resolved by ``resolved_map``), and the
    network's tag trigger."""
    keys = {f.name: getattr(cfg.world, f.name) for f in dataclasses.fields(WorldConfig)}
    keys["map"] = resolved_map(cfg)
    return WorldSettings(**keys, tag_trigger=cfg.network.tag_trigger)


def _section_keys(section: str) -> tuple[str, ...]:
    return tuple(f.name for f in dataclasses.fields(_SECTIONS[section]))


# Flat override names ("generations") -> dotted ("budget.generations"); every key name is unique.
_FLAT: dict[str, str] = {k: k for k in _TOP_KEYS}
for _sec in _SECTIONS:
    for _k in _section_keys(_sec):
        assert _k not in _FLAT, f"config key {_k!r} appears in two sections"
        _FLAT[_k] = f"{_sec}.{_k}"


def _suggest(word: str, candidates: list[str] | tuple[str, ...]) -> str | None:
    lowered = {c.lower(): c for c in candidates}
    hit = difflib.get_close_matches(word.lower(), list(lowered), n=1, cutoff=0.6)
    return lowered[hit[0]] if hit else None


def _unknown(source: str, dotted: str, key: str, candidates: tuple[str, ...]) -> ConfigError:
    guess = _suggest(key, candidates)
    if guess is not None:
        hint = f"did you mean '{guess}'?"
    elif key in _FLAT and "." in _FLAT[key]:
        hint = f"it belongs in [{_FLAT[key].split('.')[0]}]"
    else:
        hint = "known keys: " + ", ".join(candidates)
    return ConfigError(f"{source}: unknown key '{dotted}' ({hint})")


def _describe(value: Any) -> str:
    kind = {bool: "boolean", int: "integer", float: "float", str: "string", dict: "table", list: "array"}
    return f"{kind.get(type(value), type(value).__name__)} {value!r}"


def _check_value(source: str, dotted: str, value: Any, spec: _Spec) -> Any:
    """The value converted to spec.kind, or a ConfigError saying what is wrong with it."""
    if spec.kind is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{source}: '{dotted}' must be true or false, got {_describe(value)}")
        return value
    if spec.kind is str:
        if not isinstance(value, str):
            raise ConfigError(f"{source}: '{dotted}' must be a string, got {_describe(value)}")
        if spec.choices is not None and value not in spec.choices:
            options = ", ".join(f"'{c}'" for c in spec.choices)
            guess = _suggest(value, spec.choices)
            hint = f" (did you mean '{guess}'?)" if guess else ""
            raise ConfigError(f"{source}: '{dotted}' must be one of {options}, got '{value}'{hint}")
        return value
    if spec.kind is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{source}: '{dotted}' must be an integer, got {_describe(value)}")
    else:  # float: an integer is accepted and converted
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{source}: '{dotted}' must be a number, got {_describe(value)}")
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


def _build_section(source: str, section: str, table: Any, record: bool = False) -> Any:
    cls = _SECTIONS[section]
    if not isinstance(table, dict):
        raise ConfigError(f"{source}: '{section}' must be a table ([{section}]), got {_describe(table)}")
    keys = _section_keys(section)
    for key in table:
        if key not in keys:
            raise _unknown(source, f"{section}.{key}", key, keys)
    values = {}
    for f in dataclasses.fields(cls):
        spec = f.metadata["spec"]
        if f.name in table:
            values[f.name] = _check_value(source, f"{section}.{f.name}", table[f.name], spec)
        elif record and spec.legacy is not None:
            values[f.name] = spec.legacy
    return cls(**values)


def _build_optimizer(source: str, table: Any) -> OptimizerConfig:
    """The ``[optimizer]`` table checked like every other: ``name`` required, then only that
    optimizer's keys (each checked by its ``metadata["toml"]``), absent ones at their defaults."""
    if not isinstance(table, dict):
        raise ConfigError(f"{source}: 'optimizer' must be a table ([optimizer]), got {_describe(table)}")
    if "name" not in table:
        raise ConfigError(f"{source}: 'optimizer.name' is required (one of {', '.join(OPTIMIZER_PARAMS)})")
    name = _check_value(
        source, "optimizer.name", table["name"], _Spec(str, "optimizer", choices=tuple(OPTIMIZER_PARAMS))
    )
    specs = {f.name: (f.default, _Spec(**f.metadata["toml"])) for f in toml_fields(OPTIMIZER_PARAMS[name])}
    keys = ("name", *specs)
    for key in table:
        if key not in keys:
            raise _unknown(source, f"optimizer.{key}", key, keys)
    settings = tuple(
        (k, _check_value(source, f"optimizer.{k}", table[k], spec) if k in table else default)
        for k, (default, spec) in specs.items()
    )
    return OptimizerConfig(name, settings)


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


def recorded_flights(generations: int, flights_every: int) -> int:
    """How many best-team flights a run records: generations 0, every, 2 * every, ... and the last
    one (``evolve.trainer``); only the last when ``flights_every`` is 0."""
    if flights_every <= 0:
        return 1
    every_k = -(-generations // flights_every)  # generations g < generations with g % every == 0
    return every_k + (0 if (generations - 1) % flights_every == 0 else 1)


def _check_consistency(source: str, cfg: ExperimentConfig) -> None:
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


def experiment_from_dict(
    data: dict[str, Any],
    *,
    source: str,
    default_name: str | None = None,
    record: bool = False,
    base_dir: Path | None = None,
) -> ExperimentConfig:
    """Check a parsed TOML document and resolve it; ``source`` names it in error messages and
    ``default_name`` is the name when the document has none (a file's stem). ``record``: the
    document is a run's config.toml, whose absent keys keep their legacy meaning (module docstring).
    ``base_dir``: the folder a relative ``world.map`` path is relative to (the file's)."""
    allowed = (*_TOP_KEYS, *_SECTIONS, "optimizer")
    for key in data:
        if key not in allowed:
            raise _unknown(source, key, key, allowed)
    name = data.get("name", default_name)
    if name is None:
        raise ConfigError(f"{source}: 'name' is required")
    name = _check_value(source, "name", name, _Spec(str, "experiment name"))
    if not _NAME_RE.match(name):
        raise ConfigError(
            f"{source}: 'name' must be letters, digits, '.', '_' or '-' (a run folder's name), got {name!r}"
        )
    description = _check_value(source, "description", data.get("description", ""), _Spec(str, "description"))
    sections = {sec: _build_section(source, sec, data.get(sec, {}), record) for sec in _SECTIONS}
    optimizer = _build_optimizer(source, data["optimizer"]) if "optimizer" in data else None
    cfg = ExperimentConfig(
        name=name, description=description, **sections, base_dir=base_dir, optimizer=optimizer
    )
    _check_consistency(source, cfg)
    return cfg


def loads_experiment(
    text: str,
    *,
    source: str = "<string>",
    default_name: str | None = None,
    record: bool | None = None,
    base_dir: Path | None = None,
) -> ExperimentConfig:
    """Parse and resolve experiment TOML text. ``record``: the text is a run's config.toml (absent
    keys keep their legacy meaning); None: it is one if it starts with ``RECORD_HEADER``, as every
    config.toml that ``to_toml`` wrote does. ``base_dir``: the folder of the file the text is from
    (a relative ``world.map`` path is relative to it; None: to the working directory)."""
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{source}: not valid TOML: {exc}") from None
    if record is None:
        record = text.startswith(RECORD_HEADER)
    return experiment_from_dict(
        data, source=source, default_name=default_name, record=record, base_dir=base_dir
    )


def _packaged_dir() -> Any:
    return resources.files("evolve").joinpath("experiments")


def _packaged_files(folder: str | None = None) -> dict[str, Any]:
    """Shipped experiment files by stem, sorted by stem: the paper's (``experiments/``), or with
    ``folder="variants"`` the variants kept to study where ours differ (``experiments/variants/``)."""
    base = _packaged_dir() if folder is None else _packaged_dir().joinpath(folder)
    if not base.is_dir():
        return {}
    found = {e.name[: -len(".toml")]: e for e in base.iterdir() if e.name.endswith(".toml")}
    return dict(sorted(found.items()))


def load_experiment(name_or_path: str | Path) -> ExperimentConfig:
    """An experiment by shipped name ("A1" -> evolve/experiments/A1.toml) or by path to a TOML file
    (a ``Path``, or a string that ends in ``.toml`` or contains a ``/``)."""
    text_name = str(name_or_path)
    if isinstance(name_or_path, Path) or text_name.endswith(".toml") or "/" in text_name or "\\" in text_name:
        path = Path(name_or_path)
        try:
            text = path.read_text(encoding="utf-8")
        except FileNotFoundError:
            raise ConfigError(f"{path}: no such experiment file") from None
        except (OSError, UnicodeDecodeError) as exc:
            raise ConfigError(f"{path}: cannot read: {exc}") from None
        return loads_experiment(
            text, source=str(path), default_name=path.stem, base_dir=path.expanduser().resolve().parent
        )
    shipped = {**_packaged_files(OPTIMIZERS_DIR), **_packaged_files(VARIANTS_DIR), **_packaged_files()}
    if text_name not in shipped:
        guess = _suggest(text_name, list(shipped))
        hint = f"did you mean '{guess}'? " if guess else ""
        raise ConfigError(
            f"unknown experiment '{text_name}' ({hint}shipped: {', '.join(shipped)}; or give a path to a .toml file)"
        )
    entry = shipped[text_name]
    return loads_experiment(
        entry.read_text(encoding="utf-8"),
        source=entry.name,
        default_name=text_name,
        base_dir=Path(str(entry)).parent,
    )


def experiment_paths() -> list[tuple[str, Path]]:
    """(name, file) of every shipped experiment: the paper's, the variants, the other optimizers'."""
    files = {**_packaged_files(), **_packaged_files(VARIANTS_DIR), **_packaged_files(OPTIMIZERS_DIR)}
    return [(stem, Path(str(e))) for stem, e in files.items()]


def list_experiments() -> list[tuple[str, str]]:
    """(name, description) of every shipped experiment of the paper, sorted by file name."""
    return [(cfg.name, cfg.description) for cfg in (load_experiment(stem) for stem in _packaged_files())]


def list_variants() -> list[tuple[str, str]]:
    """(name, description) of every shipped variant (``experiments/variants/``): an experiment of
    the paper with one choice changed, named ``<experiment>-<what changed>``."""
    return [
        (cfg.name, cfg.description)
        for cfg in (load_experiment(stem) for stem in _packaged_files(VARIANTS_DIR))
    ]


def list_optimizer_experiments() -> list[tuple[str, str]]:
    """(name, description) of every shipped experiment with an ``[optimizer]``
    (``experiments/optimizers/``): a paper experiment flown with an optimizer from a library."""
    return [
        (cfg.name, cfg.description)
        for cfg in (load_experiment(stem) for stem in _packaged_files(OPTIMIZERS_DIR))
    ]


def to_dict(cfg: ExperimentConfig) -> dict[str, Any]:
    """The config as a TOML-shaped dict (sections as sub-dicts); unset optional keys are left out."""
    out: dict[str, Any] = {"name": cfg.name, "description": cfg.description}
    for sec in _SECTIONS:
        out[sec] = {k: v for k, v in dataclasses.asdict(getattr(cfg, sec)).items() if v is not None}
    if cfg.optimizer is not None:
        out["optimizer"] = {"name": cfg.optimizer.name, **dict(cfg.optimizer.settings)}
    return out


def _toml_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        return repr(value)  # shortest round-tripping form, always with '.' or an exponent
    if isinstance(value, str):
        escaped = value.replace("\\", "\\\\").replace('"', '\\"')
        escaped = "".join(c if (ord(c) >= 0x20 and ord(c) != 0x7F) else f"\\u{ord(c):04x}" for c in escaped)
        return f'"{escaped}"'
    raise TypeError(f"no TOML form for {value!r}")


def to_toml(cfg: ExperimentConfig, *, every_key: bool = False) -> str:
    """The resolved config as TOML with every key written (an unset evader divisor as a comment;
    a key marked ``omit_default`` only when it is not at its default, one with a ``legacy`` value
    only when it is not at that value); ``loads_experiment(to_toml(cfg)) == cfg`` (the text is a
    record). This is what a run directory saves. ``every_key``: write those keys too, under a
    header that is not a record's (``mav-gs experiments show``: the text reads back as the same
    experiment, every key explicit)."""
    header = (
        f"# Experiment {cfg.name}, resolved: every key, defaults included, as a run would use it."
        if every_key
        else f"{RECORD_HEADER}: every key written, as the run used it."
    )
    lines = [
        header,
        f"name = {_toml_value(cfg.name)}",
        f"description = {_toml_value(cfg.description)}",
    ]
    for sec, cls in _SECTIONS.items():
        lines += ["", f"[{sec}]"]
        part = getattr(cfg, sec)
        for f in dataclasses.fields(cls):
            value = getattr(part, f.name)
            spec = f.metadata["spec"]
            doc = spec.doc
            if not every_key and (
                (spec.omit_default and value == f.default)
                or (spec.legacy is not None and value == spec.legacy)
            ):
                continue
            if value is None:
                lines.append(f"# {f.name} = (not set)  # {doc}")
            else:
                lines.append(f"{f.name} = {_toml_value(value)}  # {doc}")
    if cfg.optimizer is not None:  # absent for the GA: every earlier record keeps its bytes
        lines += ["", "[optimizer]", f"name = {_toml_value(cfg.optimizer.name)}"]
        docs = {f.name: f.metadata["toml"]["doc"] for f in toml_fields(OPTIMIZER_PARAMS[cfg.optimizer.name])}
        lines += [f"{k} = {_toml_value(v)}  # {docs[k]}" for k, v in cfg.optimizer.settings]
    return "\n".join(lines) + "\n"


def with_overrides(cfg: ExperimentConfig, **overrides: Any) -> ExperimentConfig:
    """A copy of ``cfg`` with some keys replaced, checked like a file. Keys are bare names
    (``generations=10``; every key name is unique across sections) or dotted ones passed as
    ``**{"budget.generations": 10}``. A value of None leaves the key as it is (so CLI flags that
    were not given can be passed straight through). Overriding ``target="fixed"`` also drops the
    evader divisor, which a fixed target does not have; overriding the fitness ``kind`` without
    ``beta_of`` gives the new kind's default beta. A relative map path given here is relative to
    the working directory (made absolute), not to the experiment file."""
    data = to_dict(cfg)
    source = f"{cfg.name} (overrides)"
    given = {k: v for k, v in overrides.items() if v is not None}
    for key, value in given.items():
        dotted = key if key in _FLAT.values() else _FLAT.get(key)
        if dotted is None:
            guess = _suggest(key, list(_FLAT))
            hint = f"did you mean '{guess}'?" if guess else "known: " + ", ".join(_FLAT)
            raise ConfigError(f"{source}: unknown key '{key}' ({hint})")
        if dotted == "world.map" and isinstance(value, str) and map_is_file(value):
            value = str(Path(value).expanduser().absolute())
        if "." in dotted:
            sec, k = dotted.split(".")
            data[sec][k] = value
        else:
            data[dotted] = value
    if data["world"].get("target") == "fixed" and given.keys() & {"target", "world.target"}:
        for key in dependents("target"):  # the evader's keys, unless given with the fixed target
            if not given.keys() & {key, f"world.{key}"}:
                data["world"].pop(key, None)
    if given.keys() & {"kind", "fitness.kind"} and not given.keys() & {"beta_of", "fitness.beta_of"}:
        data["fitness"].pop("beta_of", None)
    return experiment_from_dict(data, source=source, base_dir=cfg.base_dir)
