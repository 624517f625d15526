"""The schema of an experiment: its sections as frozen dataclasses (``WorldConfig`` from
``sitl.settings``' world keys, ``NetworkConfig``, ``FitnessConfig``, ``GAConfig``, ``BudgetConfig``,
``RecordConfig``; ``OptimizerConfig``; ``ExperimentConfig``, the resolved whole), each key a
``key_field`` with its default, doc and limits; the names and bounds the keys take (the memory
bounds and why); the key names by section and flat (``SECTIONS``, ``FLAT_KEYS``); and what a
config gives the world (``map_is_file``, ``resolved_map``, ``world_settings``, ``map_worlds``).

``evolve.config``'s docstring describes the schema as an experiment file writes it.
"""

import dataclasses
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from evolve.config_keys import key_field
from evolve.optimizer_params import OPTIMIZER_PARAMS
from sitl.params import TEAM_SIZE
from sitl.settings import WorldSettings, world_keys

TARGET_MODES = ("fixed", "evader")
FITNESS_KINDS = ("individual", "cooperative", "generalization")  # evolve.fitness.FITNESS keys
BETA_WITHOUT_TAG = ("zero", "team_energy")  # beta of a test without a tag (evolve.fitness)
# Whose energy beta reads (evolve.fitness): the MAV whose tag captured the target (fitness (2) as the
# paper writes it), or the MAV that tagged closest (formula (1)'s beta; (2) as read before).
BETA_OF = ("capturer", "closest_tag")
DEFAULT_BETA_OF = {"individual": "closest_tag", "cooperative": "capturer", "generalization": "closest_tag"}
TAG_TRIGGERS = ("level", "rising")  # autopilot.network.TAG_TRIGGERS (a test checks they agree)
CONTROLLERS = ("feedforward", "elman")  # autopilot.controller.BUILT_IN (a test checks they agree)
ALGORITHMS = ("paper", "variant_c")
VARIANT_C_ELITES = 1  # the paper's experiment C keeps exactly one elite
N_OUTPUTS = 2  # steering and tag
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


# world.maps: the maps a generation's tests spread over. Each map costs the run one evaluator (its
# acceleration grid and target placements), built once; 64 is far more than a study needs.
MAPS_MAX = 64
MAPS_DOC = (
    "maps the tests spread over (names or .geojson paths): test j flies on maps[j mod M]; "
    "empty: world.map alone"
)


def _world_config() -> type:
    """The [world] table: one key per world key that ``sitl.settings.WorldSettings`` gives a
    ``toml`` entry (its kind, doc and limits), in the settings' order, then ``maps`` (evolution's
    own: which world each test flies in; not a world key, since one world has one map)."""
    fields = [
        (f.name, f.type, key_field(f.default, **f.metadata["toml"]))
        for f in world_keys()
        if f.metadata["toml"] is not None
    ]
    fields.append(("maps", tuple, key_field((), tuple, MAPS_DOC, omit_default=True)))
    cls = dataclasses.make_dataclass("WorldConfig", fields, frozen=True)
    cls.__module__ = __name__
    cls.__doc__ = "The [world] table of an experiment file (the keys of ``sitl.settings.WorldSettings``)."
    return cls


WorldConfig = _world_config()


@dataclass(frozen=True)
class NetworkConfig:
    hidden: int = key_field(
        15,
        int,
        "hidden neurons; inputs (7, or 9 if cooperative) are derived",
        lo=1,
        hi=HIDDEN_MAX,
        hi_why="the population's genomes must fit in memory",
    )
    tag_trigger: str = key_field(
        "level",
        str,
        "the tag fires: level (whenever its output is high) or rising (only when it turns high)",
        choices=TAG_TRIGGERS,
        omit_default=True,
    )
    controller: str = key_field(
        "feedforward",
        str,
        "the controller: feedforward (the paper's network), elman (recurrent: the hidden layer also "
        "sees its values of the last step), or module:Class of your own (autopilot.controller)",
        omit_default=True,
    )


