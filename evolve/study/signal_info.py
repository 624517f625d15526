"""What the signals carry: a run's best-ever team flown on fresh placements, its signals measured.

For each run directory of an experiment with signals (``[world] signals`` = K >= 1; its
config.toml, run.json and best_ever.npz, only read) the best-ever team is flown in the batch world
on ``signal_seeds``: blocks of the experiment's ``tests`` seeds from ``SIGNAL_SEED_BASE``, which no
evolution run, summary.json's fresh flight or reality-gap study uses. Every episode is traced and
each MAV-step a MAV flew gives one sample (``samples``):

- what it sent on each channel (``Trace.signal``), binned into ``SIGNAL_BINS`` bins at the quartiles
  of the run's own sent values (``quantile_edges``: an evolved signal often lives in a narrow part
  of [0, 1], where equal-width bins would see one value; tied quartiles merge bins);
- its own state at that step: ``near`` (the target within ``NEAR_TARGET_M`` of it, true
  positions: within the sonar's reach, where a team closes in) and ``tagged`` (the target already
  tagged); ``state`` = 2 * tagged + near, four values;
- from step 1 on, what it heard (``autopilot.signals.heard_signals`` over what its teammates sent
  at the step before, the world model's rule; binned at the quartiles of the values heard) and the
  turn it then applied (the "receiver's next turn"), binned left / straight / right at a third of
  the largest turn (``turn_bin``).

Mutual information (``mutual_information_bits``, the plug-in estimate on those bins, in bits)
of (a) the signal sent and each of near, tagged and state, (b) the signal heard and the turn, each
against a shuffled null (``permutation_test``: the signal column permuted within each episode,
``SHUFFLES`` times; the null's mean and 95th percentile and the permutation p-value
(1 + #{null >= observed}) / (1 + shuffles)). The plug-in estimate is biased upwards by about
(bins_x - 1)(bins_y - 1) / (2 n ln 2) bits; the null carries the same bias, hence the comparison.

An ablation on the same placements (``ablation``): captured % of the intact team, of the team
with every heard signal clamped to 0, and with its teammates' signals shuffled in time (each
MAV's sent sequence of the intact episode permuted over the steps it flew, and heard by the rule
through the evaluator's ``sent_override``), each with its Wilson 95 % interval. Deterministic:
the placements are seeds, and every permutation comes from a generator seeded by the run's seed
and a fixed tag. ``evolve.study.signal_info_report`` renders the result (docs/signals.md).
"""

from __future__ import annotations

import hashlib
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from evolve import run_dir as rd
from evolve.study.stats import wilson

SIGNALS_FORMAT = "mavswarm-signals"
SIGNALS_VERSION = 1
DEFAULT_SIGNAL_EPISODES = 200
SIGNAL_SEED_BASE = (1 << 62) + (1 << 61) + (1 << 60)  # above reality_gap.GAP_SEED_BASE's blocks
SHUFFLES = 200
SIGNAL_BINS = 4  # bins of a signal, at the quantiles of its values (quantile_edges)
TURN_NAMES = ("left", "straight", "right")
NEAR_TARGET_M = 30.0  # the sonar's range (sitl.params SONAR_RANGE_M)
STATE_NAMES = ("far, untagged", "near, untagged", "far, tagged", "near, tagged")
_RNG_TAG = 0x5167  # the shuffles' generator: (tag, run seed, purpose)
ABLATIONS = ("intact", "zero", "shuffled")


def signal_seeds(tests: int, episodes: int) -> np.ndarray:
    """(blocks, tests) uint64 episode seeds of the study: block b is ``episode_seeds(SIGNAL_SEED_BASE,
    b, tests)`` (each block split inside / outside the enclosure as in training)."""
    from evolve.seeds import episode_seeds

    if int(episodes) < 1:
        raise ValueError(f"episodes must be >= 1, got {episodes!r}")
    blocks = max(1, math.ceil(int(episodes) / int(tests)))
    return np.stack([episode_seeds(SIGNAL_SEED_BASE, b, int(tests)) for b in range(blocks)])


def quantile_edges(values: np.ndarray, bins: int = SIGNAL_BINS) -> np.ndarray:
    """The inner bin edges of ``values``: its 1/bins, 2/bins, ... quantiles (values that occur:
    the inverted CDF), ties and the largest value dropped (a bin above it would stay empty)."""
    v = np.asarray(values, np.float64)
    if v.size == 0:
        return np.zeros(0)
    edges = np.unique(np.quantile(v, np.arange(1, bins) / bins, method="inverted_cdf"))
    return edges[edges < v.max()]


