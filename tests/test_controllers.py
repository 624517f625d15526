"""The controller interface (``autopilot.controller``) and its second built-in controller, the
Elman network (``autopilot.elman``): memory from step to step, the batch evaluator equal to the
plain-Python oracle bit for bit over long evolved flights (fixed target, evader, cooperative),
evolution that improves on generation 0, genome and experiment files that name the controller;
and a controller defined only in tests/ (``tests.plugin_controller``) flown by the evaluator."""

from __future__ import annotations

import numpy as np
import pytest

from autopilot.controller import BUILT_IN, Policy, controller_class, make_controller
from autopilot.elman import Elman
from autopilot.genome_file import GenomeFile, load_genome, save_genome
from autopilot.network import FeedForward, Layout, Network, decide
from evolve import config
from evolve.config import ConfigError, load_experiment, loads_experiment, to_toml, with_overrides
from evolve.evaluator import BatchEvaluator
from maps.loader import load_map
from maps.wire import turn_roundtrip_rad
from sitl.outcome import outcome_from_stats
from tests.reference_world import RefEpisode

K = 1000.0  # a weight that saturates the rational sigmoid: s(500) = 0.999


def echo_genome(n_in: int = 7, n_hidden: int = 15, bit: int = 1) -> np.ndarray:
    """Elman genome whose tag output at step t is its input ``bit`` of step t - 1 (0 at t = 0):
    hidden 0 = s(K (x_bit - 1/2)) copies the input, hidden 1 = s(K (h_0(t-1) - 1/2)) copies hidden
    0 of the last step, output 1 = s(K (h_1 - 1/2)); output 0 stays at s(0) = 1/2."""
    c = Elman(n_in, n_hidden)
    g = np.zeros(c.genome_length)
    row = n_in + 1 + n_hidden
    g[0], g[1 + bit] = -K / 2, K  # hidden 0: bias, w_0,bit
    g[row], g[row + 1 + n_in + 0] = -K / 2, K  # hidden 1: bias, u_1,0 (hidden 0 of the last step)
    out1 = n_hidden * row + (n_hidden + 1)
    g[out1], g[out1 + 1 + 1] = -K / 2, K  # output 1: bias, v_1,1
    return g


def test_elman_output_is_its_input_of_the_step_before():
    rng = np.random.default_rng(5)
    bits = rng.integers(0, 2, size=200)
    pol = Policy(Elman(7, 15), echo_genome())
    for t, b in enumerate(bits):
        x = np.zeros(7)
        x[1] = float(b)
        o0, o1 = pol.outputs(x)
        assert o0 == 0.5
        assert (o1 > 0.5) == (t > 0 and bits[t - 1] == 1), t
    # The feed-forward net of the same sizes has no memory: the same inputs give the same outputs.
    ff = Network(np.random.default_rng(1).uniform(-1, 1, FeedForward(7, 15).genome_length), Layout(7, 15))
    x = np.full(7, 0.3)
    assert ff.outputs(x) == ff.outputs(x)


def test_the_echo_genome_tags_one_step_after_its_input_in_the_batch_world():
    """Through the evaluator: the tag output copies bearing bit 0 of the step before, so a MAV
    whose bit-0 input is 1 at step 0 tags at step 1 (end_step 2), one whose bit is 0 later."""
    plain = load_map("plain")
    g = echo_genome(bit=1)  # input 1: the first bearing bit (docs/MODEL.md, "Network inputs")
    ev = BatchEvaluator(plain, controller="elman")
    stats, tr = ev.evaluate(g[None, :], [0, 1, 2, 3], trace_episodes=[0, 1, 2, 3])
    for e in range(4):
        ref = RefEpisode(plain, e, controller="elman")
        first = [ref.inputs(i)[1] for i in range(4)]
        out = outcome_from_stats(stats, e, map_name=plain.name, seed=e, cooperative=False)
        assert out == ref.run(g)
        for i in range(4):
            if first[i] == 1.0:  # input at step 0 -> tag fires at step 1, its flight ends then
                assert (out["mavs"][i]["end_reason"], out["mavs"][i]["end_step"]) == ("tag", 2)
    assert any(
        ref_bit == 1.0
        for e in range(4)
        for ref_bit in [RefEpisode(plain, e, controller="elman").inputs(i)[1] for i in range(4)]
    )


def _evolved(experiment: str, generations: int, **over) -> tuple[np.ndarray, list[dict], np.ndarray]:
    """Best genome, history and last population of a small Elman evolution of ``experiment``
    made here (population 20, 4 tests)."""
    import tempfile
    from pathlib import Path

    from evolve import run_dir as rd
    from evolve.trainer import Trainer

    cfg = with_overrides(
        load_experiment(experiment),
        name=f"{experiment}-elman",
        controller="elman",
        population=20,
        parents=4,
        copies=5,
        generations=generations,
        tests=4,
        checkpoint_every=0,
        flights_every=0,
        **over,
    )
    with tempfile.TemporaryDirectory() as d:
        out = Path(d) / "run"
        Trainer(cfg, 0, out, handle_sigint=False).run()
        gf = load_genome(out / rd.BEST_FILE)
        assert gf.controller == "elman"
        last = rd.read_checkpoint(rd.checkpoint_path(out, rd.checkpoint_generations(out)[-1]))
        return gf.genome, rd.read_history(out / rd.HISTORY_FILE), last.state.population


