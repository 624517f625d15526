"""The reproduction report: every figure of the paper beside ours, built from run directories.

``build_report(root)`` reads every run directory under ``root`` (= ``results/<budget>``, laid
out ``<experiment>/s<seed>/`` by ``evolve.sweep``), and writes ``root/REPRODUCTION.md`` and
PNG plots under ``root/plots/``. Nothing in the report is typed in except the paper's own
values (``PAPER_FIGURES``) and the explanatory notes (``NOTES``); every number of ours is
computed from the files, by the same code for a smoke sweep in the tests and for the real one.

What is compared (like with like):
  * "ours, last generation": the paper's "Av." figures are means over the last generation's
    population (and over runs); history.csv's last row holds exactly those population means
    (``success_pct``, ``fitness_mean``, ``tag_distance_mean_m``, ...), and ``fitness_max`` /
    ``tag_distance_min_m`` are the generation's best fitness / smallest tag distance. Each run
    gives one value; the column is the mean over finished runs +- the half-width of a 95%
    Student-t interval (n = 1: "n=1, no CI").
  * "best team, fresh placements": ``best.npz`` (the last generation's best team) flown on
    ``DEFAULT_FRESH_EPISODES`` episodes whose seeds evolution never used (run seed
    ``FRESH_SEED_BASE + seed``; a sweep's run seeds are small), in blocks of the experiment's
    ``tests`` with the same inside/outside split, so fitness is on the training scale (the mean
    over blocks). Cached per run in ``summary.json`` (keyed by best.npz's SHA-256).
Only finished runs count; unfinished ones are listed with their progress.

The plots are our reading of the paper's figures (the spec gives their subject, not their
axes): ``fig3-A.png`` average and maximum fitness per generation of A1-A5, ``fig5-B.png``
approach / hit / capture % per generation of B fixed and evader, ``fig6-table2.png`` average
fitness and capture % of B fixed and the two C variants, and one ``<experiment>.png`` each
(average and max fitness, success %), all as means over runs with a band from the smallest to
the largest run.
"""

from __future__ import annotations

import hashlib
import json
import math
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from evolve import run_dir as rd
from evolve.config import ExperimentConfig

DEFAULT_FRESH_EPISODES = 200
FRESH_SEED_BASE = 1 << 62
SUMMARY_FILE = "summary.json"
SUMMARY_FORMAT = "mavswarm-run-summary"
SUMMARY_VERSION = 8  # 3: fresh.distance_readings; 4: the Min. dist readings too; 5: two_hits_pct;
# 6: hit_sensing_pct and success_pct_by_target (individual experiments); 7: evaders /12 and /24 too;
# 8: success against evaders kept clear of walls, and where the evader is when a team fails
REPORT_FILE = "REPRODUCTION.md"
PLOTS_DIR = "plots"


# ----------------------------------------------------------------------------------------------
# The paper's figures
# ----------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class PaperFigure:
    """One number of the paper: ``column`` is the history.csv column (last generation) that is
    its like-for-like counterpart, ``fresh`` the summary key of the best team on fresh placements."""

    group: str
    experiment: str
    metric: str
    column: str
    fresh: str
    paper: float | None
    paper_text: str
    unit: str = ""


def _table1() -> list[PaperFigure]:
    rows = {"A1": (138.93, 395.18, 54.48, 92.94, 1.34), "A2": (198.08, 409.67, 78.28, 107.0, 1.09),
            "A3": (250.68, 411.74, 81.89, 72.47, 0.95), "A4": (258.72, 409.9, 83.3, 70.03, 0.98),
            "A5": (242.42, 413.05, 84.06, 95.53, 0.81)}
    cols = (("Av. fitness", "fitness_mean", "fitness_mean", ""), ("Max fitness", "fitness_max", "fitness_mean", ""),
            ("Av. success %", "success_pct", "success_pct", "%"),
            ("Av. dist from target (m)", "tag_distance_mean_m", "tag_distance_mean_m", "m"),
            ("Min. dist from target (m)", "tag_distance_min_m", "tag_distance_min_m", "m"))
    out = []
    for exp, vals in rows.items():
        for (metric, col, fresh, unit), v in zip(cols, vals):
            out.append(PaperFigure("Table I (experiment A: evader)", exp, metric, col, fresh, v, f"{v:g}", unit))
    return out


def _table2() -> list[PaperFigure]:
    rows = {"B-fixed": (1023.8, 1285.8, 71.82), "C-unscaled": (771.3, 1133.7, 47.47),
            "C-scaled": (856.59, 1253.9, 56.69)}
    out = []
    for exp, (av, mx, succ) in rows.items():
        out += [PaperFigure("Table II (B fixed and C)", exp, "Av. fitness", "fitness_mean", "fitness_mean", av, f"{av:g}"),
                PaperFigure("Table II (B fixed and C)", exp, "Max fitness", "fitness_max", "fitness_mean", mx, f"{mx:g}"),
                PaperFigure("Table II (B fixed and C)", exp, "Av. succ. %", "success_pct", "success_pct", succ,
                            f"{succ:g}", "%")]
    return out


PAPER_FIGURES: tuple[PaperFigure, ...] = (
    PaperFigure("Preliminary (fixed target)", "prelim-plain", "tests succeeded %", "success_pct", "success_pct",
                93.46, "93.46", "%"),
    PaperFigure("Preliminary (fixed target)", "prelim-downtown", "tests succeeded %", "success_pct", "success_pct",
                87.18, "87.18", "%"),
    *_table1(),
    PaperFigure("B (cooperative capture)", "B-fixed", "approached %", "approach_pct", "approach_pct", None,
                "not stated", "%"),
    PaperFigure("B (cooperative capture)", "B-fixed", "hit %", "hit_pct", "hit_pct", 90.0, "about 90 (text)", "%"),
    PaperFigure("B (cooperative capture)", "B-fixed", "captured %", "success_pct", "success_pct", 71.82,
                "71.82 (\"more than 70%\")", "%"),
    PaperFigure("B (cooperative capture)", "B-evader", "approached %", "approach_pct", "approach_pct", None,
                "not stated (\"comparable to the fixed target\")", "%"),
    PaperFigure("B (cooperative capture)", "B-evader", "hit %", "hit_pct", "hit_pct", 90.0,
                "comparable to fixed (about 90)", "%"),
    PaperFigure("B (cooperative capture)", "B-evader", "captured %", "success_pct", "success_pct", 50.0,
                "about 50 (text)", "%"),
    *_table2(),
    PaperFigure("D (generalization, map 2)", "D-defense", "tests succeeded %", "success_pct", "success_pct", 85.0,
                "85 (text, after 2,000 generations)", "%"),
)

SENSING_TITLE = "What the best teams sense at the tag, and what an evader costs them"

# Why ours may differ, by experiment family: printed for rows outside the CI. Each names the
# model choice (README "Model choices") or the paper's ambiguity that plausibly matters.
NOTES: dict[str, list[str]] = {
    "fitness": [
        "Fitness levels depend on alpha when no MAV tagged: we use the map diagonal (1,040 m on the plain and "
        "downtown maps, 849 m on map 2), the worst distance. A population still holding teams that never "
        "tag has a much lower *average* fitness under this choice than under a smaller default; the "
        "paper does not say what alpha is then.",
        "phi (flying MAVs at the end) is worth 10 each: teams that never tag and survive score up to "
        "120, so average fitness also depends on how MAVs die (our edge, building, collision and "
        "energy rules).",
    ],
    "success": [
        "Success needs a tag within 2.2 m of a target that is a point; with our sonar (3 rays at "
        "-45/0/+45 deg, 30 m) and the rational sigmoid, the last metres of an approach are a "
        "steering problem at a 6.4 m turning radius. The paper's sonar range and encoding are not "
        "given.",
        "Targets are placed by rejection sampling in free space >= 5 m from buildings, half of them "
        "inside the enclosure, which our map reaches only through entrances >= 6 m wide; the "
        "paper's Fig. 2 entrances may be wider.",
        "Our sonar perceives the target (and teammates) as a 1 m disc only along each sonar's ray, and "
        "evolved teams tag on that reading: nearly every counted tag fires while the front ray reads the "
        "target (section '" + SENSING_TITLE + "'), that is when the MAV is lined up within 1 m of it, "
        "and teams evolved for a fixed target lose many points against even a slow evader, while the "
        "paper's A5 is close to its fixed-target run. Real ultrasonic sensors have a beam; the variants "
        "'<experiment>-sonar-beam' (teammates and the target perceived anywhere in a 30-degree beam, "
        "buildings still along the axis) test this reading at the same budget: the section's lines compare "
        "their best teams with the rays', the Variants section their populations. Their best teams gain "
        "but their populations stay within the noise of ours, and an evader still costs fixed-target teams "
        "with a beam most of what it costs them with rays: the ray is how our teams tag, not why A2-A5 differ.",
        "Our evader may flee right up to a wall (the paper says only that it moves away, maximizing "
        "distance): in most tests a fixed-target team loses to it, it ends within 1 m of a building or the "
        "map edge, where a fixed-wing MAV cannot line up on it without hitting the wall (section '"
        + SENSING_TITLE + "', 'The evader at the wall'). Kept 5 m clear of them, the clearance random "
        "targets are placed with, the same evader costs those teams about the paper's 3 points. The "
        "variants '<experiment>-evader-clearance' (world.evader_clearance_m = 5) evolve A1-A5 with that "
        "evader (the section's last line and the Variants section): how near walls the evader may go is the "
        "choice that moves A's success most. The paper does not say which it used; the section's last "
        "line sets both readings beside its row.",
    ],
    "distance": [
        "Distances are those of MAVs that tagged: the population mean depends on how many teams tag "
        "at all (teams that never tag are left out of our mean). The paper does not define the column; "
        "the section 'Readings of Table I's \"Av. dist from target\"' measures the other readings.",
    ],
    "evader": [
        "The evader's moves at walls (straight away, else the first free of +-22.5..90 deg, else "
        "stay), how near walls it may go (right up to them) and its detection (first success in MAV id "
        "order) are our choices; the second matters most (note [success-4]).",
    ],
    "cooperative": [
        "The cooperative window (a second tag in the same step or up to 10 steps after the first captures), 'teammate nearby' "
        "(30 m) and the levels of fitness (2) (a capture also counts as hit and approached) are our "
        "readings; B-evader's speed (MAV/3) is assumed.",
        "Fitness (2)'s beta is the energy left of the MAV whose tag captured the target, 0 in a test "
        "without a capture (the paper's words: 'the MAV that had eventually neutralized the target'), "
        "averaged over all the tests (docs/MODEL.md). Before this reading the runs of B and C took "
        "beta as in (1), the energy of the MAV that tagged closest; those runs are the "
        "'<experiment>-beta-closest' variants, reported beside B and C in the Variants section.",
        "Under the closest-tag reading fitness (2) has no distance term: a team whose MAVs all tag "
        "at step 0, anywhere, scores beta/50 without approaching, while a team that flies without "
        "tagging scores 0 (its MAVs fly until their energy runs out, so phi is 0 as well). Tagging "
        "at once is then a local optimum below capturing; whether a run left it shows in its mean "
        "episode length (docs/MODEL.md, 'Readings of a run'). Under the paper's reading tagging at "
        "once earns nothing from beta.",
        "Three studies of the closest-tag reading are variants of '<experiment>-beta-closest': "
        "'-beta-team' (beta = the team's mean energy left when no MAV tagged), '-rising-tag' (the tag "
        "fires only when its output turns high, never at step 0, the other reading of the paper's "
        "wording) and '-beta-approached' (beta counts the closest tag only when it approached the "
        "target, within 56 m); see the Variants section.",
    ],
    "generalization": [
        "D's target mode (fixed) and tests per generation (4) are not stated by the paper; map 2 is "
        "drawn after its Fig. 8. If D's target fled, our D teams would score less: section '"
        + SENSING_TITLE + "' flies them against evaders (row D-defense); no D evolved against an "
        "evader has been run.",
    ],
    "variant_c": [
        "With negative fitness the roulette shifts by the minimum; the paper's f / mean f is "
        "undefined then.",
    ],
}


