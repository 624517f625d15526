"""Experiment configs: the schema, loading and checking of experiment TOML files, and writing back.

An experiment is a small TOML file (docs/file-formats.md, "Experiment files"); the paper's experiments
ship as ``evolve/experiments/NAME.toml`` and a user may copy and edit one, or pass any path.
Schema (every key has the default shown, except ``world.evader_speed_divisor``)::

    name = "A1"                      # defaults to the file's stem; letters, digits, . _ -
    description = "..."
    [world]   map = "downtown"  target = "fixed" | "evader"  evader_speed_divisor (evader only, > 1)
              cooperative = false  sonar_beam_deg = 0.0 (0 = rays; up to 90)
              evader_clearance_m = 0.0 (evader only; up to 10)
              maps = [] (2 to 64 maps the tests spread over, test j on maps[j mod M]; with it
              world.map stays out; docs/maps.md, "Evolving on several maps")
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

Upper bounds: the keys that size a run's memory have one (``KeySpec.hi`` with its reason in
``KeySpec.hi_why``; see "Memory bounds" below): ga.population <= 10,000, budget.tests <= 1,000,
network.hidden <= 1,000, budget.generations <= 100,000, budget.runs <= 1,000, at most 1,000
recorded flights per run (generations / record.flights_every), ga.mutation_range <= 1,000. Each
is at least 20 times the paper's value (population 100, tests 12, hidden 18, generations 5,000,
21 flights); a value above one is refused, naming the file and the key, before anything is
allocated.

Run records and experiment files: ``to_toml`` writes a run's resolved config (a *record*, first
line ``RECORD_HEADER``) with every key except those added after runs existed, which it writes only
off the value an absent key had before the key existed (``KeySpec.legacy``, or the default where the
key's default never changed). A record therefore reads back as the run used it, whatever a key's
default is today: ``fitness.beta_of``, absent from every record written before the key existed,
reads as "closest_tag" in a record and as the kind's default in an experiment file.

Map paths: ``world.map`` is a packaged map's bare name or a .geojson path. A relative path is
relative to the folder of the file it is written in (``ExperimentConfig.base_dir``: the
experiment file's, or the run directory's for its config.toml), one given to ``with_overrides``
(``--set world.map=...``) to the working directory; ``resolved_map`` gives the path the world
loads. The value is kept as written, so ``to_toml`` does not depend on where the file is. The
entries of ``world.maps`` are resolved the same way (``map_worlds``: one world per map).

Anything wrong is a ``ConfigError`` naming the file and the dotted key: an unknown key (with the
closest known one, by difflib), a wrong type, a value out of range, a missing required key.

The parts, one job each (this module keeps exporting their names): ``evolve.config_keys`` (a
key's spec, the check of one value, ``ConfigError``), ``evolve.config_schema`` (the sections, the
bounds, what a config gives the world), ``evolve.config_checks`` (the checks across keys),
``evolve.config_toml`` (TOML in and out, overrides), ``evolve.shipped_experiments`` (the shipped
experiments, ``load_experiment``).
"""

from evolve.config_checks import recorded_flights
from evolve.config_keys import ConfigError
from evolve.config_schema import (
    ALGORITHMS,
    BETA_OF,
    BETA_WITHOUT_TAG,
    CONTROLLERS,
    DEFAULT_BETA_OF,
    FITNESS_KINDS,
    FLIGHTS_MAX,
    GENERATIONS_MAX,
    HIDDEN_MAX,
    MAPS_MAX,
    MAV_EPISODES_MAX,
    MUTATION_RANGE_MAX,
    N_OUTPUTS,
    POPULATION_MAX,
    RUNS_MAX,
    TAG_TRIGGERS,
    TARGET_MODES,
    TESTS_MAX,
    VARIANT_C_ELITES,
    BudgetConfig,
    ExperimentConfig,
    FitnessConfig,
    GAConfig,
    NetworkConfig,
    OptimizerConfig,
    RecordConfig,
    WorldConfig,
    map_is_file,
    map_values,
    map_worlds,
    resolved_map,
    world_settings,
)
from evolve.config_toml import (
    RECORD_HEADER,
    experiment_from_dict,
    loads_experiment,
    to_dict,
    to_toml,
    with_overrides,
)
from evolve.shipped_experiments import (
    BEYOND_DIR,
    OPTIMIZERS_DIR,
    VARIANTS_DIR,
    experiment_paths,
    list_beyond_experiments,
    list_experiments,
    list_optimizer_experiments,
    list_variants,
    load_experiment,
)

__all__ = [
    "ALGORITHMS",
    "BETA_OF",
    "BEYOND_DIR",
    "BETA_WITHOUT_TAG",
    "CONTROLLERS",
    "DEFAULT_BETA_OF",
    "FITNESS_KINDS",
    "FLIGHTS_MAX",
    "GENERATIONS_MAX",
    "HIDDEN_MAX",
    "MAPS_MAX",
    "MAV_EPISODES_MAX",
    "MUTATION_RANGE_MAX",
    "N_OUTPUTS",
    "OPTIMIZERS_DIR",
    "POPULATION_MAX",
    "RECORD_HEADER",
    "RUNS_MAX",
    "TAG_TRIGGERS",
    "TARGET_MODES",
    "TESTS_MAX",
    "VARIANTS_DIR",
    "VARIANT_C_ELITES",
    "BudgetConfig",
    "ConfigError",
    "ExperimentConfig",
    "FitnessConfig",
    "GAConfig",
    "NetworkConfig",
    "OptimizerConfig",
    "RecordConfig",
    "WorldConfig",
    "experiment_from_dict",
    "experiment_paths",
    "list_beyond_experiments",
    "list_experiments",
    "list_optimizer_experiments",
    "list_variants",
    "load_experiment",
    "loads_experiment",
    "map_is_file",
    "map_values",
    "map_worlds",
    "recorded_flights",
    "resolved_map",
    "to_dict",
    "to_toml",
    "with_overrides",
    "world_settings",
]