def longest_episode(
    genomes: np.ndarray, plain, coop: bool, divisor, seeds: int = 100
) -> tuple[np.ndarray, int]:
    """(genome, episode seed) of the longest episode of any of ``genomes`` on seeds 0 .. seeds-1."""
    ev = BatchEvaluator(plain, cooperative=coop, evader_divisor=divisor, controller="elman")
    stats, _ = ev.evaluate(genomes, np.arange(seeds))
    e = int(np.argmax(stats.steps))
    return genomes[e // seeds], e % seeds


@pytest.fixture(scope="module")
def evolved_plain():
    return _evolved("prelim-plain", 40)


def test_evolving_an_elman_team_beats_generation_0_on_prelim_plain(evolved_plain):
    _, rows, _ = evolved_plain
    first, last = rows[0], rows[-1]
    assert last["fitness_best_so_far"] > first["fitness_max"] + 20.0
    assert np.mean([r["fitness_mean"] for r in rows[-5:]]) > first["fitness_mean"] + 20.0


@pytest.fixture(scope="module")
def evolved_coop():
    return _evolved("B-fixed", 20, map="plain", kind="individual")


@pytest.mark.parametrize("mode", ["fixed", "evader", "cooperative"])
def test_elman_batch_world_equals_the_oracle_over_long_evolved_flights(evolved_plain, evolved_coop, mode):
    """The longest episode (at least 1,000 steps) that any team of an evolved Elman population
    flies among 100 seeds: every end reason, step, position, energy and tag distance bit for bit
    with the oracle (its own Elman network, written from docs/MODEL.md)."""
    plain = load_map("plain")
    coop = mode == "cooperative"
    divisor = 3.0 if mode == "evader" else None
    genome, seed = longest_episode((evolved_coop if coop else evolved_plain)[2], plain, coop, divisor)
    ev = BatchEvaluator(plain, cooperative=coop, evader_divisor=divisor, controller="elman")
    stats, _ = ev.evaluate(genome[None, :], [seed])
    assert stats.steps[0] >= 1000
    got = outcome_from_stats(stats, 0, map_name=plain.name, seed=seed, cooperative=coop)
    ref = RefEpisode(plain, seed, cooperative=coop, evader_divisor=divisor, controller="elman").run(genome)
    assert got == ref


def test_genome_and_experiment_files_name_the_controller(tmp_path):
    g = np.random.default_rng(0).uniform(-1, 1, Elman(9, 18).genome_length)
    p = save_genome(tmp_path / "e.npz", GenomeFile(genome=g, layout=Layout(9, 18), controller="elman"))
    gf = load_genome(p)
    assert gf.controller == "elman" and gf.make_controller() == Elman(9, 18)
    np.testing.assert_array_equal(gf.genome, g)
    ff = save_genome(
        tmp_path / "f.npz", GenomeFile(genome=g[: FeedForward(9, 18).genome_length], layout=Layout(9, 18))
    )
    with np.load(ff) as z:
        assert "controller" not in z.files  # the paper's net: files as before
    cfg = loads_experiment('[network]\ncontroller = "elman"\n', source="x.toml", default_name="x")
    assert cfg.network.controller == "elman" and '\ncontroller = "elman"' in to_toml(cfg)
    assert "controller" not in to_toml(load_experiment("A1"))  # omitted at its default: digests unchanged
    with pytest.raises(ConfigError, match=r"x\.toml: 'network\.controller' must be one of"):
        loads_experiment('[network]\ncontroller = "lstm"\n', source="x.toml", default_name="x")
    assert set(config.CONTROLLERS) == set(BUILT_IN)


def test_a_controller_defined_only_in_tests_flies_through_the_evaluator():
    name = "tests.plugin_controller:Perceptron"
    cls = controller_class(name)
    c = make_controller(name, 7, 15)
    assert isinstance(c, cls) and c.genome_length == 17
    plain = load_map("plain")
    g = np.random.default_rng(4).normal(0, 1.0, c.genome_length)
    ev = BatchEvaluator(plain, controller=name)
    stats, tr = ev.evaluate(g[None, :], [0, 1], trace_episodes=[0])
    # The same controller through Policy (the autopilot's path), on the oracle's inputs of step 0
    # (the batch world's, bit for bit): the same turns.
    ref = RefEpisode(plain, 0)
    for i in range(4):
        o0, _ = Policy(c, g).outputs(np.array(ref.inputs(i)))
        assert turn_roundtrip_rad(decide(o0, 0.0)[0]) == tr.turn_rad[0, 0, i]
    assert stats.steps[0] > 1
    with pytest.raises(ValueError, match="unknown controller"):
        make_controller("lstm", 7, 15)