# ----------------------------------------------------------------------------------------------
# Statistics
# ----------------------------------------------------------------------------------------------
_T975 = (12.706, 4.303, 3.182, 2.776, 2.571, 2.447, 2.365, 2.306, 2.262, 2.228, 2.201, 2.179, 2.160, 2.145,
         2.131, 2.120, 2.110, 2.101, 2.093, 2.086, 2.080, 2.074, 2.069, 2.064, 2.060, 2.056, 2.052, 2.048,
         2.045, 2.042)


def t975(df: int) -> float:
    """The 97.5% quantile of Student's t with ``df`` degrees of freedom (table to 30, then the
    Cornish-Fisher expansion, within 0.001)."""
    if df < 1:
        raise ValueError("df must be >= 1")
    if df <= len(_T975):
        return _T975[df - 1]
    z = 1.959964
    return z + (z ** 3 + z) / (4 * df) + (5 * z ** 5 + 16 * z ** 3 + 3 * z) / (96 * df ** 2)


@dataclass(frozen=True)
class Estimate:
    """Mean of ``n`` per-run values and the half-width of its 95% t-interval (nan when n < 2)."""

    mean: float
    half: float
    n: int
    values: tuple[float, ...] = ()

    @classmethod
    def of(cls, values: Sequence[float]) -> Estimate:
        v = np.array([x for x in values if x is not None and math.isfinite(x)], dtype=np.float64)
        n = int(v.size)
        if n == 0:
            return cls(math.nan, math.nan, 0)
        mean = float(v.mean())
        half = float(t975(n - 1) * v.std(ddof=1) / math.sqrt(n)) if n >= 2 else math.nan
        return cls(mean, half, n, tuple(float(x) for x in v))

    def contains(self, x: float) -> bool | None:
        if self.n < 2 or not math.isfinite(self.half):
            return None
        return self.mean - self.half <= x <= self.mean + self.half

    def text(self, digits: int = 2) -> str:
        if self.n == 0:
            return "–"
        if self.n == 1:
            return f"{self.mean:.{digits}f} (n=1, no CI)"
        return f"{self.mean:.{digits}f} ± {self.half:.{digits}f}"


# ----------------------------------------------------------------------------------------------
# Run summaries (fresh placements)
# ----------------------------------------------------------------------------------------------
def fresh_seeds(run_seed: int, tests: int, episodes: int) -> np.ndarray:
    """(blocks, tests) uint64 episode seeds never used by evolution: block b is
    ``episode_seeds(FRESH_SEED_BASE + run_seed, b, tests)`` (same inside/outside split)."""
    from evolve.seeds import episode_seeds

    blocks = max(1, math.ceil(episodes / tests))
    return np.stack([episode_seeds(FRESH_SEED_BASE + int(run_seed), b, tests) for b in range(blocks)])