def signal_bin(values: np.ndarray, edges: np.ndarray) -> np.ndarray:
    """Bin of each value: how many inner ``edges`` lie below it (0 .. len(edges)); bin b holds
    (edges[b - 1], edges[b]]."""
    return np.searchsorted(np.asarray(edges), np.asarray(values), side="left").astype(np.int64)


def turn_bin(turn_rad: np.ndarray) -> np.ndarray:
    """0 left (turn < -MAX_TURN_RAD / 3), 1 straight, 2 right (turn > MAX_TURN_RAD / 3)."""
    from maps.constants import MAX_TURN_RAD

    t = np.asarray(turn_rad)
    return np.where(t < -MAX_TURN_RAD / 3.0, 0, np.where(t > MAX_TURN_RAD / 3.0, 2, 1)).astype(np.int64)


def mutual_information_bits(x: np.ndarray, y: np.ndarray) -> float:
    """Plug-in mutual information of two arrays of small non-negative integers, in bits."""
    x, y = np.asarray(x, np.int64), np.asarray(y, np.int64)
    n = x.size
    if n == 0:
        return 0.0
    nx, ny = int(x.max()) + 1, int(y.max()) + 1
    joint = np.bincount(x * ny + y, minlength=nx * ny).reshape(nx, ny) / n
    px, py = joint.sum(axis=1), joint.sum(axis=0)
    nz = joint > 0
    return float(np.sum(joint[nz] * np.log2(joint[nz] / np.outer(px, py)[nz])))


def permutation_test(
    x: np.ndarray, y: np.ndarray, groups: np.ndarray, shuffles: int, rng: np.random.Generator
) -> dict[str, float]:
    """The observed MI of (x, y) against ``shuffles`` copies with x permuted within each group
    (samples sorted by group): the null's mean and 95th percentile, and the permutation p-value."""
    x, y, groups = np.asarray(x), np.asarray(y), np.asarray(groups)
    if np.any(np.diff(groups) < 0):
        raise ValueError("samples must be sorted by group")
    observed = mutual_information_bits(x, y)
    null = np.empty(int(shuffles))
    for s in range(int(shuffles)):
        order = np.argsort(groups + rng.random(x.size))  # a random order inside each group
        null[s] = mutual_information_bits(x[order], y)
    return {
        "mi_bits": observed,
        "null_mean_bits": float(null.mean()) if null.size else math.nan,
        "null_p95_bits": float(np.percentile(null, 95)) if null.size else math.nan,
        "p_value": float((1 + np.sum(null >= observed - 1e-12)) / (1 + null.size)),
        "samples": int(x.size),
        "shuffles": int(shuffles),
    }


@dataclass
class Samples:
    """One row per MAV-step flown (``episode``-sorted); ``heard``/``turn`` rows are the steps >= 1."""

    episode: np.ndarray  # (n,) int64
    sent: np.ndarray  # (n, K) float64
    near: np.ndarray  # (n,) bool
    tagged: np.ndarray  # (n,) bool
    heard_episode: np.ndarray  # (m,) int64
    heard: np.ndarray  # (m, K) float64
    turn_rad: np.ndarray  # (m,)

    @property
    def state(self) -> np.ndarray:
        return 2 * self.tagged.astype(np.int64) + self.near.astype(np.int64)


