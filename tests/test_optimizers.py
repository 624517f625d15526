"""Tests of evolve/optimizers.py: operators, PaperGA, VariantC and the shared ask/tell contract.

Fitness is higher-is-better. Statistical tests use fixed seeds, so they are deterministic; their
bounds are set several standard deviations wide so that they test the rule, not the seed.
"""

from __future__ import annotations

import numpy as np
import pytest

from evolve.ga_operators import (
    neuron_crossover,
    neuron_mutation,
    neuron_slices_for,
    rank_order,
    roulette_expected_values,
    roulette_select,
    validate_neuron_slices,
)
from evolve.opt_state import OptState, state_from_dict, state_to_dict
from evolve.optimizers import (
    OPTIMIZERS,
    Optimizer,
    PaperGA,
    PaperGAParams,
    VariantC,
    VariantCParams,
)

SLICES_COOP = neuron_slices_for(9, 18)  # 9-18-2: 218 genes
G_COOP = 218


def make(
    name: str | tuple[str, dict],
    run_seed: int = 7,
    genome_length: int = G_COOP,
    slices: np.ndarray = SLICES_COOP,
    **kw,
) -> Optimizer:
    """An optimizer by OPTIMIZERS key, or by (key, params overrides) as in CONFIGS."""
    if isinstance(name, tuple):
        name, overrides = name
        kw = {**overrides, **kw}
    cls = OPTIMIZERS[name]
    return cls(cls.params_class(**kw), genome_length, slices, run_seed)


def assert_states_identical(a: OptState, b: OptState) -> None:
    da, db = state_to_dict(a), state_to_dict(b)
    assert da.keys() == db.keys()
    for k in da:
        assert da[k].dtype == db[k].dtype and da[k].shape == db[k].shape, k
        assert da[k].tobytes() == db[k].tobytes(), k


def chi_square(counts: np.ndarray, probs: np.ndarray) -> float:
    expected = counts.sum() * probs
    keep = probs > 0
    return float((((counts - expected) ** 2)[keep] / expected[keep]).sum())


# Chi-square critical values at p = 0.001, by degrees of freedom.
CHI2_999 = {1: 10.83, 2: 13.82, 3: 16.27, 4: 18.47, 9: 27.88}


# ----------------------------------------------------------------------------------------------
# Layout
# ----------------------------------------------------------------------------------------------
def test_neuron_slices_layout():
    """7-15-2 is 15 slices of 8 then 2 of 16 (152 genes); 9-18-2 is 18 of 10 then 2 of 19 (218)."""
    s = neuron_slices_for(7, 15)
    assert s.dtype == np.int64 and s.shape == (17, 2)
    lengths = s[:, 1] - s[:, 0]
    assert list(lengths) == [8] * 15 + [16] * 2 and s[-1, 1] == 152
    assert SLICES_COOP[-1, 1] == 218 and list(SLICES_COOP[:, 1] - SLICES_COOP[:, 0]) == [10] * 18 + [19] * 2
    validate_neuron_slices(s, 152)


@pytest.mark.parametrize(
    "bad",
    [np.array([[0, 4], [5, 10]]), np.array([[0, 4], [4, 9]]), np.array([[1, 10]]), np.array([[0.0, 10.0]])],
)
def test_neuron_slices_rejected(bad):
    """neuron_slices that do not tile the genome contiguously (or are not integers) are refused."""
    with pytest.raises(ValueError, match="neuron_slices"):
        validate_neuron_slices(bad, 10)


# ----------------------------------------------------------------------------------------------
# Parameters
# ----------------------------------------------------------------------------------------------
def test_paper_ga_params_must_be_consistent():
    """PaperGA refuses n_parents * copies != pop_size, saying which numbers disagree."""
    with pytest.raises(ValueError, match=r"n_parents \* copies must equal pop_size: 20 \* 4 = 80 != 100"):
        PaperGAParams(copies=4)
    with pytest.raises(ValueError, match="p_mutation"):
        PaperGAParams(p_mutation=1.5)
    PaperGAParams(pop_size=50, n_parents=10, copies=5)


def test_variant_c_params_must_be_consistent():
    """VariantC refuses n_elite + n_pairs + n_immigrants != pop_size, and more mutated neurons than exist."""
    with pytest.raises(ValueError, match=r"1 \+ 93 \+ 5 = 99 != 100"):
        VariantCParams(n_pairs=93)
    with pytest.raises(ValueError, match="n_mutated_neurons"):
        VariantC(VariantCParams(n_mutated_neurons=5), 14, neuron_slices_for(3, 2, 2), 0)


