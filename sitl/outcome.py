"""The outcome of one episode as JSON (schema_version 1): what ``mav-gs replay --json`` prints
and what the swarm writes to outcome.json, built in this one place so the two cannot drift.

JSON has no NaN or infinity (Python's ``json`` writes them as ``NaN``/``Infinity``, which strict
readers refuse): a value that is not finite is written as ``null``. A MAV flown to a NaN position
(a genome whose huge weights overflow its network) ends at ``[null, null]``. ``json_safe`` does
the same for any JSON document the project writes (it lives in ``maps.files``, the bottom layer,
beside the atomic writes that use it).

``scenario`` (written by ``mav-gs replay``, the swarm's target process and ``mav-gs fly``): the
whole world settings of the flight, ``sitl.settings.WorldSettings.to_record`` (every world key
and the map's content digest ``map_sha256``), so that a flight can be told afterwards. The
records evolution makes for itself (its per-generation flights, the study's flights) leave it out,
so that their files stay as they were."""

import numpy as np

from maps.files import finite_or_none, json_safe  # noqa: F401  (json_safe: part of this module's API)
from sitl.params import END_REASON_NAMES, TAG, TARGET_STATE_NAMES

SCHEMA_VERSION = 1


def outcome_dict(
    *,
    map_name: str,
    seed: int,
    cooperative: bool,
    steps: int,
    target_state: int,
    target_pos_m,
    end_reason,
    end_step,
    end_pos_m,
    energy_left,
    tag_distance_m,
    extra: dict | None = None,
    scenario: dict | None = None,
) -> dict:
    """Arrays are per MAV (N,), end_pos_m (N, 2); codes are sitl.params end reasons / target states."""
    mavs = []
    for i in range(len(end_reason)):
        td = tag_distance_m[i]
        mavs.append(
            {
                "id": i,
                "end_reason": END_REASON_NAMES[int(end_reason[i])],
                "end_step": int(end_step[i]),
                "end_position_m": [finite_or_none(end_pos_m[i][0]), finite_or_none(end_pos_m[i][1])],
                "energy_left": finite_or_none(energy_left[i]),
                "tag_distance_m": finite_or_none(td) if int(end_reason[i]) == TAG else None,
            }
        )
    out = {
        "schema_version": SCHEMA_VERSION,
        "map": map_name,
        "seed": int(seed),
        "cooperative": bool(cooperative),
        **({"scenario": json_safe(scenario)} if scenario is not None else {}),
        "steps": int(steps),
        "target": {
            "state": TARGET_STATE_NAMES[int(target_state)],
            "position_m": [finite_or_none(target_pos_m[0]), finite_or_none(target_pos_m[1])],
        },
        "mavs": mavs,
    }
    if extra:
        out.update(json_safe(extra))
    return out


def outcome_from_stats(
    stats, e: int, *, map_name: str, seed: int, cooperative: bool, scenario: dict | None = None
) -> dict:
    """Episode e of an ``evolve.stats.EpisodeStats``; ``scenario``: its world settings' record."""
    return outcome_dict(
        map_name=map_name,
        seed=seed,
        cooperative=cooperative,
        steps=int(stats.steps[e]),
        target_state=int(stats.target_state[e]),
        target_pos_m=stats.target_pos_m[e],
        end_reason=stats.end_reason[e],
        end_step=stats.end_step[e],
        end_pos_m=stats.end_pos_m[e],
        energy_left=stats.energy_left[e],
        tag_distance_m=np.asarray(stats.tag_distance_m[e]),
        scenario=scenario,
    )