@dataclass(frozen=True)
class FitnessConfig:
    kind: str = key_field(
        "individual",
        str,
        "formula (1) individual, (2) cooperative, (3) generalization, or module:function of your "
        "own (evolve.fitness.register_fitness)",
    )
    # Not given (None): the kind's default (DEFAULT_BETA_OF), set on construction.
    beta_of: str | None = key_field(
        None,
        str,
        "whose energy beta reads: capturer (the MAV whose tag captured the target; a test without a "
        "capture adds 0) or closest_tag (the MAV that tagged closest); default capturer for "
        "cooperative, else closest_tag",
        choices=BETA_OF,
        legacy="closest_tag",
    )
    beta_without_tag: str = key_field(
        "zero",
        str,
        "beta of a test in which no MAV tagged: zero, or team_energy (the team's mean energy left)",
        choices=BETA_WITHOUT_TAG,
        omit_default=True,
    )
    beta_approached_only: bool = key_field(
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
    algorithm: str = key_field(
        "paper", str, "paper (truncation + copies) or variant_c (roulette + crossover)", choices=ALGORITHMS
    )
    population: int = key_field(
        100,
        int,
        "teams (genomes) per generation",
        lo=2,
        hi=POPULATION_MAX,
        hi_why="a generation's episodes and genomes must fit in memory",
    )
    parents: int = key_field(20, int, "paper: best teams that reproduce", lo=1)
    copies: int = key_field(5, int, "paper: copies per parent (parents * copies = population)", lo=1)
    mutation_rate: float = key_field(
        0.25, float, "paper: probability that a gene of a copy mutates", lo=0.0, hi=1.0
    )
    mutation_range: float = key_field(
        0.5,
        float,
        "mutation adds uniform [-range, +range]",
        lo=0.0,
        hi=MUTATION_RANGE_MAX,
        hi_why="genes must stay finite",
    )
    sigma_scaling: bool = key_field(False, bool, "variant_c: sigma-scale the roulette's expected values")
    pairs: int = key_field(94, int, "variant_c: roulette parent pairs, one child each", lo=0)
    immigrants: int = key_field(5, int, "variant_c: new random individuals per generation", lo=0)
    mutated_neurons: int = key_field(3, int, "variant_c: non-input neurons mutated per child", lo=0)


@dataclass(frozen=True)
class BudgetConfig:
    generations: int = key_field(
        2500,
        int,
        "generations per run",
        lo=1,
        hi=GENERATIONS_MAX,
        hi_why="history.csv is read whole on resume, replay and report",
    )
    tests: int = key_field(
        4,
        int,
        "episodes per team per generation (half inside the enclosure)",
        lo=1,
        hi=TESTS_MAX,
        hi_why="a generation's episodes must fit in memory",
    )
    runs: int = key_field(
        10,
        int,
        "independent runs (replications) of the experiment",
        lo=1,
        hi=RUNS_MAX,
        hi_why="a report holds every run's history",
    )


@dataclass(frozen=True)
class RecordConfig:
    checkpoint_every: int = key_field(25, int, "generations between checkpoints (0: only at the end)", lo=0)
    flights_every: int = key_field(
        250, int, "generations between recorded best-team flights (0: only at the end)", lo=0
    )


SECTIONS: dict[str, type] = {
    "world": WorldConfig,
    "network": NetworkConfig,
    "fitness": FitnessConfig,
    "ga": GAConfig,
    "budget": BudgetConfig,
    "record": RecordConfig,
}
TOP_KEYS = ("name", "description")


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


def map_values(cfg: ExperimentConfig) -> tuple[str, ...]:
    """The maps of the run as written: ``world.maps``, or ``(world.map,)`` when it is empty."""
    return cfg.world.maps or (cfg.world.map,)


def _resolve(cfg: ExperimentConfig, value: str) -> str:
    if not map_is_file(value):
        return value
    path = Path(value).expanduser()
    if not path.is_absolute() and cfg.base_dir is not None:
        path = Path(cfg.base_dir) / path
    return str(path)


def resolved_map(cfg: ExperimentConfig) -> str:
    """``world.map`` as the world loads it (``world.maps[0]`` when maps are given): a packaged
    name as is, a file path made absolute against ``cfg.base_dir`` (the experiment file's folder)
    when it is relative."""
    return _resolve(cfg, map_values(cfg)[0])


def world_settings(cfg: ExperimentConfig) -> WorldSettings:
    """The experiment's world keys as the one settings value every consumer takes: the [world]
    section key for key (same names, the map path resolved by ``resolved_map``; the first of
    ``world.maps`` when it is given), and the network's tag trigger."""
    keys = {f.name: getattr(cfg.world, f.name) for f in dataclasses.fields(WorldConfig) if f.name != "maps"}
    keys["map"] = resolved_map(cfg)
    return WorldSettings(**keys, tag_trigger=cfg.network.tag_trigger)


def map_worlds(cfg: ExperimentConfig) -> tuple[WorldSettings, ...]:
    """The settings of each map of the run (``map_values``, in order), the other keys alike."""
    first = world_settings(cfg)
    return tuple(first.replace(map=_resolve(cfg, v)) for v in map_values(cfg))


def section_keys(section: str) -> tuple[str, ...]:
    """The key names of a section, in its dataclass's order."""
    return tuple(f.name for f in dataclasses.fields(SECTIONS[section]))


# Flat override names ("generations") -> dotted ("budget.generations"); every key name is unique.
FLAT_KEYS: dict[str, str] = {k: k for k in TOP_KEYS}
for _sec in SECTIONS:
    for _k in section_keys(_sec):
        assert _k not in FLAT_KEYS, f"config key {_k!r} appears in two sections"
        FLAT_KEYS[_k] = f"{_sec}.{_k}"