def test_wrong_params_class_and_seed_refused():
    """An optimizer refuses another algorithm's params and a negative run_seed."""
    with pytest.raises(TypeError, match="PaperGAParams"):
        PaperGA(VariantCParams(), G_COOP, SLICES_COOP, 0)
    with pytest.raises(ValueError, match="run_seed"):
        PaperGA(PaperGAParams(), G_COOP, SLICES_COOP, -1)


# ----------------------------------------------------------------------------------------------
# Shared ask/tell contract, parametrized over every optimizer
# ----------------------------------------------------------------------------------------------
# Every optimizer, and VariantC also with sigma scaling: (OPTIMIZERS key, params overrides).
CONFIGS = [("paper_ga", {}), ("variant_c", {}), ("variant_c", {"sigma_scaling": True})]


def test_configs_cover_every_optimizer():
    """The parametrized contract tests below run every registered optimizer."""
    assert {n for n, _ in CONFIGS} == set(OPTIMIZERS)


@pytest.fixture(params=CONFIGS, ids=lambda c: c[0] + ("_sigma" if c[1] else ""))
def config(request) -> tuple[str, dict]:
    """One entry of CONFIGS, as `make` takes it."""
    return request.param


def test_ask_tell_contract(config):
    """ask gives (pop, G) float64 copies and is pure; tell advances generation by one and leaves its input alone."""
    opt = make(config)
    state = opt.init()
    assert state.generation == 0 and state.nan_count == 0 and state.best_fitness == -np.inf
    g0 = opt.ask(state)
    assert g0.shape == (100, G_COOP) and g0.dtype == np.float64
    assert np.all(np.abs(g0) <= 1.0)
    assert opt.ask(state).tobytes() == g0.tobytes()
    g0[:] = 0.0  # the caller scribbling on ask's result must not reach the state
    assert opt.ask(state).tobytes() != g0.tobytes()
    before = state_to_dict(state)
    fitness = np.random.default_rng(1).normal(size=100)
    new = opt.tell(state, fitness)
    assert_states_identical(state, state_from_dict(before))
    assert new.generation == 1 and new.fitness.shape == (100,) and new.fitness.dtype == np.float64
    assert opt.ask(new).shape == (100, G_COOP) and opt.ask(new).dtype == np.float64
    assert new.best_fitness == fitness.max()
    assert new.best_genome.tobytes() == opt.ask(state)[np.argmax(fitness)].tobytes()
    with pytest.raises(ValueError, match="fitness must have shape"):
        opt.tell(new, np.zeros(99))
    with pytest.raises(ValueError, match=r"\+inf"):
        opt.tell(new, np.full(100, np.inf))


def run(opt: Optimizer, state: OptState, n: int, seed: int = 3) -> tuple[OptState, list[np.ndarray]]:
    """n generations of ask/tell with fitness = a fixed random linear score of the genome."""
    weights = np.random.default_rng(seed).normal(size=opt.genome_length)
    pops = []
    for _ in range(n):
        g = opt.ask(state)
        pops.append(g)
        state = opt.tell(state, g @ weights)
    return state, pops


def test_same_seed_same_populations(config):
    """Same run_seed -> bit-identical populations over 5 generations; another seed -> different ones."""
    _, a = run(make(config, run_seed=11), make(config, run_seed=11).init(), 5)
    _, b = run(make(config, run_seed=11), make(config, run_seed=11).init(), 5)
    _, c = run(make(config, run_seed=12), make(config, run_seed=12).init(), 5)
    for x, y, z in zip(a, b, c):
        assert x.tobytes() == y.tobytes()
        assert x.tobytes() != z.tobytes()


def test_checkpoint_resume_bit_identical(config, tmp_path):
    """State saved with np.savez mid-run and loaded resumes bit-identically (no RNG state is needed)."""
    opt = make(config)
    mid, _ = run(opt, opt.init(), 3)
    np.savez(tmp_path / "ckpt.npz", **state_to_dict(mid))
    with np.load(tmp_path / "ckpt.npz") as f:
        loaded = state_from_dict(f)
    assert_states_identical(mid, loaded)
    straight, pops_a = run(opt, mid, 4)
    resumed, pops_b = run(make(config), loaded, 4)  # a fresh optimizer object, as after a restart
    for x, y in zip(pops_a, pops_b):
        assert x.tobytes() == y.tobytes()
    assert_states_identical(straight, resumed)


def test_state_from_dict_rejects_bad_keys():
    """state_from_dict names missing and unknown keys instead of guessing."""
    d = state_to_dict(make("paper_ga").init())
    d["extra"] = np.zeros(1)
    del d["nan_count"]
    with pytest.raises(ValueError, match=r"missing keys \['nan_count'\], unknown keys \['extra'\]"):
        state_from_dict(d)


