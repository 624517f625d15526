"""The episode-state record: one episode's world state, N MAVs and the target, as one value.

``EpisodeState`` is a NamedTuple of numpy arrays, so numba passes it to a kernel as one
argument and the kernels (``sitl.world``) read and write its arrays in place; the tuple itself
never changes. ``episode_state(n)`` is its one allocation: the batch evaluator calls it once per
episode (in the body of its parallel loop), and ``sitl.world.Episode``, the step arbiter and the
vehicle once per process. ``sitl.world.initial_state`` fills every field (state 0).

Fields (per MAV: length N):
  x_m, y_m          position (m)                  heading_rad   compass heading (rad, [0, 2π))
  sin_h, cos_h      sin and cos of heading (each computed once per step)
  energy            energy units left             reason        end reason code (FLYING while flying)
  end_step          steps flown when the flight ended (int32)
  tag_distance_m    distance (m) to the target when it tagged; NaN unless it tagged
  flying            the MAVs whose discs the sonar sees at state k (phase 1; bool)
  turn_rad          the step's turn of each MAV, at wire precision (phase 1's decision)
  tag_fired         the step's tag of each MAV, after the tag trigger (bool)
  x0_m, y0_m        position before the step's move (phases 2-3 write it, phase 4 reads it)
  moved             the MAVs flying at the start of the step (bool)
  hit               phase 4's scratch (bool)
The target:
  target_m          (2,) float64: its position (m), x then y
  target            (3,) int64: [state (UNTAGGED/TAGGED/CAPTURED), tagged_step (step index of
                    the first tag, -1 before), fleeing_from (the MAV it flees, or -1)]
The target lives in two small arrays rather than in returned scalars so that a phase function
changes it in place like the MAVs' fields, and every phase takes the record and nothing else
of the state.

Why this form (a record made by a jitted call, filled by calls): numba drops writes through a
record's fields as dead code when the writing function is inlined into the evaluator's episode
kernel after the controller's ``prepare`` (a typed-level inlined overload): ``initial_state``
inlined there left the episode at zeros. So the functions that run once per episode
(``initial_state``, ``end_flights``, ``trace_state``) are calls, not inlined, and the record is
built by ``episode_state``, a call in the body of the evaluator's parallel loop. The phase
functions of the step loop stay inlined (speed); the parity tests check them step by step.
"""

from typing import NamedTuple

import numpy as np

from maps.jit import allocating_kernel

TARGET_STATE = 0  # indices of EpisodeState.target
TAGGED_STEP = 1
FLEEING_FROM = 2


class EpisodeState(NamedTuple):
    """One episode's world state (module docstring: fields and units)."""

    x_m: np.ndarray
    y_m: np.ndarray
    heading_rad: np.ndarray
    sin_h: np.ndarray
    cos_h: np.ndarray
    energy: np.ndarray
    reason: np.ndarray  # int8
    end_step: np.ndarray  # int32
    tag_distance_m: np.ndarray
    flying: np.ndarray  # bool
    turn_rad: np.ndarray
    tag_fired: np.ndarray  # bool
    x0_m: np.ndarray
    y0_m: np.ndarray
    moved: np.ndarray  # bool
    hit: np.ndarray  # bool
    target_m: np.ndarray  # (2,) float64
    target: np.ndarray  # (3,) int64: state, tagged_step, fleeing_from

    # The target's values as Python numbers, for Python callers (numba sees only the fields).
    @property
    def tx_m(self) -> float:
        return float(self.target_m[0])

    @property
    def ty_m(self) -> float:
        return float(self.target_m[1])

    @property
    def target_state(self) -> int:
        return int(self.target[TARGET_STATE])

    @property
    def tagged_step(self) -> int:
        return int(self.target[TAGGED_STEP])

    @property
    def fleeing_from(self) -> int:
        return int(self.target[FLEEING_FROM])


@allocating_kernel
def episode_state(n):
    """A zeroed record for N MAVs (``sitl.world.initial_state`` then gives state 0)."""
    return EpisodeState(
        np.zeros(n),
        np.zeros(n),
        np.zeros(n),
        np.zeros(n),
        np.zeros(n),
        np.zeros(n),
        np.zeros(n, dtype=np.int8),
        np.zeros(n, dtype=np.int32),
        np.zeros(n),
        np.zeros(n, dtype=np.bool_),
        np.zeros(n),
        np.zeros(n, dtype=np.bool_),
        np.zeros(n),
        np.zeros(n),
        np.zeros(n, dtype=np.bool_),
        np.zeros(n, dtype=np.bool_),
        np.zeros(2),
        np.zeros(3, dtype=np.int64),
    )