def samples(world, trace, steps: np.ndarray, seeds: np.ndarray) -> Samples:  # noqa: ANN001
    """The samples of traced episodes e (``trace`` slot e, ``steps[e]`` steps, episode seed
    ``seeds[e]``) in ``world`` (``sitl.settings.WorldSettings``): what each flying MAV sent, its
    state, and from step 1 what it heard (the world model's rule on the wire positions: the GPS
    fixes after the degE7 round trip) and the turn it applied."""
    from autopilot.signals import heard_signals
    from maps.wire import position_roundtrip_m
    from sitl.params import FLYING, TAGGED
    from sitl.sensors import gps_fix_m

    rules = world.rules()
    grid = world.load_map()
    lat0, lon0 = grid.origin_lat_deg, grid.origin_lon_deg
    range_m = float(world.signal_range_m)
    n, k_sig = trace.signal.shape[2], trace.signal.shape[3]
    rows: dict[str, list] = {k: [] for k in ("episode", "sent", "near", "tagged", "he", "heard", "turn")}
    heard = np.zeros(k_sig)
    xw, yw = np.zeros(n), np.zeros(n)
    for e in range(len(steps)):
        flying_k = trace.reason[e, : steps[e]] == FLYING  # (steps, N)
        for k in range(int(steps[e])):
            fly = flying_k[k]
            d = np.hypot(*(trace.pos_m[e, k] - trace.target_m[e, k][None, :]).T)
            tagged = trace.target_state[e, k] == TAGGED
            if range_m > 0.0 and k > 0:
                for i in np.flatnonzero(fly):
                    gx, gy = gps_fix_m(rules, np.uint64(seeds[e]), k, int(i), *trace.pos_m[e, k, i])
                    xw[i], yw[i] = position_roundtrip_m(gx, gy, lat0, lon0)
            for i in np.flatnonzero(fly):
                rows["episode"].append(e)
                rows["sent"].append(trace.signal[e, k, i])
                rows["near"].append(d[i] <= NEAR_TARGET_M)
                rows["tagged"].append(tagged)
                if k > 0:
                    heard_signals(int(i), trace.signal[e, k - 1], fly, xw, yw, range_m, heard, 0)
                    rows["he"].append(e)
                    rows["heard"].append(heard.copy())
                    rows["turn"].append(trace.turn_rad[e, k, i])
    return Samples(
        episode=np.asarray(rows["episode"], np.int64),
        sent=np.asarray(rows["sent"], np.float64).reshape(-1, k_sig),
        near=np.asarray(rows["near"], np.bool_),
        tagged=np.asarray(rows["tagged"], np.bool_),
        heard_episode=np.asarray(rows["he"], np.int64),
        heard=np.asarray(rows["heard"], np.float64).reshape(-1, k_sig),
        turn_rad=np.asarray(rows["turn"], np.float64),
    )


def information(s: Samples, shuffles: int, rng: np.random.Generator) -> list[dict[str, Any]]:
    """Per channel: MI of the signal sent with near, tagged and state, and of the signal heard
    with the turn, each with its shuffled null (``permutation_test``), and the mean signal sent in
    each own state (what a reader needs to see which way a dependence goes)."""
    out = []
    state = s.state
    for c in range(s.sent.shape[1]):
        sent_edges, heard_edges = quantile_edges(s.sent[:, c]), quantile_edges(s.heard[:, c])
        x = signal_bin(s.sent[:, c], sent_edges)
        h = signal_bin(s.heard[:, c], heard_edges)
        means = [float(s.sent[state == v, c].mean()) if np.any(state == v) else None for v in range(4)]
        out.append(
            {
                "channel": c,
                "sent_vs_near": permutation_test(x, s.near.astype(np.int64), s.episode, shuffles, rng),
                "sent_vs_tagged": permutation_test(x, s.tagged.astype(np.int64), s.episode, shuffles, rng),
                "sent_vs_state": permutation_test(x, state, s.episode, shuffles, rng),
                "heard_vs_turn": permutation_test(h, turn_bin(s.turn_rad), s.heard_episode, shuffles, rng),
                "sent_mean_by_state": dict(zip(STATE_NAMES, means, strict=True)),
                "sent_bin_edges": sent_edges.tolist(),
                "heard_bin_edges": heard_edges.tolist(),
                "sent_bin_counts": np.bincount(x, minlength=sent_edges.size + 1).tolist(),
                "sent_range": [float(s.sent[:, c].min()), float(s.sent[:, c].max())] if s.sent.size else None,
            }
        )
    return out


def shuffled_sent(trace, steps: np.ndarray, rng: np.random.Generator) -> np.ndarray:  # noqa: ANN001
    """(E, T, N, K) stand-ins for what was sent: per episode and MAV, the intact episode's sent
    sequence over the L steps it flew, permuted; row t is that permutation's entry t mod L (an
    ablated episode may outlast the intact one), zeros for a MAV that never flew a step."""
    from sitl.params import FLYING

    e_count, t_count, n, _ = trace.signal.shape
    out = np.zeros_like(trace.signal)
    t = np.arange(t_count)
    for e in range(e_count):
        for i in range(n):
            flown = int(np.sum(trace.reason[e, : steps[e], i] == FLYING))  # the steps it flew: 0 .. flown - 1
            if flown:
                perm = rng.permutation(flown)
                out[e, :, i] = trace.signal[e, perm[t % flown], i]
    return out


def _capture_row(captured: int, episodes: int) -> dict[str, Any]:
    lo, hi = wilson(captured, episodes)
    return {
        "captured": int(captured),
        "episodes": int(episodes),
        "captured_pct": 100.0 * captured / max(episodes, 1),
        "wilson95_pct": [lo, hi],
    }


Progress = Callable[[int, int, str], None]