def _sha256(path: Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def _num(v: Any) -> float | None:
    try:
        f = float(v)
    except (TypeError, ValueError):
        return None
    return f if math.isfinite(f) else None


# Readings of Table I's two distance columns, which the paper does not define: per history
# column, (summary key, what it is). Each is in metres over the best team's fresh episodes; the
# report shows them side by side for experiment A, with our table's own reading first.
DISTANCE_READINGS: dict[str, tuple[tuple[str, str], ...]] = {
    "tag_distance_mean_m": (  # "Av. dist from target"
        ("closest_tag_tagged_tests_m", "the closest tag of each test with a tag, averaged (our table's reading)"),
        ("alpha_all_tests_m", "fitness (1)'s alpha over all tests (the map diagonal where no MAV tagged)"),
        ("every_tag_m", "every tag of every MAV, averaged"),
        ("end_every_mav_m", "every MAV, from where its flight ended to the target's final position, averaged"),
    ),
    "tag_distance_min_m": (  # "Min. dist from target"
        ("closest_tag_min_m", "the smallest closest tag of all episodes (our table's reading, there the "
                              "smallest of the last generation's population)"),
        ("team_min_closest_tag_m", "a team's smallest closest tag over one generation's tests, averaged over "
                                   "teams (here over the best team's blocks of tests; blocks without a tag "
                                   "left out)"),
    ),
}


def distance_readings(stats: Any, tests: int) -> dict[str, float | None]:
    """Every reading of ``DISTANCE_READINGS`` for these episodes, blocks of ``tests`` being one
    team's evaluation (None where a reading has no episode: no tag at all)."""
    from evolve.fitness import episode_measures

    m = episode_measures(stats)  # alpha: the closest tag, or the map diagonal where nobody tagged
    tagged, alpha = m["tagged"], m["alpha"]
    td = np.asarray(stats.tag_distance_m, dtype=np.float64)  # [E, N], NaN where no tag
    did = np.isfinite(td)
    block_min = np.where(tagged, alpha, np.inf).reshape(-1, int(tests)).min(axis=1)
    block_min = block_min[np.isfinite(block_min)]
    return {
        "closest_tag_tagged_tests_m": _num(alpha[tagged].mean()) if tagged.any() else None,
        "alpha_all_tests_m": _num(alpha.mean()),
        "every_tag_m": _num(td[did].mean()) if did.any() else None,
        "end_every_mav_m": _num(np.asarray(stats.end_distance_m, dtype=np.float64).mean()),
        "closest_tag_min_m": _num(alpha[tagged].min()) if tagged.any() else None,
        "team_min_closest_tag_m": _num(block_min.mean()) if block_min.size else None,
    }


def two_hits_pct(stats: Any) -> float:
    """% of episodes in which two or more MAVs tagged within TAG_RADIUS_M. In cooperative mode a
    second counted tag while the target is tagged captures it (two in one step too), so such an
    episode that did not capture had its counted tags more than TAG_WINDOW_STEPS apart."""
    from sitl.params import TAG_RADIUS_M

    td = np.asarray(stats.tag_distance_m, dtype=np.float64)
    counted = np.isfinite(td) & (td <= TAG_RADIUS_M)
    return float(100.0 * np.mean(counted.sum(axis=1) >= 2))


# Target modes the best team of an individual (non-cooperative) experiment is also flown against,
# on the same fresh placements: label -> evader speed divisor (None: fixed).
OTHER_TARGETS: dict[str, float | None] = {"fixed": None, "evader /24": 24.0, "evader /12": 12.0, "evader /6": 6.0,
                                          "evader /3": 3.0, "evader /2": 2.0}
HIT_SENSING = ("front", "side", "none")
AT_WALL_M = 1.0  # m: an evader this near a building or the map edge is "at a wall"
EVADER_TARGETS = tuple(k for k, v in OTHER_TARGETS.items() if v is not None)


def failed_at_wall_pct(stats: Any, map_data: Any) -> float | None:
    """Of the episodes that did not capture, the % in which the target ended within AT_WALL_M of
    a building or the map edge (random placements keep TARGET_CLEARANCE_M from both, so only an
    evader can end there). None if every episode captured."""
    import shapely

    from maps.loader import buildings_union, map_rect
    from sitl.params import CAPTURED

    failed = np.asarray(stats.target_state) != CAPTURED
    if not failed.any():
        return None
    pts = shapely.points(np.asarray(stats.target_pos_m)[failed])
    d = np.minimum(shapely.distance(pts, buildings_union(map_data)), shapely.distance(pts, map_rect(map_data).exterior))
    return float(100.0 * np.mean(d <= AT_WALL_M))


def hit_sensing_pct(stats: Any, trace: Any, sonar_beam_deg: float) -> dict[str, float] | None:
    """Of the counted tags (within TAG_RADIUS_M) of traced episodes, the % fired while the front
    sonar's reading was the target's disc, while a side sonar's was (and not the front's), and
    while no sonar's was: what the network had of the target at the tag step besides the distance
    and bearing inputs. None without a counted tag. A sonar "reads the target" when its range in
    cm equals the target disc's (ray or beam, ``sitl.geometry``)."""
    from maps.wire import range_to_cm
    from sitl.geometry import beam_disc_t, ray_disc_t
    from sitl.params import BODY_RADIUS_M, SONAR_OFFSETS_RAD, TAG, TAG_RADIUS_M
    from sitl.world import sonar_beam

    cb, sb = sonar_beam(sonar_beam_deg)
    counts = dict.fromkeys(HIT_SENSING, 0)
    td = np.asarray(stats.tag_distance_m)
    for e, i in zip(*np.nonzero((np.asarray(stats.end_reason) == TAG) & (td <= TAG_RADIUS_M)), strict=True):
        k = int(stats.end_step[e, i]) - 1  # the step whose decision fired the tag
        px, py = trace.pos_m[e, k, i]
        tx, ty = trace.target_m[e, k]
        reads = []
        for j, off in enumerate(SONAR_OFFSETS_RAD):
            h = float(trace.heading_rad[e, k, i]) + off
            dx, dy = math.sin(h), math.cos(h)
            t = (beam_disc_t(px, py, dx, dy, tx, ty, BODY_RADIUS_M, cb, sb) if sb > 0.0
                 else ray_disc_t(px, py, dx, dy, tx, ty, BODY_RADIUS_M))
            reads.append(int(range_to_cm(t)) == int(trace.ranges_cm[e, k, i, j]) and math.isfinite(t))
        counts["front" if reads[1] else "side" if reads[0] or reads[2] else "none"] += 1
    total = sum(counts.values())
    return {k: 100.0 * v / total for k, v in counts.items()} if total else None


def evaluate_fresh(cfg: ExperimentConfig, run_seed: int, genome: np.ndarray, episodes: int) -> dict[str, Any]:
    """The best team on fresh placements: mean fitness per block of ``tests`` episodes (training
    scale), success / hit / approach %, mean and min closest-tag distance (of the episodes in
    which some MAV tagged)."""
    from evolve.fitness import episode_measures, team_summary
    from evolve.trainer import build_parts
    from sitl.params import END_REASON_NAMES

    parts = build_parts(cfg, run_seed)
    tests = cfg.budget.tests
    seeds = fresh_seeds(run_seed, tests, episodes)
    individual = not cfg.world.cooperative
    genome = np.asarray(genome, dtype=np.float64)[None, :]
    stats, trace = parts.evaluator.evaluate(genome, seeds.ravel(),
                                            trace_episodes=range(seeds.size) if individual else ())
    fit = np.asarray(parts.fitness_fn(stats, tests), dtype=np.float64)  # one value per block
    summ = team_summary(stats, tests)
    m = episode_measures(stats)
    tag_d = m["alpha"][m["tagged"]]
    out = {
        "episodes": int(seeds.size), "blocks": int(seeds.shape[0]), "tests": int(tests),
        "seed_base": FRESH_SEED_BASE + int(run_seed),
        "fitness_mean": float(fit.mean()),
        "success_pct": float(np.mean(summ["success_pct"])),
        "hit_pct": float(np.mean(summ["hit_pct"])),
        "two_hits_pct": two_hits_pct(stats),
        "approach_pct": float(np.mean(summ["approach_pct"])),
        "tag_distance_mean_m": _num(tag_d.mean()) if tag_d.size else None,
        "tag_distance_min_m": _num(tag_d.min()) if tag_d.size else None,
        "distance_readings": distance_readings(stats, tests),
        "agent_steps": int(np.sum(stats.end_step, dtype=np.int64)),
        "steps_mean": float(np.mean(stats.steps)),
        "end_pct": {name: float(np.mean(summ[f"end_{name}_pct"])) for name in END_REASON_NAMES},
    }
    if individual:
        from evolve.evaluator import BatchEvaluator
        from sitl.params import CAPTURED

        out["hit_sensing_pct"] = hit_sensing_pct(stats, trace, cfg.world.sonar_beam_deg)
        ev = parts.evaluator
        from sitl.params import TARGET_CLEARANCE_M

        by_target, by_target_clear, at_wall = {}, {}, {}
        for label, div in OTHER_TARGETS.items():
            # A clearance variant's own world already keeps the evader TARGET_CLEARANCE_M clear: fly it once.
            clearances = tuple(dict.fromkeys((ev.evader_clearance_m,) if div is None
                                             else (ev.evader_clearance_m, TARGET_CLEARANCE_M)))
            for clear in clearances:
                other = BatchEvaluator(ev.map_data, evader_divisor=div, n_hidden=cfg.network.hidden,
                                       tag_trigger=ev.tag_trigger, sonar_beam_deg=ev.sonar_beam_deg,
                                       evader_clearance_m=clear)
                st, _ = other.evaluate(genome, seeds.ravel())
                pct = float(100.0 * np.mean(st.target_state == CAPTURED))
                if clear == ev.evader_clearance_m:
                    by_target[label] = pct
                    if div is not None:
                        at_wall[label] = failed_at_wall_pct(st, ev.map_data)
                if div is not None and clear == TARGET_CLEARANCE_M:
                    by_target_clear[label] = pct
        out["success_pct_by_target"] = by_target
        out["success_pct_by_target_clear"] = by_target_clear  # evaders kept TARGET_CLEARANCE_M off walls
        out["failed_at_wall_pct_by_target"] = at_wall  # with the experiment's own clearance
    return out


def ensure_summary(run_dir: str | Path, fresh_episodes: int = DEFAULT_FRESH_EPISODES) -> dict[str, Any]:
    """``run_dir/summary.json`` of a finished run (written when missing or stale): the last
    history row and ``evaluate_fresh`` of best.npz. Deterministic: no times, no host."""
    from autopilot.genome_file import load_genome

    run_dir = Path(run_dir)
    best = run_dir / rd.BEST_FILE
    sha = _sha256(best)
    path = run_dir / SUMMARY_FILE
    try:
        old = json.loads(path.read_text(encoding="utf-8"))
        if (old.get("format") == SUMMARY_FORMAT and old.get("version") == SUMMARY_VERSION
                and old.get("best_sha256") == sha and old.get("fresh", {}).get("requested") == fresh_episodes):
            return old
    except (OSError, ValueError, AttributeError):
        pass
    cfg = rd.read_run_config(run_dir)
    seed = rd.run_seed_of(run_dir)
    rows = rd.read_history(run_dir / rd.HISTORY_FILE)
    fresh = evaluate_fresh(cfg, seed, load_genome(best).genome, fresh_episodes)
    fresh["requested"] = int(fresh_episodes)
    data = {
        "format": SUMMARY_FORMAT, "version": SUMMARY_VERSION, "experiment": cfg.name, "run_seed": seed,
        "generations": len(rows), "best_sha256": sha,
        "last_generation": {k: (_num(v) if isinstance(v, float) else v) for k, v in rows[-1].items()},
        "fresh": fresh,
    }
    rd.atomic_write_text(path, json.dumps(data, indent=2, sort_keys=True) + "\n")
    return data


# ----------------------------------------------------------------------------------------------
# Collecting runs
# ----------------------------------------------------------------------------------------------
@dataclass
class RunRecord:
    experiment: str
    seed: int
    run_dir: Path
    cfg: ExperimentConfig
    rows: list[dict[str, float]]
    finished: bool
    summary: dict[str, Any] | None = None
    meta: dict[str, Any] = field(default_factory=dict)

    @property
    def last(self) -> dict[str, float]:
        return self.rows[-1] if self.rows else {}

    @property
    def wall_s(self) -> float:
        return float(sum(s.get("wall_s", 0.0) or 0.0 for s in self.meta.get("sessions", [])))

    @property
    def agent_steps(self) -> int:
        return int(sum(int(r["agent_steps"]) for r in self.rows))


def collect_runs(root: str | Path, *, fresh_episodes: int = DEFAULT_FRESH_EPISODES,
                 experiments: Sequence[str] | None = None) -> dict[str, list[RunRecord]]:
    """Every run directory ``root/<experiment>/s<seed>/`` (summaries made for finished runs),
    by experiment, seeds ascending."""
    root = Path(root)
    out: dict[str, list[RunRecord]] = {}
    if not root.is_dir():
        return out
    for exp_dir in sorted(p for p in root.iterdir() if p.is_dir()):
        if experiments is not None and exp_dir.name not in experiments:
            continue
        recs = []
        for d in sorted((p for p in exp_dir.iterdir() if p.is_dir() and p.name[:1] == "s" and p.name[1:].isdigit()),
                        key=lambda p: int(p.name[1:])):
            if not (d / rd.CONFIG_FILE).is_file() or not (d / rd.HISTORY_FILE).is_file():
                continue
            meta = rd.read_run_json(d) or {}
            cfg = rd.read_run_config(d)
            rows = rd.read_history(d / rd.HISTORY_FILE)
            finished = meta.get("status") == rd.STATUS_FINISHED and (d / rd.BEST_FILE).is_file() \
                and len(rows) == cfg.budget.generations
            rec = RunRecord(cfg.name, int(meta.get("run_seed", d.name[1:])), d, cfg, rows, finished, meta=meta)
            if finished:
                rec.summary = ensure_summary(d, fresh_episodes)
            recs.append(rec)
        if recs:
            out[exp_dir.name] = recs
    return out


def budget_text(cfg: ExperimentConfig) -> str:
    return f"pop {cfg.ga.population}, {cfg.budget.generations} gen, {cfg.budget.tests} tests"


def paper_generations(experiment: str) -> int | None:
    from evolve.config import load_experiment

    try:
        return load_experiment(experiment).budget.generations
    except ValueError:
        return None


# ----------------------------------------------------------------------------------------------
# Rows of the comparison
# ----------------------------------------------------------------------------------------------
@dataclass
class ComparisonRow:
    figure: PaperFigure
    ours: Estimate
    fresh: Estimate
    budget: str
    unfinished: int

    @property
    def diff(self) -> float | None:
        if self.figure.paper is None or self.ours.n == 0:
            return None
        return self.ours.mean - self.figure.paper

    @property
    def within(self) -> bool | None:
        if self.figure.paper is None:
            return None
        return self.ours.contains(self.figure.paper)


def comparison_rows(runs: Mapping[str, list[RunRecord]]) -> list[ComparisonRow]:
    out = []
    for fig in PAPER_FIGURES:
        recs = runs.get(fig.experiment, [])
        done = [r for r in recs if r.finished]
        ours = Estimate.of([_num(r.last.get(fig.column)) for r in done])
        fresh = Estimate.of([_num((r.summary or {}).get("fresh", {}).get(fig.fresh)) for r in done])
        budget = budget_text(done[0].cfg) if done else (budget_text(recs[0].cfg) if recs else "–")
        out.append(ComparisonRow(fig, ours, fresh, budget, len(recs) - len(done)))
    return out


def _metric_kind(fig: PaperFigure) -> str:
    if "fitness" in fig.column:
        return "fitness"
    if "distance" in fig.column:
        return "distance"
    return "success"


def trend(recs: Sequence[RunRecord], column: str) -> float | None:
    """Mean over runs of (mean of the last 10% of generations - mean of the 10% before): > 0
    means the metric was still rising when the run ended."""
    vals = []
    for r in recs:
        y = np.array([_num(row.get(column)) if _num(row.get(column)) is not None else np.nan for row in r.rows])
        k = max(1, len(y) // 10)
        if len(y) < 2 * k or len(y) < 4:
            continue
        a, b = y[-k:], y[-2 * k:-k]
        if np.isfinite(a).any() and np.isfinite(b).any():
            vals.append(float(np.nanmean(a) - np.nanmean(b)))
    return float(np.mean(vals)) if vals else None


# ----------------------------------------------------------------------------------------------
# Plots
# ----------------------------------------------------------------------------------------------
def curves(recs: Sequence[RunRecord], column: str) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(generations, mean, min, max) over finished runs of a history column (runs of one config
    have the same length)."""
    done = [r for r in recs if r.finished and r.rows]
    if not done:
        e = np.zeros(0)
        return e, e, e, e
    n = min(len(r.rows) for r in done)
    y = np.array([[(_num(row.get(column)) if _num(row.get(column)) is not None else np.nan) for row in r.rows[:n]]
                  for r in done])
    x = np.arange(n, dtype=np.float64)
    with np.errstate(all="ignore"):
        import warnings

        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            return x, np.nanmean(y, axis=0), np.nanmin(y, axis=0), np.nanmax(y, axis=0)


def make_plots(root: Path, runs: Mapping[str, list[RunRecord]]) -> list[Path]:
    from evolve.plots import PALETTE, Panel, Series, save_figure

    out: list[Path] = []
    pdir = root / PLOTS_DIR

    def series(exp: str, col: str, label: str, color: tuple[int, int, int] | None = None,
               band: bool = True) -> Series | None:
        x, m, lo, hi = curves(runs.get(exp, []), col)
        if x.size == 0:
            return None
        return Series(label, x, m, color, lo if band else None, hi if band else None)

    def ref(value: float, x_end: float, label: str, color: tuple[int, int, int]) -> Series:
        return Series(label, np.array([0.0, max(1.0, x_end)]), np.array([value, value]), color, dashed=True)

    for exp, recs in runs.items():
        if not any(r.finished for r in recs):
            continue
        n = sum(r.finished for r in recs)
        fp = Panel(f"{exp}: fitness per generation (mean over {n} runs, band: min-max run)", "generation", "fitness")
        sp = Panel(f"{exp}: % of tests (population mean)", "generation", "%")
        for col, label, c in (("fitness_mean", "average", PALETTE[0]), ("fitness_max", "max", PALETTE[1])):
            s = series(exp, col, label, c)
            if s is not None:
                fp.series.append(s)
        cols = [("success_pct", "captured" if recs[0].cfg.world.cooperative else "success", PALETTE[2])]
        if recs[0].cfg.world.cooperative:
            cols += [("hit_pct", "hit", PALETTE[3]), ("approach_pct", "approached", PALETTE[4])]
        for col, label, c in cols:
            s = series(exp, col, label, c)
            if s is not None:
                sp.series.append(s)
        x_end = float(fp.series[0].x[-1]) if fp.series else 1.0
        for fig in PAPER_FIGURES:
            if fig.experiment == exp and fig.paper is not None:
                if fig.column == "fitness_mean":
                    fp.series.append(ref(fig.paper, x_end, "paper average", PALETTE[0]))
                elif fig.column == "fitness_max":
                    fp.series.append(ref(fig.paper, x_end, "paper max", PALETTE[1]))
                elif fig.column == "success_pct":
                    sp.series.append(ref(fig.paper, x_end, "paper success", PALETTE[2]))
        out.append(save_figure(pdir / f"{exp}.png", [fp, sp]))

    def group(name: str, title: str, panels_spec: list[tuple[str, str, str, list[tuple[str, str]]]]) -> None:
        panels = []
        for ptitle, ylabel, col, members in panels_spec:
            p = Panel(ptitle, "generation", ylabel)
            for i, (exp, label) in enumerate(members):
                s = series(exp, col, label, PALETTE[i % len(PALETTE)], band=False)
                if s is not None:
                    p.series.append(s)
            if p.series:
                panels.append(p)
        if panels:
            out.append(save_figure(pdir / name, panels, title=title))

    a = [(f"A{i}", f"A{i} (/{i + 1})") for i in range(1, 6)]
    group("fig3-A.png", "Analogue of Fig. 3: experiment A (evader speed = MAV speed / k), mean over runs",
          [("average fitness", "fitness", "fitness_mean", a), ("max fitness", "fitness", "fitness_max", a),
           ("success % (population mean)", "%", "success_pct", a)])
    bm = [("B-fixed", "fixed"), ("B-evader", "evader")]
    group("fig5-B.png", "Analogue of Fig. 5: experiment B, cooperative capture, mean over runs",
          [("approached %", "%", "approach_pct", bm), ("hit %", "%", "hit_pct", bm),
           ("captured %", "%", "success_pct", bm)])
    c = [("B-fixed", "B fixed"), ("C-unscaled", "C unscaled"), ("C-scaled", "C sigma-scaled")]
    group("fig6-table2.png", "Analogue of Fig. 6: B fixed vs the operators of C, mean over runs",
          [("average fitness", "fitness", "fitness_mean", c), ("max fitness", "fitness", "fitness_max", c),
           ("captured %", "%", "success_pct", c)])
    return out


# ----------------------------------------------------------------------------------------------
# The best team of each experiment, flown
# ----------------------------------------------------------------------------------------------
def best_run(recs: Sequence[RunRecord]) -> RunRecord | None:
    """The finished run whose best team did best on fresh placements (fitness; lowest seed on ties)."""
    done = [r for r in recs if r.finished and r.summary]
    if not done:
        return None
    return max(done, key=lambda r: (r.summary["fresh"]["fitness_mean"], -r.seed))


def best_flight(rec: RunRecord) -> tuple[Any, Any, dict[str, Any]]:
    """(map_data, trace, outcome) of the run's best team on its first fresh placement."""
    from autopilot.genome_file import load_genome
    from evolve.trainer import build_parts
    from sitl.outcome import outcome_from_stats

    parts = build_parts(rec.cfg, rec.seed)
    seed = int(fresh_seeds(rec.seed, rec.cfg.budget.tests, 1)[0, 0])
    genome = load_genome(rec.run_dir / rd.BEST_FILE).genome
    stats, trace = parts.evaluator.evaluate(genome[None, :], np.array([seed], dtype=np.uint64), trace_episodes=[0])
    outcome = outcome_from_stats(stats, 0, map_name=parts.map_data.name, seed=seed,
                                 cooperative=rec.cfg.world.cooperative)
    outcome["experiment"] = rec.experiment
    outcome["run_seed"] = rec.seed
    outcome["source"] = str(rec.run_dir / rd.BEST_FILE)
    return parts.map_data, trace, outcome


# ----------------------------------------------------------------------------------------------
# The markdown
# ----------------------------------------------------------------------------------------------
def _f(v: float | None, digits: int = 2, sign: bool = False) -> str:
    if v is None or not math.isfinite(v):
        return "–"
    return f"{v:+.{digits}f}" if sign else f"{v:.{digits}f}"


def _within_text(row: ComparisonRow) -> str:
    if row.figure.paper is None or row.ours.n == 0:
        return "–"
    w = row.within
    if w is None:
        return "n<2"
    return "yes" if w else "**no**"


def render_markdown(root: Path, budget: str, runs: Mapping[str, list[RunRecord]], rows: Sequence[ComparisonRow],
                    plots: Sequence[Path], flights: Mapping[str, Path] | None = None,
                    fresh_episodes: int = DEFAULT_FRESH_EPISODES) -> str:
    ns = sorted({sum(r.finished for r in recs) for recs in runs.values()})
    lines = [
        f"# Reproduction report — budget `{budget}`",
        "",
        "Generated by `evolve/report.py` (`mav-gs reproduce`) from the run directories under "
        f"`{root.parent.name}/{root.name}/` (`<experiment>/s<seed>/`); do not edit by hand. Every number of ours is computed from the "
        "runs' history.csv, best.npz and summary.json.",
        "",
        f"- **Budget:** `{budget}` (per experiment in the tables: population, generations, tests). "
        "The paper's budget is population 100, 2,500 generations (5,000 for B and C, 2,000 for D), "
        "10 runs. A reduced budget is not a reproduction of the paper's numbers: it shows where "
        "evolution stands after that many generations.",
        f"- **Runs:** finished runs per experiment: {', '.join(str(n) for n in ns) or 'none'} "
        "(n in each row). Ours = mean over finished runs ± half-width of the 95% Student-t "
        "interval; with n = 1 there is no interval.",
        "- **Ours, last gen.** is like-for-like with the paper's \"Av.\" figures: the mean over the last "
        "generation's population (Max: the last generation's best team; Min. dist: its smallest tag "
        "distance). **Best team, fresh** is the last generation's best team (best.npz) flown on "
        f"{fresh_episodes} episodes with seeds evolution never used, in blocks of the experiment's tests "
        "(fitness on the training scale; for the Max row too).",
        "- **Diff** = ours − paper. **In CI**: whether the paper's value lies inside our 95% interval "
        "(n<2: cannot tell).",
        *_code_lines(root),
        "",
    ]
    groups: dict[str, list[ComparisonRow]] = {}
    for r in rows:
        groups.setdefault(r.figure.group, []).append(r)
    flagged: list[ComparisonRow] = []
    for g, grows in groups.items():
        lines += [f"## {g}", "",
                  "| Sim | figure | paper | ours, last gen. | n | diff | in CI | best team, fresh | budget |",
                  "|---|---|---|---|---|---|---|---|---|"]
        for r in grows:
            fig = r.figure
            n_text = str(r.ours.n) + (f" (+{r.unfinished} unfinished)" if r.unfinished else "")
            lines.append(f"| {fig.experiment} | {fig.metric} | {fig.paper_text} | {r.ours.text()} | {n_text} | "
                         f"{_f(r.diff, sign=True)} | {_within_text(r)} | {r.fresh.text()} | {r.budget} |")
            if fig.paper is not None and r.ours.n > 0 and r.within is not True:
                flagged.append(r)
        lines.append("")
    lines += _discussion(runs, flagged, budget)
    lines += _distance_section(runs)
    lines += _sensing_section(runs)
    lines += _variants_section(runs)
    lines += _runs_table(runs)
    if plots:
        lines += ["## Plots", ""]
        for p in plots:
            rel = p.relative_to(root).as_posix()
            lines.append(f"- [`{rel}`]({rel})")
        lines += ["", "The same curves (mean over runs, per run, and the paper's values as flat lines) are in "
                  "`reproduction.rrd` (open with `rerun reproduction.rrd`).", ""]
    if flights:
        lines += ["## Best team of each experiment, flown", "",
                  "The run whose best team did best on fresh placements, flown on its first fresh "
                  "placement (`flight.rrd` via `write_flight_rrd`, with `outcome.json`).", "",
                  "| experiment | run | recording | outcome |", "|---|---|---|---|"]
        for exp, path in flights.items():
            rel = path.relative_to(root).as_posix()
            oc = path.parent / "outcome.json"
            state = "–"
            if oc.is_file():
                o = json.loads(oc.read_text())
                state = f"target {o['target']['state']}, {o['steps']} steps"
                run = f"s{o.get('run_seed', '?')}"
            else:
                run = "?"
            lines.append(f"| {exp} | {run} | `{rel}` | {state} |")
        lines.append("")
    return "\n".join(lines) + "\n"


TAG_AT_ONCE_STEPS = 50  # a last generation with shorter mean episodes still tags (almost) at once
COOPERATIVE_ONLY = ("hit_pct", "approach_pct")  # history columns of cooperative runs only
VARIANT_FIGURES = (("success_pct", "success (captured) %"), ("hit_pct", "hit %"), ("approach_pct", "approached %"),
                   ("fitness_mean", "Av. fitness"), ("steps_mean", "episode length, steps"))


def variant_base(name: str, known: Sequence[str], runs_of: Sequence[str] | None = None) -> str | None:
    """The experiment a variant ``<experiment>-<what changed>`` was made from: the longest name in
    ``known`` followed by '-' that starts ``name``; None for an experiment of the paper. With
    ``runs_of`` (the names that have runs), a variant of a variant is set beside the nearer one:
    among that experiment and its other shipped variants in ``runs_of``, the one whose shipped
    world, network and fitness settings differ from the variant's in the fewest keys (the
    experiment itself on a tie)."""
    from evolve.config import ConfigError, load_experiment, to_dict

    bases = [k for k in known if k != name and name.startswith(k + "-")]
    if not bases:
        return None
    base = max(bases, key=len)
    if runs_of is None:
        return base

    def model(n: str) -> dict[str, Any]:
        d = to_dict(load_experiment(n))
        return {f"{sec}.{k}": v for sec in ("world", "network", "fitness") for k, v in d[sec].items()}

    try:
        mine = model(name)
        cands = {c: model(c) for c in [base, *sorted(r for r in runs_of if r not in (name, base)
                                                        and r.startswith(base + "-"))]}
    except ConfigError:  # not shipped: by name only
        return base

    def distance(c: str) -> int:
        return sum(1 for k in set(mine) | set(cands[c]) if mine.get(k) != cands[c].get(k))

    return min(cands, key=lambda c: (distance(c), c != base))


def _variants_section(runs: Mapping[str, list[RunRecord]]) -> list[str]:
    """Variants (shipped in evolve/experiments/variants/) beside the experiment they change, same
    budget, last generation's population means over finished runs."""
    from evolve.config import list_experiments

    paper = [n for n, _ in list_experiments()]
    pairs = [(v, b) for v in runs if (b := variant_base(v, paper, list(runs))) is not None]
    if not pairs:
        return []
    lines = ["## Variants (investigations, not the paper's setting)", "",
             "An experiment with one model or fitness choice changed, run at the same budget to see whether "
             "that choice explains a difference from the paper (`evolve/experiments/variants/`). Last "
             "generation's population means over finished runs, ± the 95% interval.", "",
             "| variant | of | what differs | figure | the experiment | n | the variant | n |",
             "|---|---|---|---|---|---|---|---|"]
    any_coop = False
    for v, b in sorted(pairs):
        vdone = [r for r in runs[v] if r.finished]
        bdone = [r for r in runs.get(b, []) if r.finished]
        diff = "(needs finished runs of both)"
        if vdone and bdone:
            diffs = [re.sub(r" \(run: (.*), given: (.*)\)$", r": \1 → \2", d)
                     for d in rd.config_differences(bdone[0].cfg, vdone[0].cfg)
                     if not d.startswith(("name ", "description "))]
            diff = "; ".join(diffs) or "nothing"
        coop = bool((vdone or bdone) and (vdone or bdone)[0].cfg.world.cooperative)
        for col, label in VARIANT_FIGURES:
            if not coop and col in COOPERATIVE_ONLY:
                continue  # fitness (1) and (3) runs record no approach or hit
            be = Estimate.of([_num(r.last.get(col)) for r in bdone])
            ve = Estimate.of([_num(r.last.get(col)) for r in vdone])
            lines.append(f"| {v} | {b} | {diff} | {label} | {be.text()} | {be.n} | {ve.text()} | {ve.n} |")
        be, ve = (Estimate.of([_num(r.summary["fresh"].get("success_pct")) for r in recs if r.summary])
                  for recs in (bdone, vdone))
        lines.append(f"| {v} | {b} | {diff} | best team, fresh: success % | {be.text()} | {be.n} | {ve.text()} | "
                     f"{ve.n} |")
        if not coop:
            continue
        any_coop = True
        out_b, out_v = (sum(1 for r in recs if (_num(r.last.get("steps_mean")) or 0.0) >= TAG_AT_ONCE_STEPS)
                        for recs in (bdone, vdone))
        lines.append(f"| {v} | {b} | {diff} | runs out of the tag-at-once optimum (episodes >= "
                     f"{TAG_AT_ONCE_STEPS} steps) | {out_b} of {len(bdone)} | {len(bdone)} | {out_v} of {len(vdone)} | "
                     f"{len(vdone)} |")
    lines.append("")
    if any_coop:
        lines += ["Runs of fitness (2) are bimodal: a run leaves the tag-at-once optimum within a few hundred "
                  "generations or stays in it, so means over few runs have wide intervals; the count of runs "
                  "that left it is the clearer figure.", ""]
    return lines


DISTANCE_PAPER_HINT = {
    "tag_distance_mean_m": "A mean of 70–107 m beside a minimum of about 1 m and 54–84% success suggests the paper "
                           "averaged over tests without a tag too (reading 2 is fitness (1)'s own alpha); what "
                           "alpha is when no MAV tagged is not given, and that value dominates reading 2.",
    "tag_distance_min_m": "The paper's minima of about 1 m are far above the smallest of hundreds of tags within "
                          "2.2 m; a team's own minimum, averaged like the paper's other columns, is of that size.",
}


def _distance_section(runs: Mapping[str, list[RunRecord]]) -> list[str]:
    """Table I's distance columns under each of ``DISTANCE_READINGS``, from the best teams on fresh
    placements (summary.json), beside the paper's value; which reading lies nearest."""
    out: list[str] = []
    for column, readings in DISTANCE_READINGS.items():
        figs = [f for f in PAPER_FIGURES if f.column == column and f.paper is not None]
        rows, gaps = [], {k: [] for k, _ in readings}
        for fig in figs:
            done = [r for r in runs.get(fig.experiment, []) if r.finished and r.summary]
            if not done:
                continue
            cells = []
            for key, _ in readings:
                est = Estimate.of([_num(r.summary["fresh"].get("distance_readings", {}).get(key)) for r in done])
                cells.append(est.text())
                if est.n:
                    gaps[key].append(abs(est.mean - fig.paper))
            rows.append(f"| {fig.experiment} | {fig.paper_text} | " + " | ".join(cells) + f" | {len(done)} |")
        if not rows:
            continue
        metric = figs[0].metric.removesuffix(" (m)")
        out += [f"### \"{metric}\"", "",
                *(f"{i + 1}. {label}" for i, (_, label) in enumerate(readings)), "",
                "| Sim | paper | " + " | ".join(str(i + 1) for i in range(len(readings))) + " | n |",
                "|---|---|" + "---|" * len(readings) + "---|", *rows, ""]
        mean_gap = {k: float(np.mean(v)) for k, v in gaps.items() if v}
        if mean_gap:
            keys = [k for k, _ in readings]
            near = min(mean_gap, key=mean_gap.get)
            others = ", ".join(f"{keys.index(k) + 1}: {g:.2f} m" for k, g in mean_gap.items() if k != near)
            out += [f"Nearest the paper's column on average: reading {keys.index(near) + 1} (mean |ours − paper| "
                    f"{mean_gap[near]:.2f} m; the others: {others}). {DISTANCE_PAPER_HINT[column]}", ""]
    if not out:
        return []
    return ["## Readings of Table I's distance columns", "",
            "The paper does not define its two distance columns; our table uses the first reading of each "
            "below. Each reading here is of the best teams on fresh placements (summary.json; the last "
            "generation's population is not committed), mean over finished runs ± the 95% interval.", "",
            *out]


def _fresh_with(runs: Mapping[str, list[RunRecord]], key: str) -> list[tuple[str, ExperimentConfig, list[dict]]]:
    """(experiment, config, the finished runs' ``summary.json`` "fresh" dicts) of every experiment
    whose summaries carry ``key`` (individual experiments, recent summary versions)."""
    out = []
    for exp, recs in runs.items():
        fr = [r.summary["fresh"] for r in recs if r.finished and r.summary and key in r.summary.get("fresh", {})]
        if fr:
            out.append((exp, next(r.cfg for r in recs if r.finished), fr))
    return out


def _trained_against(cfg: ExperimentConfig) -> str:
    """The target a run's teams were evolved against, with the world keys that change it."""
    w = cfg.world
    text = "fixed" if w.target == "fixed" else f"evader /{w.evader_speed_divisor:g}"
    if w.evader_clearance_m:
        text += f", {w.evader_clearance_m:g} m clear"
    if w.sonar_beam_deg:
        text += f", beam {w.sonar_beam_deg:g}°"
    return text


def _sensing_section(runs: Mapping[str, list[RunRecord]]) -> list[str]:
    """For individual experiments: the best teams' success on fresh placements against each of
    ``OTHER_TARGETS`` and what their sonars read of the target when a counted tag fired
    (summary.json ``fresh.success_pct_by_target``, ``fresh.hit_sensing_pct``), mean over runs."""
    rows, by_exp = [], {}
    for exp, cfg, fr in _fresh_with(runs, "success_pct_by_target"):
        tgt = _trained_against(cfg)
        by = {k: float(np.mean([f["success_pct_by_target"][k] for f in fr])) for k in OTHER_TARGETS}
        sens = [f["hit_sensing_pct"] for f in fr if f.get("hit_sensing_pct")]
        sense = {k: float(np.mean([x[k] for x in sens])) for k in HIT_SENSING} if sens else None
        by_exp[exp] = (by, sense)
        rows.append(f"| {exp} | {tgt} | {len(fr)} | "
                    + " | ".join(f"{by[k]:.1f}" for k in OTHER_TARGETS) + " | "
                    + (" | ".join(f"{sense[k]:.1f}" for k in HIT_SENSING) if sense else "– | – | –") + " |")
    if not rows:
        return []
    lines = [f"## {SENSING_TITLE}", "",
             "The last generation's best team of each run, flown on the same fresh placements as in the tables "
             "against a fixed target and against evaders of five speeds (success = captured %), and, of its "
             "counted tags (within 2.2 m) in its own setting, the share fired while the front sonar's reading was "
             "the target's disc, while only a side sonar's was, and while no sonar's was. Means over runs.", "",
             "| experiment | trained against | n | " + " | ".join(f"vs {k} %" for k in OTHER_TARGETS)
             + " | tags: front sonar on target % | side only % | none % |",
             "|---|---|---|" + "---|" * (len(OTHER_TARGETS) + 3)]
    lines += rows
    lines.append("")
    if "prelim-downtown" in by_exp:
        by, sense = by_exp["prelim-downtown"]
        lines.append(f"- Teams evolved for a fixed target (prelim-downtown) capture {by['fixed']:.1f}% of fixed "
                     f"targets and {by['evader /6']:.1f}% of evaders at MAV speed / 6 "
                     f"({by['evader /6'] - by['fixed']:+.1f} points), {by['evader /3']:.1f}% at / 3; even an evader at "
                     f"/ 12 (0.19 m a step) costs them {by['fixed'] - by['evader /12']:.1f} points and one at / 24 "
                     f"{by['fixed'] - by['evader /24']:.1f}: their last metres are tuned to a target that does not "
                     "move." + (f" On the map without buildings (prelim-plain) a / 6 evader costs "
                                f"{by_exp['prelim-plain'][0]['fixed'] - by_exp['prelim-plain'][0]['evader /6']:.1f} points: "
                                "the cost comes with the buildings." if "prelim-plain" in by_exp else "")
                     + " In the paper "
                     "A5's success (84.06%) is 3.1 points below its preliminary downtown run (87.18%): there a "
                     "slow evader costs little." + (f" {sense['front']:.0f}% of these teams' counted tags fire "
                                                    "while the front sonar reads the target." if sense else ""))
    for v in sorted(by_exp):
        b = variant_base(v, list(by_exp))
        if b is None or not v.endswith("-sonar-beam"):
            continue
        (bb, _), (vb, _) = by_exp[b], by_exp[v]
        cmp = ", ".join(f"vs {k} {bb[k]:.1f} → {vb[k]:.1f}% ({vb[k] - bb[k]:+.1f})" for k in OTHER_TARGETS)
        lines.append(f"- {v} against {b} (best teams, same placements; rays → beam): {cmp}.")
    lines += ["- Reading: [success-3].", ""]
    return lines + _wall_lines(runs)


def _wall_lines(runs: Mapping[str, list[RunRecord]]) -> list[str]:
    """The sensing section's second table: each individual experiment's best teams against the
    evaders of ``EVADER_TARGETS`` as the world moves them and kept TARGET_CLEARANCE_M off walls,
    and where the evader is in the tests they fail (summary.json ``fresh.success_pct_by_target``,
    ``success_pct_by_target_clear``, ``failed_at_wall_pct_by_target``), means over runs."""
    from sitl.params import TARGET_CLEARANCE_M

    rows, by_exp = [], {}
    for exp, cfg, fr in _fresh_with(runs, "success_pct_by_target_clear"):
        tgt = _trained_against(cfg)
        mean = {}
        for key in ("success_pct_by_target", "success_pct_by_target_clear", "failed_at_wall_pct_by_target"):
            mean[key] = {}
            for k in EVADER_TARGETS:
                vals = [f[key][k] for f in fr if f[key].get(k) is not None]
                mean[key][k] = float(np.mean(vals)) if vals else None
        mean["fixed"] = float(np.mean([f["success_pct_by_target"]["fixed"] for f in fr]))
        by_exp[exp] = mean
        cells = []
        for k in EVADER_TARGETS:
            w = mean["failed_at_wall_pct_by_target"][k]
            cells.append(f"{mean['success_pct_by_target'][k]:.1f} → {mean['success_pct_by_target_clear'][k]:.1f} "
                         f"({'–' if w is None else f'{w:.0f}'})")
        rows.append(f"| {exp} | {tgt} | {len(fr)} | " + " | ".join(cells) + " |")
    if not rows:
        return []
    clear = f"{TARGET_CLEARANCE_M:g} m"
    lines = ["### The evader at the wall", "",
             f"The same best teams and placements against each evader as the experiment's world moves it → the same "
             f"evader kept {clear} off buildings and the map edge (the clearance random targets are placed with; "
             f"world.evader_clearance_m), success %; in brackets the share of the failed tests (first figure) in "
             f"which the evader ended within {AT_WALL_M:g} m of a building or the map edge. Means over runs.", "",
             "| experiment | trained against | n | " + " | ".join(f"vs {k} % ({clear} clear; failed at a wall %)"
                                                          for k in EVADER_TARGETS) + " |",
             "|---|---|---|" + "---|" * len(EVADER_TARGETS)]
    lines += rows
    lines.append("")
    if "prelim-downtown" in by_exp:
        m = by_exp["prelim-downtown"]
        free, kept = m["success_pct_by_target"]["evader /6"], m["success_pct_by_target_clear"]["evader /6"]
        w = m["failed_at_wall_pct_by_target"]["evader /6"]
        lines.append(
            f"- The fixed-target teams (prelim-downtown) fail {100 - free:.1f}% of tests against an evader at / 6, "
            f"and in {w:.0f}% of those the evader ends within {AT_WALL_M:g} m of a wall or the map edge, where a "
            f"fixed-wing MAV cannot line up on it without hitting the wall; no random placement is there. Kept "
            f"{clear} clear, the same evader costs them {m['fixed'] - kept:.1f} points instead of "
            f"{m['fixed'] - free:.1f} (the paper's A5 against its preliminary run: 3.1)."
            + (f" On the map without buildings (prelim-plain) the / 6 evader costs "
               f"{by_exp['prelim-plain']['fixed'] - by_exp['prelim-plain']['success_pct_by_target']['evader /6']:.1f}."
               if "prelim-plain" in by_exp else ""))
    for v in sorted(by_exp):
        b = variant_base(v, list(by_exp))
        if b is None or not v.endswith("-evader-clearance"):
            continue
        bv = [r.summary["fresh"]["success_pct"] for r in runs[b] if r.finished and r.summary]
        vv = [r.summary["fresh"]["success_pct"] for r in runs[v] if r.finished and r.summary]
        lines.append(f"- {v} against {b} (best teams, each against its own evader on the same placements): "
                     f"{np.mean(bv):.1f} → {np.mean(vv):.1f}% (n = {len(bv)}, {len(vv)}).")
    pop = []
    for v in sorted(runs):
        b = variant_base(v, list(runs))
        paper = next((f.paper for f in PAPER_FIGURES if f.experiment == b and f.column == "success_pct"), None)
        if b is None or not v.endswith("-evader-clearance") or paper is None:
            continue
        bv = [_num(r.last.get("success_pct")) for r in runs[b] if r.finished]
        vv = [_num(r.last.get("success_pct")) for r in runs[v] if r.finished]
        if bv and vv and None not in bv + vv:
            pop.append(f"{b} {np.mean(bv):.1f} → {np.mean(vv):.1f}% (paper {paper:g})")
    if pop:
        lines.append("- Evolved against the evader kept clear (population means of the last generation, the paper's "
                     "figure; ours → the variant; Variants section for intervals and n): " + "; ".join(pop) + ".")
    lines += ["- Reading: [success-4].", ""]
    return lines


def _code_lines(root: Path) -> list[str]:
    """Which code ran the sweep sessions (from ``sweeps.jsonl``)."""
    path = root / "sweeps.jsonl"
    if not path.is_file():
        return []
    # Per commit: "" (clean), "code" (its code differed from the commit) or "files" (entries written
    # before sweep.CODE_PATHS existed, which counted every tracked file, the sweep's own results too).
    seen: dict[str, str] = {}
    for line in path.read_text(encoding="utf-8").splitlines():
        try:
            e = json.loads(line)
        except ValueError:
            continue
        c = e.get("git_commit") or "unknown"
        mark = (e.get("changes_scope") or "files") if e.get("tracked_changes") else ""
        seen[c] = "code" if "code" in (seen.get(c), mark) else (seen.get(c) or mark)
    text = {"": "", "code": " (with uncommitted code changes)",
            "files": " (tracked files differed: results or code, not recorded which)"}
    parts = [f"`{c[:12]}`{text[d]}" for c, d in seen.items()]
    return [f"- **Code:** the sweep sessions ran commit {', '.join(parts)} (`sweeps.jsonl`)."] if parts else []


def _projection(done: Sequence[RunRecord], exp: str, overall_per_step: float) -> tuple[float, float, float]:
    """(projected hours, ceiling hours, projected agent-steps) of one paper-budget run of ``exp``
    at this budget's measured wall seconds per agent-step: projected = the agent-steps per
    generation of this budget's last 10% of generations (scaled to the paper's population x
    tests) for every paper generation; ceiling = every MAV of every episode flying its whole
    energy, at the sweep's overall seconds per agent-step (a run of tiny episodes has a poor rate)."""
    nan = (math.nan, math.nan, math.nan)
    pg = paper_generations(exp)
    if not done or pg is None:
        return nan
    from evolve.config import load_experiment
    from sitl.params import ENERGY_PER_STEP, ENERGY_START

    full_flight = int((ENERGY_START - ENERGY_PER_STEP) // ENERGY_PER_STEP) + 1
    paper_cfg = load_experiment(exp)
    episodes_per_gen = paper_cfg.ga.population * paper_cfg.budget.tests
    proj, ceil, steps = [], [], []
    for r in done:
        if r.wall_s <= 0 or r.agent_steps <= 0:
            continue
        per_step = r.wall_s / r.agent_steps
        k = max(1, len(r.rows) // 10)
        late = float(np.mean([row["agent_steps"] for row in r.rows[-k:]]))
        late *= episodes_per_gen / (r.cfg.ga.population * r.cfg.budget.tests)
        n_mavs = 4
        steps.append(late * pg)
        proj.append(per_step * late * pg / 3600.0)
        ceil.append(overall_per_step * episodes_per_gen * n_mavs * full_flight * pg / 3600.0)
    if not proj:
        return nan
    return float(np.mean(proj)), float(np.mean(ceil)), float(np.mean(steps))


def _runs_table(runs: Mapping[str, list[RunRecord]]) -> list[str]:
    from evolve.sweep import format_steps

    lines = ["## Runs and projected paper-budget cost", "",
             "| experiment | finished | unfinished (generations done) | budget | wall s per run (mean) | "
             "agent-steps per run (mean) | M agent-steps/s | paper-budget run: projected h (agent-steps) | "
             "paper-budget run: ceiling h |",
             "|---|---|---|---|---|---|---|---|---|"]
    tot_p = tot_c = tot_s = 0.0
    all_done = [r for recs in runs.values() for r in recs if r.finished and r.wall_s > 0]
    overall = (sum(r.wall_s for r in all_done) / max(1, sum(r.agent_steps for r in all_done))) if all_done else math.nan
    for exp, recs in runs.items():
        done = [r for r in recs if r.finished]
        unf = [f"s{r.seed} ({len(r.rows)}/{r.cfg.budget.generations})" for r in recs if not r.finished]
        wall = float(np.mean([r.wall_s for r in done])) if done else math.nan
        steps = float(np.mean([r.agent_steps for r in done])) if done else math.nan
        wall_sum = sum(r.wall_s for r in done)
        rate = sum(r.agent_steps for r in done) / wall_sum / 1e6 if wall_sum > 0 else math.nan
        proj, ceil, psteps = _projection(done, exp, overall)
        runs_paper = 10
        if math.isfinite(proj):
            tot_p += runs_paper * proj
            tot_c += runs_paper * ceil
            tot_s += runs_paper * psteps
        lines.append(f"| {exp} | {len(done)} | {', '.join(unf) or '–'} | {budget_text(recs[0].cfg)} | {_f(wall, 1)} | "
                     f"{format_steps(int(steps)) if math.isfinite(steps) else '–'} | {_f(rate, 2)} | "
                     f"{_f(proj, 2)} ({format_steps(int(psteps)) if math.isfinite(psteps) else '–'}) | {_f(ceil, 1)} |")
    lines += ["", f"**Whole paper-budget sweep (10 runs of each experiment above), on this machine:** projected "
              f"{tot_p:.1f} h ({format_steps(int(tot_s))} agent-steps); ceiling {tot_c:.0f} h.", "",
              "Projected: this budget's measured wall seconds per agent-step (1 process, numba on every core) "
              "times the agent-steps per generation of its last 10% of generations, for every generation of "
              "the paper's budget; later generations may fly longer episodes (surviving teams) or shorter ones "
              "(quick captures, or a population that tags at once), so the truth lies between it and the "
              "ceiling, where every MAV of every episode flies its whole energy (2,336 steps), at the sweep's "
              f"overall rate ({1 / overall / 1e6 if all_done else math.nan:.2f} M agent-steps/s).", ""]
    return lines


def _note_ids(kinds: set[str], cfg: ExperimentConfig | None) -> list[str]:
    keys = [k for k in ("fitness", "success", "distance") if k in kinds]
    if cfg is not None:
        keys += [k for k, on in (("evader", cfg.world.target == "evader"), ("cooperative", cfg.world.cooperative),
                                 ("generalization", cfg.fitness.kind == "generalization"),
                                 ("variant_c", cfg.ga.algorithm == "variant_c")) if on]
    return keys


def _discussion(runs: Mapping[str, list[RunRecord]], flagged: Sequence[ComparisonRow], budget: str) -> list[str]:
    lines = ["## Where ours differ from the paper", ""]
    if not flagged:
        return lines + ["No row with a paper value lies outside our interval (or none could be judged).", ""]
    lines += ["Rows whose paper value lies outside our 95% interval, or that cannot be judged (n = 1), "
              "with what may explain them: first the budget, then the model choices (README \"Model "
              "choices\") and the paper's silences that plausibly matter, as notes below. These are "
              "explanations to test, not tuning: the model is not adjusted to the table.", ""]
    by_exp: dict[str, list[ComparisonRow]] = {}
    for r in flagged:
        by_exp.setdefault(r.figure.experiment, []).append(r)
    used: list[str] = []
    for exp, frs in by_exp.items():
        recs = [r for r in runs.get(exp, []) if r.finished]
        cfg = recs[0].cfg if recs else None
        pg = paper_generations(exp)
        items = "; ".join(f"{r.figure.metric} {r.ours.mean:.2f} vs {r.figure.paper:g}" for r in frs)
        lines.append(f"**{exp}** ({items}):")
        if cfg is not None and pg is not None and cfg.budget.generations < pg:
            rising = []
            for col in dict.fromkeys(r.figure.column for r in frs):
                t = trend(recs, col)
                if t is not None:
                    rising.append(f"{col} {t:+.2f}")
            share = 100 * cfg.budget.generations / pg
            lines.append(f"- Budget: {cfg.budget.generations} of the paper's {pg} generations ({share:.3g}%), "
                         f"population {cfg.ga.population}, {cfg.budget.tests} tests (budget `{budget}`). The "
                         "paper's figures come after its full budget, so this gap says little about the model "
                         "until the paper budget has run."
                         + (f" Change between the last two tenths of the run (mean over runs): {', '.join(rising)}"
                            " (for fitness and success, > 0 means still improving when the budget ended)." if rising else ""))
        if recs:
            steps = float(np.mean([r.last["steps_mean"] for r in recs]))
            per_run = ", ".join(f"{r.last['steps_mean']:.0f}" for r in recs)
            ev = f"- Last generation (mean over runs): episodes of {steps:.0f} steps (per run: {per_run})"
            if cfg is not None and cfg.world.cooperative:
                ap = np.mean([r.last.get("approach_pct", math.nan) for r in recs])
                hi = np.mean([r.last.get("hit_pct", math.nan) for r in recs])
                out = sum(1 for r in recs if r.last["steps_mean"] >= TAG_AT_ONCE_STEPS)
                ev += (f", {ap:.1f}% of tests approached, {hi:.1f}% hit; {out} of {len(recs)} runs out of the "
                       f"tag-at-once optimum (episodes >= {TAG_AT_ONCE_STEPS} steps)")
                if steps < TAG_AT_ONCE_STEPS:
                    ev += ": the population tags at once, the beta/50 optimum of [cooperative-3]"
            lines.append(ev + ".")
            if cfg is not None and cfg.world.cooperative and all(r.rows for r in recs):
                g0 = [r.rows[0] for r in recs]
                s0 = float(np.mean([g["steps_mean"] for g in g0]))
                a0 = float(np.mean([g.get("approach_pct", math.nan) for g in g0]))
                f0 = float(np.mean([g["fitness_max"] for g in g0]))
                at_once = (" and in episodes this short (a MAV covers 2.24 m a step; targets start hundreds of "
                           "metres away) the only score within reach of the closest-tag reading is tagging at once"
                           if cfg.fitness.beta_of == "closest_tag" else "")
                lines.append(f"- Generation 0 (random teams, mean over runs): episodes of {s0:.1f} steps, "
                             f"{a0:.1f}% of tests approached, best team's fitness {f0:.1f}. Fitness (2) pays "
                             f"nothing for flying longer or closer until a tag lands within 56 m{at_once}.")
            ends = [r.summary["fresh"].get("end_pct") for r in recs if r.summary]
            if ends and all(ends):
                mean_end = {k: float(np.mean([e.get(k, 0.0) for e in ends])) for k in ends[0]}
                parts = ", ".join(f"{k} {v:.0f}%" for k, v in sorted(mean_end.items(), key=lambda kv: -kv[1])
                                  if v >= 0.5)
                fsteps = float(np.mean([r.summary["fresh"]["steps_mean"] for r in recs]))
                lines.append(f"- Best teams on fresh placements (mean over runs): episodes of {fsteps:.0f} steps; "
                             f"MAV flights end by {parts} ('flying': still flying when the episode ended).")
                fr = [r.summary["fresh"] for r in recs
                      if r.summary and r.last["steps_mean"] >= TAG_AT_ONCE_STEPS and "two_hits_pct" in r.summary["fresh"]]
                if cfg is not None and cfg.world.cooperative and fr:
                    hit, two, cap = (float(np.mean([f[k] for f in fr])) for k in ("hit_pct", "two_hits_pct",
                                                                                  "success_pct"))
                    lines.append(f"- Best teams of the {len(fr)} run(s) out of the tag-at-once optimum, on fresh "
                                 f"placements: {hit:.1f}% of tests hit, {two:.1f}% hit by two or more MAVs, "
                                 f"{cap:.1f}% captured: in the other {two - cap:.1f}% the second hit came more than "
                                 "10 steps after the first, when the target was untagged again.")
        for v in sorted(n for n in runs if variant_base(n, [exp]) == exp):
            vrecs = [r for r in runs[v] if r.finished]
            if vrecs:
                vals = {c: float(np.mean([_num(r.last.get(c)) or 0.0 for r in vrecs]))
                        for c in ("success_pct", "hit_pct", "approach_pct", "steps_mean")}
                coop_part = (f", {vals['hit_pct']:.1f}% hit, {vals['approach_pct']:.1f}% approached"
                             if vrecs[0].cfg.world.cooperative else "")
                fresh = [_num(r.summary["fresh"].get("success_pct")) for r in vrecs if r.summary]
                fresh_part = (f"; best teams on fresh placements {np.mean(fresh):.1f}% captured"
                              if fresh and None not in fresh else "")
                lines.append(f"- Variant {v} (n = {len(vrecs)}, budget {budget_text(vrecs[0].cfg)}; Variants section): "
                             f"{vals['success_pct']:.1f}% captured{coop_part}, episodes of "
                             f"{vals['steps_mean']:.0f} steps (last generation){fresh_part}.")
        if any(r.ours.n == 1 for r in frs):
            lines.append("- n = 1: one run, so the spread between runs is unknown and no difference can be "
                         "called significant.")
        ids = _note_ids({_metric_kind(r.figure) for r in frs}, cfg)
        refs = []
        for key in ids:
            for i in range(len(NOTES[key])):
                ref = f"{key}-{i + 1}"
                refs.append(f"[{ref}]")
                if ref not in used:
                    used.append(ref)
        if refs:
            lines.append(f"- Model choices that may matter: {', '.join(refs)}.")
        lines.append("")
    if used:
        lines += ["Notes:", ""]
        for ref in used:
            key, i = ref.rsplit("-", 1)
            lines.append(f"- [{ref}] {NOTES[key][int(i) - 1]}")
        lines.append("")
    return lines


@dataclass
class Report:
    root: Path
    path: Path
    runs: dict[str, list[RunRecord]]
    rows: list[ComparisonRow]
    plots: list[Path]
    markdown: str


def build_report(root: str | Path, *, budget: str | None = None, fresh_episodes: int = DEFAULT_FRESH_EPISODES,
                 flights: Mapping[str, Path] | None = None, plots: bool = True,
                 experiments: Sequence[str] | None = None) -> Report:
    """Collect the runs under ``root`` (= results/<budget>), write the PNG plots and
    ``root/REPRODUCTION.md``; returns what it wrote."""
    root = Path(root)
    budget = budget or root.name
    runs = collect_runs(root, fresh_episodes=fresh_episodes, experiments=experiments)
    rows = comparison_rows(runs)
    pngs = make_plots(root, runs) if plots else []
    md = render_markdown(root, budget, runs, rows, pngs, flights, fresh_episodes)
    path = root / REPORT_FILE
    root.mkdir(parents=True, exist_ok=True)
    rd.atomic_write_text(path, md)
    return Report(root, path, runs, rows, pngs, md)


# ----------------------------------------------------------------------------------------------
# The index over budgets: OUT/REPRODUCTION.md
# ----------------------------------------------------------------------------------------------
def write_index(out: str | Path) -> Path:
    """``OUT/REPRODUCTION.md``: one line per budget directory under ``out`` that has a report
    (``OUT/<budget>/REPRODUCTION.md``), with its finished runs per experiment. Generated like
    the reports; the ``paper`` budget is the reproduction, the others are reduced budgets."""
    out = Path(out)
    lines = ["# Reproduction of the paper — index", "",
             "Generated by `evolve/report.py` (`mav-gs reproduce`); do not edit by hand. One report per "
             "budget, each built from its run directories. Only the `paper` budget (population 100, the "
             "paper's generations, 10 runs as the aim) is a reproduction of the paper's numbers; `short` "
             "and `smoke` show where evolution stands after fewer generations.", "",
             "| budget | report | finished runs per experiment |", "|---|---|---|"]
    order = {b: i for i, b in enumerate(("paper", "short", "smoke"))}
    budgets = sorted((d for d in out.iterdir() if (d / REPORT_FILE).is_file()),
                     key=lambda d: (order.get(d.name, len(order)), d.name)) if out.is_dir() else []
    for d in budgets:
        counts = []
        for exp_dir in sorted(p for p in d.iterdir() if p.is_dir()):
            n = sum(1 for r in exp_dir.glob("s*") if rd.is_finished(r) and (r / rd.BEST_FILE).is_file())
            if n:
                counts.append(f"{exp_dir.name} {n}")
        lines.append(f"| {d.name} | [{d.name}/{REPORT_FILE}]({d.name}/{REPORT_FILE}) | "
                     f"{', '.join(counts) or 'none yet'} |")
    path = out / REPORT_FILE
    out.mkdir(parents=True, exist_ok=True)
    rd.atomic_write_text(path, "\n".join(lines) + "\n")
    return path