def test_nan_fitness_is_worst_and_counted(config):
    """NaN fitness ranks as -inf (never the elite, never best-so-far) and is counted in nan_count."""
    opt = make(config)
    state = opt.init()
    fitness = np.random.default_rng(5).normal(size=100)
    fitness[[0, 17, 42]] = np.nan
    new = opt.tell(state, fitness)
    assert new.nan_count == 3
    assert np.all(new.fitness[[0, 17, 42]] == -np.inf)
    assert new.best_fitness == np.nanmax(fitness)
    assert rank_order(new.fitness)[-3:].tolist() == [0, 17, 42]
    new2 = opt.tell(new, np.full(100, np.nan))
    assert new2.nan_count == 103
    assert new2.best_fitness == new.best_fitness  # all-NaN does not replace the best so far
    assert new2.best_genome.tobytes() == new.best_genome.tobytes()
    assert np.all(np.isfinite(opt.ask(new2)))


def test_best_so_far_monotone(config):
    """best_fitness never decreases under noisy fitness, and best_genome is the genome that scored it."""
    opt = make(config)
    rng = np.random.default_rng(9)
    state = opt.init()
    bests = []
    for _ in range(10):
        g = opt.ask(state)
        fitness = -np.sum((g - 0.3) ** 2, axis=1) + rng.normal(scale=3.0, size=100)
        state = opt.tell(state, fitness)
        if state.best_fitness in fitness:
            assert state.best_genome.tobytes() == g[int(np.argmax(fitness))].tobytes()
        bests.append(state.best_fitness)
    assert all(b2 >= b1 for b1, b2 in zip(bests, bests[1:]))


def test_elitism_keeps_best_bit_identical(config):
    """Elitism: row 0 of the next population is the best genome of this one, bit for bit, every generation."""
    opt = make(config)
    state = opt.init()
    rng = np.random.default_rng(2)
    for _ in range(5):
        g = opt.ask(state)
        fitness = rng.normal(size=100)
        state = opt.tell(state, fitness)
        assert opt.ask(state)[0].tobytes() == g[int(np.argmax(fitness))].tobytes()


def test_sanity_optimisation(config):
    """Maximizing -||x - 0.3||^2 over 20 genes (20 one-gene neurons): within 50 generations the best
    squared error falls below 40% of generation 0's best and the median below 60% of its median."""
    slices = np.stack([np.arange(20), np.arange(1, 21)], axis=1)
    opt = make(config, run_seed=1, genome_length=20, slices=slices)
    state = opt.init()
    history = []
    for _ in range(50):
        g = opt.ask(state)
        fitness = -np.sum((g - 0.3) ** 2, axis=1)
        state = opt.tell(state, fitness)
        history.append((fitness.max(), np.median(fitness)))
    (best0, median0), (best, median) = history[0], history[-1]
    assert best > 0.4 * best0 and median > 0.6 * median0


# ----------------------------------------------------------------------------------------------
# PaperGA
# ----------------------------------------------------------------------------------------------
def test_paper_ga_children_from_top20_five_each():
    """Without mutation, the next population is the top 20 (best first, ties by index), 5 copies each in a row."""
    opt = make("paper_ga", p_mutation=0.0)
    state = opt.init()
    g = opt.ask(state)
    fitness = np.random.default_rng(4).permutation(100).astype(float)
    top = np.argsort(-fitness)[:20]
    children = opt.ask(opt.tell(state, fitness))
    assert children.tobytes() == np.repeat(g[top], 5, axis=0).tobytes()
    # Ties: equal fitness keeps index order, so the parents are rows 0..19.
    children = opt.ask(opt.tell(state, np.zeros(100)))
    assert children.tobytes() == np.repeat(g[:20], 5, axis=0).tobytes()


def test_paper_ga_mutated_children_trace_to_top20():
    """With mutation, each block of 5 children shares most genes with exactly its own top-20 parent."""
    opt = make("paper_ga")
    state = opt.init()
    g = opt.ask(state)
    fitness = np.random.default_rng(8).normal(size=100)
    top = np.argsort(-fitness, kind="stable")[:20]
    children = opt.ask(opt.tell(state, fitness))
    same = (children[:, None, :] == g[None, :, :]).sum(axis=2)  # (child, candidate parent) equal genes
    assert np.array_equal(np.argmax(same, axis=1), np.repeat(top, 5))
    assert np.all(same.max(axis=1) > 0.5 * G_COOP)