def fly_run(
    run_dir: str | Path,
    episodes: int = DEFAULT_SIGNAL_EPISODES,
    shuffles: int = SHUFFLES,
    progress: Progress | None = None,
    done_before: int = 0,
    total: int = 0,
) -> dict[str, Any]:
    """One run's best-ever team: the information its signals carry and the ablation."""
    from autopilot.genome_file import load_genome
    from evolve.generation import build_parts
    from sitl.params import CAPTURED

    run_dir = Path(run_dir)
    cfg = rd.read_run_config(run_dir)
    seed = rd.run_seed_of(run_dir)
    best = run_dir / rd.BEST_EVER_FILE
    parts = build_parts(cfg, seed)
    if len(parts.evaluators) != 1:
        raise rd.RunDirError(f"{run_dir}: an experiment over several maps is not supported here")
    ev = parts.evaluator
    if ev.world.signals < 1:
        raise rd.RunDirError(f"{run_dir}: experiment {cfg.name} has no signals (world.signals = 0)")
    genome = np.asarray(load_genome(best).genome, dtype=np.float64)[None, :]
    seeds = signal_seeds(cfg.budget.tests, episodes).ravel()
    e_count = int(seeds.size)

    def step(j: int, text: str) -> None:
        if progress is not None:
            progress(done_before + j, total, f"{cfg.name} s{seed} {text}")

    stats, trace = ev.evaluate(genome, seeds, trace_episodes=range(e_count))
    steps = np.asarray(stats.steps)
    step(1, "intact")
    s = samples(ev.world, trace, steps, seeds)
    info = information(s, shuffles, np.random.default_rng([_RNG_TAG, seed, 1]))
    step(2, "information")
    zero, _ = ev.evaluate(genome, seeds, sent_override=np.zeros_like(trace.signal))
    step(3, "signals clamped to 0")
    shuf = shuffled_sent(trace, steps, np.random.default_rng([_RNG_TAG, seed, 2]))
    shuffled, _ = ev.evaluate(genome, seeds, sent_override=shuf)
    step(4, "signals shuffled")
    return {
        "path": str(run_dir),
        "experiment": cfg.name,
        "run_seed": seed,
        "best_ever_sha256": hashlib.sha256(best.read_bytes()).hexdigest(),
        "signals": int(ev.world.signals),
        "signal_range_m": float(ev.world.signal_range_m),
        "tests": int(cfg.budget.tests),
        "episodes": e_count,
        "mav_steps": int(s.episode.size),
        "information": info,
        "ablation": {
            name: _capture_row(int(np.sum(st.target_state == CAPTURED)), e_count)
            for name, st in zip(ABLATIONS, (stats, zero, shuffled), strict=True)
        },
    }


STEPS_PER_RUN = 4


def summarize(runs: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """Per experiment (in the order first met): the ablation's episodes pooled over its runs, each
    condition's captured % with its Wilson 95 % interval."""
    by_exp: dict[str, list[dict[str, Any]]] = {}
    for r in runs:
        by_exp.setdefault(r["experiment"], []).append(r)
    out: dict[str, Any] = {}
    for name, rs in by_exp.items():
        out[name] = {
            "runs": len(rs),
            "ablation": {
                a: _capture_row(
                    sum(r["ablation"][a]["captured"] for r in rs),
                    sum(r["ablation"][a]["episodes"] for r in rs),
                )
                for a in ABLATIONS
            },
        }
    return out


def study(
    run_dirs: Sequence[str | Path],
    episodes: int = DEFAULT_SIGNAL_EPISODES,
    shuffles: int = SHUFFLES,
    progress: Progress | None = None,
) -> dict[str, Any]:
    """Every run of ``run_dirs`` flown (``fly_run``) and pooled (``summarize``): the whole of
    signals.json but its provenance (which the command adds)."""
    total = STEPS_PER_RUN * len(run_dirs)
    runs = [
        fly_run(d, episodes, shuffles, progress, done_before=j * STEPS_PER_RUN, total=total)
        for j, d in enumerate(run_dirs)
    ]
    return {
        "format": SIGNALS_FORMAT,
        "version": SIGNALS_VERSION,
        "episodes_requested": int(episodes),
        "seed_base": SIGNAL_SEED_BASE,
        "shuffles": int(shuffles),
        "bins": {
            "signal": SIGNAL_BINS,
            "turn": list(TURN_NAMES),
            "near_target_m": NEAR_TARGET_M,
            "state": list(STATE_NAMES),
        },
        "runs": runs,
        "experiments": summarize(runs),
    }
