"""The episode-state record (``sitl/state.py``): ``initial_state`` writes every field of it, so a
record's state 0 never depends on what its arrays held before (a reused or poisoned record
starts like a fresh one)."""

import math

import numpy as np

from sitl.params import ENERGY_START, FLYING, UNTAGGED
from sitl.state import EpisodeState, episode_state
from sitl.world import initial_state

STARTS = np.array([[10.0, 20.0, -0.5], [30.0, 40.0, 7.0], [50.0, 60.0, 0.0]])


def _poisoned(n: int) -> EpisodeState:
    st = episode_state(n)
    for name, a in zip(EpisodeState._fields, st, strict=True):
        a[...] = True if a.dtype == np.bool_ else 7
        assert a.flags.writeable and a.shape == (
            (2,) if name == "target_m" else (3,) if name == "target" else (n,)
        )
    return st


def test_initial_state_writes_every_field():
    fresh, poisoned = episode_state(3), _poisoned(3)
    for st in (fresh, poisoned):
        initial_state(st, STARTS, 5.0, 6.0)
    for name in EpisodeState._fields:
        a, b = getattr(fresh, name), getattr(poisoned, name)
        assert a.dtype == b.dtype and np.array_equal(a, b, equal_nan=True), name
    st = poisoned
    heading = [h - 2 * math.pi * math.floor(h / (2 * math.pi)) for h in STARTS[:, 2]]
    assert st.x_m.tolist() == STARTS[:, 0].tolist() and st.heading_rad.tolist() == heading
    assert st.sin_h.tolist() == [math.sin(h) for h in heading]
    assert (st.energy == ENERGY_START).all() and (st.reason == FLYING).all() and (st.end_step == 0).all()
    assert np.isnan(st.tag_distance_m).all() and st.flying.all() and not st.tag_fired.any()
    assert (st.tx_m, st.ty_m, st.target_state, st.tagged_step, st.fleeing_from) == (
        5.0,
        6.0,
        UNTAGGED,
        -1,
        -1,
    )