def test_paper_ga_mutation_rate_and_shift_distribution():
    """Each gene of a copy mutates with p = 0.25 by a shift uniform in [-0.5, 0.5] (bounds ~5 sigma, fixed seed)."""
    opt = make("paper_ga")
    state = opt.init()
    g = opt.ask(state)
    fitness = np.arange(100.0)[::-1]  # parents are rows 0..19 in order
    children = opt.ask(opt.tell(state, fitness))
    parents = np.repeat(g[:20], 5, axis=0)
    assert children[0].tobytes() == parents[0].tobytes()  # the elite copy
    delta = (children - parents)[1:]
    changed = delta != 0.0
    rate = changed.mean()
    n = changed.size
    assert abs(rate - 0.25) < 5 * np.sqrt(0.25 * 0.75 / n)
    shifts = delta[changed]
    assert np.all(np.abs(shifts) <= 0.5 + 1e-12)
    counts, _ = np.histogram(shifts, bins=10, range=(-0.5, 0.5))
    assert chi_square(counts, np.full(10, 0.1)) < CHI2_999[9]
    assert abs(shifts.mean()) < 5 * np.sqrt(1 / 12 / shifts.size)


# ----------------------------------------------------------------------------------------------
# VariantC: operators
# ----------------------------------------------------------------------------------------------
def test_neuron_crossover_copies_whole_neurons():
    """Every neuron slice of a child equals that slice of one of its two parents, and both parents contribute ~50%."""
    rng = np.random.default_rng(0)
    a, b = rng.uniform(-1, 1, (500, G_COOP)), rng.uniform(-1, 1, (500, G_COOP))
    child = neuron_crossover(np.random.default_rng(1), a, b, SLICES_COOP)
    from_a = np.zeros((500, len(SLICES_COOP)), dtype=bool)
    for k, (lo, hi) in enumerate(SLICES_COOP):
        is_a = np.all(child[:, lo:hi] == a[:, lo:hi], axis=1)
        is_b = np.all(child[:, lo:hi] == b[:, lo:hi], axis=1)
        assert np.all(is_a ^ is_b), f"neuron {k} mixes parents"
        from_a[:, k] = is_a
    assert abs(from_a.mean() - 0.5) < 5 * np.sqrt(0.25 / from_a.size)


def test_neuron_mutation_touches_exactly_three_neurons():
    """neuron_mutation shifts every gene of exactly 3 distinct neurons by U[-0.5, 0.5]; all other genes are bit-identical."""
    genomes = np.random.default_rng(0).uniform(-1, 1, (2000, G_COOP))
    out = neuron_mutation(np.random.default_rng(1), genomes, SLICES_COOP, 3, 0.5)
    changed = out != genomes
    touched = np.zeros((2000, len(SLICES_COOP)), dtype=bool)
    for k, (lo, hi) in enumerate(SLICES_COOP):
        touched[:, k] = changed[:, lo:hi].any(axis=1)
        assert np.array_equal(changed[:, lo:hi].all(axis=1), touched[:, k]), (
            "a neuron was mutated only in part"
        )
    assert np.all(touched.sum(axis=1) == 3)
    assert np.all(np.abs(out - genomes) <= 0.5 + 1e-12)
    # Every neuron is equally likely to be picked: 3/20 each.
    assert chi_square(touched.sum(axis=0), np.full(20, 1 / 20)) < 45.3  # chi2(19) at p = 0.001


def test_variant_c_children_differ_from_parent_in_three_neurons():
    """In VariantC.tell, with one genome everywhere (so crossover is a no-op), each child differs from it in exactly 3 neurons."""
    opt = make("variant_c")
    state = opt.init()
    same = np.repeat(opt.ask(state)[:1], 100, axis=0)
    state = OptState(same, state.fitness, 0, state.best_genome, state.best_fitness, 0)
    children = opt.ask(opt.tell(state, np.random.default_rng(0).normal(size=100)))[1:95]
    for child in children:
        diff = child != same[0]
        assert sum(bool(diff[lo:hi].any()) for lo, hi in SLICES_COOP) == 3


def test_roulette_expected_values_unscaled():
    """Unscaled roulette: ev = f / mean f for non-negative f; negative fitness is first shifted by the minimum."""
    assert np.allclose(roulette_expected_values(np.array([1.0, 2.0, 3.0, 4.0])), [0.4, 0.8, 1.2, 1.6])
    assert np.allclose(roulette_expected_values(np.array([-2.0, 0.0, 2.0, 4.0])), [0.0, 2 / 3, 4 / 3, 2.0])
    assert np.allclose(roulette_expected_values(np.array([-np.inf, 1.0, 3.0])), [0.0, 0.75, 2.25])
    assert np.array_equal(roulette_expected_values(np.full(4, 5.0)), np.ones(4))
    assert np.array_equal(roulette_expected_values(np.zeros(4)), np.ones(4))  # no information: uniform
    assert np.array_equal(roulette_expected_values(np.full(3, -np.inf)), np.ones(3))


