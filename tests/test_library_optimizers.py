"""Every optimizer through one ask/tell contract, and the library adapters' own promises.

Parametrized over the paper's GAs and every optimizer of ``evolve.library_optimizers``: shapes,
purity, determinism from the run seed, save/load mid-run bit-identical (np.savez, a fresh
optimizer object), NaN = worst and counted, +inf refused, numpy's global RNG neither used nor
touched. Then: two runs interleaved in one process are each unchanged, a state written by
another library version is refused in one line, and the ``[optimizer]`` table is checked like
every other key. Fitness is higher-is-better. The pyribs optimizers (extra ``qd``) are skipped
where pyribs is not installed; CI installs it (scripts/setup.sh).
"""

from __future__ import annotations

import importlib.util

import numpy as np
import pytest

from evolve.config import ConfigError, load_experiment, loads_experiment, to_toml, with_overrides
from evolve.descriptors import team_descriptors
from evolve.ga_operators import neuron_slices_for
from evolve.library_optimizers import LIBRARY_OPTIMIZERS, make_library_optimizer
from evolve.opt_state import OptimizerStateError, OptState, state_from_dict, state_to_dict
from evolve.optimizer_params import OPTIMIZER_EXTRAS, OPTIMIZER_PARAMS
from evolve.optimizers import OPTIMIZERS, Optimizer

SLICES = neuron_slices_for(3, 4)  # a 3-4-2 net: 4 neurons of 4 genes, 2 of 5
G = 26
POP = 8
GA = {
    "paper_ga": {"pop_size": POP, "n_parents": 2, "copies": 4},
    "variant_c": {"pop_size": POP, "n_pairs": 2},
}
ALL = [*OPTIMIZERS, *LIBRARY_OPTIMIZERS]


def make(name: str, run_seed: int = 7) -> Optimizer:
    """Any optimizer by name, on the 26-gene net, 8 genomes per generation."""
    if OPTIMIZER_EXTRAS.get(name) == "qd":
        pytest.importorskip("ribs")
    if name in GA:
        cls = OPTIMIZERS[name]
        return cls(cls.params_class(**GA[name]), G, SLICES, run_seed)
    return make_library_optimizer(name, {}, POP, G, SLICES, run_seed)


def descriptors_for(genomes: np.ndarray) -> np.ndarray:
    """Stand-in behaviour descriptors in [0, 1]: a pure function of the genome."""
    return 0.5 + 0.5 * np.tanh(genomes[:, :2])


def step(opt: Optimizer, state: OptState, weights: np.ndarray) -> tuple[OptState, np.ndarray]:
    """One generation with fitness = a fixed linear score of the genome."""
    g = opt.ask(state)
    return opt.tell(state, g @ weights, descriptors_for(g)), g


def run(opt: Optimizer, state: OptState, n: int, seed: int = 3) -> tuple[OptState, list[np.ndarray]]:
    weights = np.random.default_rng(seed).normal(size=opt.genome_length)
    pops = []
    for _ in range(n):
        state, g = step(opt, state, weights)
        pops.append(g)
    return state, pops


def assert_states_identical(a: OptState, b: OptState) -> None:
    da, db = state_to_dict(a), state_to_dict(b)
    assert da.keys() == db.keys()
    for k in da:
        assert da[k].dtype == db[k].dtype and da[k].shape == db[k].shape, k
        assert da[k].tobytes() == db[k].tobytes(), k


def test_every_optimizer_is_covered():
    """The contract below runs every optimizer an experiment can select."""
    assert set(LIBRARY_OPTIMIZERS) == set(OPTIMIZER_PARAMS)
    assert set(ALL) == {"paper_ga", "variant_c", "cma_es", "sep_cma_es", "openai_es", "cma_me"}


@pytest.mark.parametrize("name", ALL)
def test_ask_tell_contract(name):
    """ask gives (pop, G) float64 copies and is pure; tell advances one generation, leaves its
    input alone, keeps the best; a wrong fitness shape and +inf are refused."""
    opt = make(name)
    state = opt.init()
    g0 = opt.ask(state)
    assert g0.shape == (POP, G) and g0.dtype == np.float64 and np.all(np.isfinite(g0))
    g0[:] = 0.0
    assert opt.ask(state).tobytes() != g0.tobytes()
    before = state_to_dict(state)
    fitness = np.random.default_rng(1).normal(size=POP)
    new = opt.tell(state, fitness, descriptors_for(opt.ask(state)))
    assert_states_identical(state, state_from_dict(before))
    assert new.generation == 1 and opt.ask(new).shape == (POP, G)
    assert new.best_fitness == fitness.max()
    assert new.best_genome.tobytes() == opt.ask(state)[np.argmax(fitness)].tobytes()
    assert (new.library == "") == (name in GA)
    with pytest.raises(ValueError, match="fitness must have shape"):
        opt.tell(new, np.zeros(POP - 1), descriptors_for(opt.ask(new)))
    with pytest.raises(ValueError, match=r"\+inf"):
        opt.tell(new, np.full(POP, np.inf), descriptors_for(opt.ask(new)))


