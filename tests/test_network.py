"""The network kernels: ``forward`` (one MAV, the autopilot's), ``forward_team`` (every teammate
at once, the batch world's) and the oracle's plain-Python forward pass give the same bits."""

import numba as nb
import numpy as np
import pytest

from autopilot.network import (
    Layout,
    Network,
    forward_team,
    padded_hidden,
    padded_team,
    prepare,
)
from tests.reference_world import forward as oracle_forward


@nb.njit(cache=False)
def _team(w1t, b1, w2, b2, n_hidden, n_rows, inp, hm, o0, o1):
    forward_team(w1t, b1, w2, b2, n_hidden, n_rows, inp, hm, o0, o1)


def _inputs(rng, n, n_in):
    """Inputs like the world's: a distance level in [0, 1], bits, sonar levels; some all-zero rows."""
    x = rng.uniform(0.0, 1.0, (n, n_in))
    x[:, 1:4] = rng.integers(0, 2, (n, 3))
    x[rng.random(n) < 0.2] = 0.0
    return x


@pytest.mark.parametrize(
    "layout",
    [Layout(7, 15), Layout(9, 18), Layout(7, 3), Layout(5, 20), Layout(9, 33)],
    ids=lambda lo: lo.describe(),
)
@pytest.mark.parametrize("team", [1, 3, 4, 5, 9])
def test_forward_team_equals_forward_and_oracle_bit_for_bit(layout, team):
    rng = np.random.default_rng(layout.n_in * 100 + layout.n_hidden * 10 + team)
    h = padded_hidden(layout.n_hidden)
    m = padded_team(team)
    for trial in range(20):
        scale = (1.0, 10.0, 1e3)[trial % 3]  # large weights push the sums far into the sigmoid's tails
        genome = rng.uniform(-scale, scale, layout.genome_length)
        w1t, b1, w2, b2 = np.zeros((layout.n_in, h)), np.zeros(h), np.zeros((2, h)), np.zeros(2)
        prepare(genome, layout.n_in, layout.n_hidden, w1t, b1, w2, b2)
        inp = np.zeros((m, layout.n_in))
        inp[:team] = _inputs(rng, team, layout.n_in)
        o0, o1, hm = np.full(m, np.nan), np.full(m, np.nan), np.zeros((m, h))
        _team(w1t, b1, w2, b2, layout.n_hidden, team, inp, hm, o0, o1)
        net = Network(genome, layout)
        for i in range(team):
            single = net.outputs(inp[i])
            oracle = oracle_forward(
                [float(g) for g in genome], layout.n_in, layout.n_hidden, [float(v) for v in inp[i]]
            )
            assert (o0[i], o1[i]) == single == oracle, (trial, i)


def test_outputs_are_distinct_per_mav():
    """A guard against a team kernel that mixes up rows: different inputs, different outputs."""
    layout = Layout(7, 15)
    h, rng = padded_hidden(15), np.random.default_rng(3)
    genome = rng.uniform(-1.0, 1.0, layout.genome_length)
    w1t, b1, w2, b2 = np.zeros((7, h)), np.zeros(h), np.zeros((2, h)), np.zeros(2)
    prepare(genome, 7, 15, w1t, b1, w2, b2)
    inp = np.zeros((4, 7))
    inp[:, 0] = [0.1, 0.4, 0.7, 1.0]
    o0, o1, hm = np.zeros(4), np.zeros(4), np.zeros((4, h))
    _team(w1t, b1, w2, b2, 15, 4, inp, hm, o0, o1)
    assert len(set(o0.tolist())) == 4
    assert [Network(genome, layout).outputs(inp[i])[0] for i in range(4)] == o0.tolist()
