"""Episode statistics: what the batch evaluator hands to the fitness functions (``evolve/fitness.py``).

One ``EpisodeStats`` holds E episodes of N MAVs each as plain numpy arrays (``docs/MODEL.md``,
"Episode statistics"). Episodes are ordered team-major: episode ``e = team * tests + test``, so a
generation of T teams tested ``tests`` times each is E = T * tests episodes. Codes in
``end_reason`` and ``target_state`` are those of ``sitl.params`` (FLYING, TAG, ...; UNTAGGED,
TAGGED, CAPTURED).
"""

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from sitl.params import CAPTURED, LOST, TAG, UNTAGGED

# field name -> (dtype, trailing shape after the episode axis; "N" stands for the MAV count)
_FIELDS: dict[str, tuple[type, tuple]] = {
    "end_reason": (np.int8, ("N",)),
    "end_step": (np.int32, ("N",)),
    "end_pos_m": (np.float64, ("N", 2)),
    "energy_left": (np.float64, ("N",)),
    "tag_distance_m": (np.float64, ("N",)),
    "start_distance_m": (np.float64, ("N",)),
    "end_distance_m": (np.float64, ("N",)),
    "target_state": (np.int8, ()),
    "target_pos_m": (np.float64, (2,)),
    "steps": (np.int32, ()),
}


@dataclass(frozen=True, eq=False)
class EpisodeStats:
    """Outcome of E episodes of N MAVs. Arrays are coerced to the dtypes below on construction and
    their shapes checked; ``tag_distance_m`` must be finite exactly where ``end_reason == TAG``.

    end_reason       int8    [E, N]     why each MAV's flight ended (sitl.params codes; FLYING if not)
    end_step         int32   [E, N]     steps flown by each MAV
    end_pos_m        float64 [E, N, 2]  each MAV's last position, m (x east, y north)
    energy_left      float64 [E, N]     energy units left at the end of each flight
    tag_distance_m   float64 [E, N]     m from the target when the MAV tagged; NaN if it did not tag
    start_distance_m float64 [E, N]     m from the MAV to the target at step 0
    end_distance_m   float64 [E, N]     m from the MAV's end position to the target's final position
    target_state     int8    [E]        UNTAGGED / TAGGED / CAPTURED at the end
    target_pos_m     float64 [E, 2]     the target's final position, m
    steps            int32   [E]        steps the episode ran
    diagonal_m       float or [E]       the map's diagonal, m (alpha when no MAV tagged); one per
                                        episode when the episodes flew on several maps
    """

    end_reason: np.ndarray
    end_step: np.ndarray
    end_pos_m: np.ndarray
    energy_left: np.ndarray
    tag_distance_m: np.ndarray
    start_distance_m: np.ndarray
    end_distance_m: np.ndarray
    target_state: np.ndarray
    target_pos_m: np.ndarray
    steps: np.ndarray
    diagonal_m: float | np.ndarray

    def __post_init__(self) -> None:
        e = n = None
        for name, (dtype, trailing) in _FIELDS.items():
            arr = np.asarray(getattr(self, name), dtype=dtype)
            object.__setattr__(self, name, arr)
            if arr.ndim != 1 + len(trailing):
                raise ValueError(
                    f"EpisodeStats.{name}: expected {1 + len(trailing)} dimensions, got shape {arr.shape}"
                )
            if e is None:
                e = arr.shape[0]
            if "N" in trailing and n is None:
                n = arr.shape[1]
            want = (e, *(n if t == "N" else t for t in trailing))
            if arr.shape != want:
                raise ValueError(f"EpisodeStats.{name}: expected shape {want}, got {arr.shape}")
        if np.ndim(self.diagonal_m) == 0:
            diagonal = float(self.diagonal_m)
            if not (np.isfinite(diagonal) and diagonal > 0.0):
                raise ValueError(
                    f"EpisodeStats.diagonal_m must be a positive finite number, got {self.diagonal_m!r}"
                )
        else:  # episodes on several maps (world.maps): one diagonal per episode
            diagonal = np.asarray(self.diagonal_m, dtype=np.float64)
            if diagonal.shape != (e,) or not np.all(np.isfinite(diagonal) & (diagonal > 0.0)):
                raise ValueError(
                    f"EpisodeStats.diagonal_m must be a positive finite number or ({e},) of them, "
                    f"got shape {diagonal.shape}"
                )
        object.__setattr__(self, "diagonal_m", diagonal)
        if np.any((self.end_reason < 0) | (self.end_reason > LOST)):
            raise ValueError("EpisodeStats.end_reason: codes must be those of sitl.params (0..LOST)")
        if np.any((self.target_state < UNTAGGED) | (self.target_state > CAPTURED)):
            raise ValueError("EpisodeStats.target_state: codes must be UNTAGGED, TAGGED or CAPTURED")
        tagged = self.end_reason == TAG
        if np.any(tagged != np.isfinite(self.tag_distance_m)):
            raise ValueError("EpisodeStats.tag_distance_m must be finite exactly where end_reason == TAG")

    @property
    def n_episodes(self) -> int:
        return int(self.end_reason.shape[0])

    @property
    def n_mavs(self) -> int:
        return int(self.end_reason.shape[1])

    def take(self, indices: Sequence[int] | np.ndarray) -> "EpisodeStats":
        """The episodes at ``indices`` (integer indices or a boolean mask over episodes), in that order."""
        idx = np.asarray(indices)
        diagonal = self.diagonal_m if np.ndim(self.diagonal_m) == 0 else self.diagonal_m[idx]
        return EpisodeStats(**{name: getattr(self, name)[idx] for name in _FIELDS}, diagonal_m=diagonal)

    def diagonals_m(self) -> np.ndarray:
        """(E,) the map diagonal of each episode, m."""
        return np.broadcast_to(np.asarray(self.diagonal_m, dtype=np.float64), (self.n_episodes,))

    @classmethod
    def concat(cls, parts: Sequence["EpisodeStats"]) -> "EpisodeStats":
        """Episodes of ``parts`` one after another (e.g. batches evaluated separately). All parts must
        have the same number of MAVs. Parts of one map (the same scalar ``diagonal_m``) keep a
        scalar diagonal; parts of several maps get one diagonal per episode."""
        if not parts:
            raise ValueError("EpisodeStats.concat needs at least one part")
        if any(p.n_mavs != parts[0].n_mavs for p in parts):
            raise ValueError("EpisodeStats.concat: parts have different numbers of MAVs")
        first = parts[0].diagonal_m
        if all(np.ndim(p.diagonal_m) == 0 and p.diagonal_m == first for p in parts):
            diagonal = first
        else:
            diagonal = np.concatenate([p.diagonals_m() for p in parts])
        return cls(
            **{name: np.concatenate([getattr(p, name) for p in parts]) for name in _FIELDS},
            diagonal_m=diagonal,
        )