@pytest.mark.parametrize("name", ALL)
def test_same_seed_same_populations_and_numpy_global_rng_untouched(name):
    """Same run seed -> bit-identical populations over 6 generations, whatever numpy's global RNG
    holds, and the global RNG is left as it was; another run seed -> other populations."""
    np.random.seed(123)
    _, a = run(make(name, 11), make(name, 11).init(), 6)
    assert np.random.randint(1 << 30) == np.random.RandomState(123).randint(1 << 30)
    np.random.seed(456)
    _, b = run(make(name, 11), make(name, 11).init(), 6)
    _, c = run(make(name, 12), make(name, 12).init(), 6)
    for x, y, z in zip(a, b, c):
        assert x.tobytes() == y.tobytes()
        assert x.tobytes() != z.tobytes()


@pytest.mark.parametrize("name", ALL)
def test_save_load_mid_run_is_bit_identical(name, tmp_path):
    """A state saved with np.savez after 3 generations and loaded into a fresh optimizer object
    continues bit for bit: the same populations and the same final state, library state included."""
    opt = make(name)
    mid, _ = run(opt, opt.init(), 3)
    np.savez(tmp_path / "ckpt.npz", **state_to_dict(mid))
    with np.load(tmp_path / "ckpt.npz", allow_pickle=False) as f:
        loaded = state_from_dict(f)
    assert_states_identical(mid, loaded)
    straight, pops_a = run(opt, mid, 4)
    resumed, pops_b = run(make(name), loaded, 4)
    for x, y in zip(pops_a, pops_b):
        assert x.tobytes() == y.tobytes()
    assert_states_identical(straight, resumed)


@pytest.mark.parametrize("name", ALL)
def test_nan_fitness_is_worst_and_counted(name):
    """NaN fitness ranks below every finite one and is counted; a generation of NaN only is told too."""
    opt = make(name)
    state = opt.init()
    f = np.arange(POP, dtype=np.float64)
    f[-1] = np.nan  # would be the best
    new = opt.tell(state, f, descriptors_for(opt.ask(state)))
    assert new.nan_count == 1 and new.best_fitness == POP - 2
    assert new.best_genome.tobytes() == opt.ask(state)[POP - 2].tobytes()
    after = opt.tell(new, np.full(POP, np.nan), descriptors_for(opt.ask(new)))
    assert after.nan_count == 1 + POP and np.all(np.isfinite(opt.ask(after)))


def test_two_runs_interleaved_in_one_process_are_each_unchanged():
    """Runs share no generator: two CMA-ES runs and an OpenAI-ES run advanced alternately, one
    generation each in turn, give the populations each gives alone."""
    names = [("cma_es", 1), ("cma_es", 2), ("sep_cma_es", 1)]
    if importlib.util.find_spec("ribs") is not None:
        names.append(("openai_es", 1))
    alone = {key: run(make(*key), make(*key).init(), 5)[1] for key in names}
    opts = {key: make(*key) for key in names}
    states = {key: opts[key].init() for key in names}
    weights = np.random.default_rng(3).normal(size=G)
    together: dict = {key: [] for key in names}
    for _ in range(5):
        for key in names:
            states[key], g = step(opts[key], states[key], weights)
            together[key].append(g)
    for key in names:
        assert [p.tobytes() for p in together[key]] == [p.tobytes() for p in alone[key]], key


def test_a_state_from_another_library_version_is_refused_in_one_line():
    """A checkpointed state pickled by another version (or by the GA) is refused, naming both."""
    opt = make("cma_es")
    state = opt.init()
    other = OptState(**{**state.__dict__, "library": "cma 0.0.1"})
    with pytest.raises(OptimizerStateError, match=r"written by 'cma 0\.0\.1'; this optimizer is 'cma \d"):
        opt.ask(other)
    ga = make("paper_ga")
    with pytest.raises(OptimizerStateError, match="this project's own GA"):
        ga.tell(ga.init().__class__(**{**ga.init().__dict__, "library": opt.library}), np.zeros(POP))
    assert OptimizerStateError.user_facing