def test_roulette_expected_values_sigma_scaled():
    """Sigma scaling: ev = 1 + (f - mean) / (2 sigma), floored at 0.1; sigma = 0 gives all 1."""
    f = np.array([0.0, 1.0, 2.0, 10.0])
    sigma = np.sqrt(np.mean((f - 3.25) ** 2))
    assert np.allclose(roulette_expected_values(f, sigma_scaling=True), 1 + (f - 3.25) / (2 * sigma))
    f = np.array([100.0] * 9 + [0.0])  # mean 90, sigma 30: the 0 would get 1 - 90/60 = -0.5
    assert np.allclose(roulette_expected_values(f, sigma_scaling=True), [1 + 10 / 60] * 9 + [0.1])
    assert np.array_equal(roulette_expected_values(np.full(5, -3.0), sigma_scaling=True), np.ones(5))
    ev = roulette_expected_values(np.array([-np.inf, 0.0, 2.0]), sigma_scaling=True)
    assert np.allclose(ev, [0.1, 0.5, 1.5])


@pytest.mark.parametrize(
    "fitness, sigma",
    [
        (np.array([1.0, 2.0, 3.0, 4.0]), False),
        (np.array([-2.0, 0.0, 2.0, 4.0]), False),
        (np.array([0.0, 1.0, 2.0, 10.0]), True),
        (np.array([100.0, 100.0, 100.0, 0.0]), True),
    ],
)
def test_roulette_selection_frequencies(fitness, sigma):
    """Over 100,000 spins each individual is drawn in proportion to its expected value (chi-square, p = 0.001)."""
    ev = roulette_expected_values(fitness, sigma_scaling=sigma)
    draws = roulette_select(np.random.default_rng(6), ev, 100_000)
    counts = np.bincount(draws, minlength=len(fitness))
    probs = ev / ev.sum()
    assert np.all(counts[probs == 0] == 0)  # a zero-weight individual is never drawn
    assert chi_square(counts, probs) < CHI2_999[int((probs > 0).sum()) - 1]


def test_variant_c_tell_selection_follows_roulette():
    """In VariantC.tell, children come from parents in proportion to f / mean f (tracked via unique genomes)."""
    opt = make("variant_c", n_mutated_neurons=0)  # children are then pure crossovers of their parents
    state = opt.init()
    g = opt.ask(state)
    fitness = np.zeros(100)
    fitness[:4] = [1.0, 2.0, 3.0, 4.0]  # only these four can be drawn
    counts = np.zeros(4)
    for gen in range(40):  # vary the generation to get fresh draws from the same population
        state_g = OptState(g, state.fitness, gen, state.best_genome, state.best_fitness, 0)
        children = opt.ask(opt.tell(state_g, fitness))[1:95]
        # Which of the four each neuron of each child came from: (child, neuron, candidate).
        match = np.stack(
            [np.all(children[:, None, lo:hi] == g[None, :4, lo:hi], axis=2) for lo, hi in SLICES_COOP], axis=1
        )
        assert np.all(match.sum(axis=2) == 1)
        # A child's two parents are the distinct sources of its neurons (one source: the same
        # individual spun twice; the alternative, 20 neurons all from one of two parents, has p = 2^-19).
        sources = match.any(axis=1)
        counts += sources.sum(axis=0) + np.where(sources.sum(axis=1, keepdims=True) == 1, sources, 0).sum(
            axis=0
        )
    assert chi_square(counts, np.array([0.1, 0.2, 0.3, 0.4])) < CHI2_999[3]


def test_variant_c_immigrants_are_fresh():
    """The last 5 rows are new U[-1, 1] genomes: in range, equal to no genome of the previous population, new each generation."""
    opt = make("variant_c")
    state = opt.init()
    rng = np.random.default_rng(3)
    previous_immigrants = None
    for _ in range(3):
        g = opt.ask(state)
        state = opt.tell(state, rng.normal(size=100))
        immigrants = opt.ask(state)[95:]
        assert immigrants.shape == (5, G_COOP)
        assert np.all(np.abs(immigrants) <= 1.0)
        assert not np.any(immigrants[:, None, :] == g[None, :, :])  # no gene shared with any old genome
        if previous_immigrants is not None:
            assert not np.any(immigrants == previous_immigrants)
        previous_immigrants = immigrants