def test_a_missing_library_is_refused_in_one_line(monkeypatch):
    """Without pyribs installed, openai_es is refused naming the extra that brings it."""
    import evolve.library_optimizers as lo

    real = lo.importlib.util.find_spec
    monkeypatch.setattr(lo.importlib.util, "find_spec", lambda m: None if m == "ribs" else real(m))
    with pytest.raises(
        lo.LibraryMissingError, match=r"'openai_es' needs the library ribs: pip install -e \"\.\[qd\]\""
    ):
        make_library_optimizer("openai_es", {}, POP, G, SLICES, 0)
    assert lo.LibraryMissingError.user_facing


def test_ga_states_keep_their_checkpoint_keys():
    """A GA's state writes exactly the keys it wrote before library optimizers existed."""
    keys = set(state_to_dict(make("paper_ga").init()))
    assert keys == {"population", "fitness", "best_genome", "generation", "best_fitness", "nan_count"}


def test_descriptors_are_fractions_of_the_diagonal():
    """final_distance and team_spread of a 2-test team: means over MAVs, pairs and tests / diagonal."""
    from evolve.stats import EpisodeStats

    e, n = 4, 3
    pos = np.zeros((e, n, 2))
    pos[:, 1, 0] = 30.0  # MAV 1 is 30 m east of MAVs 0 and 2: pair gaps 30, 0, 30
    stats = EpisodeStats(
        end_reason=np.zeros((e, n)),
        end_step=np.zeros((e, n)),
        end_pos_m=pos,
        energy_left=np.zeros((e, n)),
        tag_distance_m=np.full((e, n), np.nan),
        start_distance_m=np.zeros((e, n)),
        end_distance_m=np.array([[10.0, 20.0, 30.0]] * e),
        target_state=np.zeros(e),
        target_pos_m=np.zeros((e, 2)),
        steps=np.zeros(e),
        diagonal_m=100.0,
    )
    d = team_descriptors(stats, 2)
    assert d.shape == (2, 2)
    np.testing.assert_allclose(d, [[0.2, 0.2], [0.2, 0.2]])


# ----------------------------------------------------------------------------------------------
# The [optimizer] table
# ----------------------------------------------------------------------------------------------
def _with_table(text: str) -> str:
    return to_toml(load_experiment("prelim-plain-cma-es")).split("[optimizer]")[0] + text


def test_optimizer_table_round_trips_and_a_paper_experiment_has_none():
    """Every shipped optimizer file reads back from its record; a paper experiment has no
    [optimizer] and its record is what it was before the key existed."""
    from evolve.config import list_optimizer_experiments

    names = [n for n, _ in list_optimizer_experiments()]
    assert {load_experiment(n).optimizer.name for n in names} == set(OPTIMIZER_PARAMS)
    for n in names:
        cfg = load_experiment(n)
        assert loads_experiment(to_toml(cfg), source="x") == cfg
        assert with_overrides(cfg, generations=3).optimizer == cfg.optimizer
    paper = load_experiment("prelim-plain")
    assert paper.optimizer is None and "[optimizer]" not in to_toml(paper)


@pytest.mark.parametrize(
    "table, message",
    [
        (
            '[optimizer]\nname = "cma_es"\nsigma = 0.5\n',
            r"unknown key 'optimizer.sigma' \(did you mean 'sigma0'\?\)",
        ),
        ('[optimizer]\nname = "cma-es"\n', r"'optimizer.name' must be one of .* \(did you mean 'cma_es'\?\)"),
        ("[optimizer]\nsigma0 = 0.5\n", r"'optimizer.name' is required"),
        ('[optimizer]\nname = "cma_es"\nsigma0 = -1\n', r"'optimizer.sigma0' must be > 0"),
        (
            '[optimizer]\nname = "openai_es"\nlearning_rate = "fast"\n',
            r"'optimizer.learning_rate' must be a number",
        ),
    ],
)
def test_optimizer_table_refuses_bad_keys_by_name(table, message):
    with pytest.raises(ConfigError, match=message):
        loads_experiment(_with_table(table), source="exp.toml")


def test_optimizer_refuses_ga_keys_it_does_not_read_and_a_bad_population():
    cfg = load_experiment("prelim-plain-cma-es")
    with pytest.raises(ConfigError, match=r"'ga.mutation_rate' is read only by the GA"):
        with_overrides(cfg, mutation_rate=0.1)
    with pytest.raises(ConfigError, match=r"\[optimizer\] 'openai_es' with ga.population = 21: .*even"):
        with_overrides(load_experiment("prelim-plain-openai-es"), population=21)
