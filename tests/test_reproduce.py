"""``mav-gs reproduce``: a tiny smoke sweep, the report built from it by the same code as the real
one, identical results on the local and Ray backends, and a sweep killed with ``kill -9`` that
resumes without redoing its finished runs.

The subprocess test polls the run directories (never sleeps tuned to a machine's speed)."""

from __future__ import annotations

import fcntl
import json
import math
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from evolve import run_dir as rd
from evolve.replay import resolve_replay
from evolve.seeds import episode_seeds
from evolve.study import (
    comparison,
    figures,
    measures,
    paper,
    readings,
    report,
    runs,
    stats,
    summary,
    sweep,
    variants,
)
from evolve.study.sections import discussion, header, titles
from evolve.study.sections import variants as variants_section

TIMEOUT_S = 90.0
SMOKE_EXPERIMENTS = ["prelim-plain", "A2", "B-fixed", "C-unscaled"]
SMOKE_VARIANT = "B-fixed-beta-team"  # a shipped variant, reported beside B-fixed
SMOKE_RISING = "B-fixed-rising-tag"  # the variant whose controller differs (its genome files say so)
SMOKE_BEAM = "A2-sonar-beam"  # a variant of the world's sensing, of an individual experiment
SMOKE_CLEAR = "A2-evader-clearance"  # a variant of how the evader moves


@pytest.fixture(scope="module")
def smoke(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A smoke sweep (2 runs of 4 experiments) and its full report, as `mav-gs reproduce` makes it."""
    from ground_station.cli import main

    out = tmp_path_factory.mktemp("results")
    rc = main(
        [
            "reproduce",
            "--budget",
            "smoke",
            "--runs",
            "2",
            "--experiments",
            ",".join([*SMOKE_EXPERIMENTS, SMOKE_VARIANT, SMOKE_RISING, SMOKE_BEAM, SMOKE_CLEAR]),
            "--out",
            str(out),
            "--quiet",
            "--fresh-episodes",
            "40",
        ]
    )
    assert rc == 0
    return out / "smoke"


def test_budgets_are_what_help_says() -> None:
    from evolve.config import load_experiment

    a1 = load_experiment("A1")
    assert sweep.budget_config(a1, "paper") == a1
    short = sweep.budget_config(a1, "short")
    assert (short.ga.population, short.budget.generations, short.budget.tests) == (100, 250, 4)
    smoke = sweep.budget_config(a1, "smoke")
    assert (smoke.ga.population, smoke.ga.parents, smoke.budget.generations, smoke.budget.tests) == (
        20,
        4,
        3,
        2,
    )
    c = sweep.budget_config(load_experiment("C-scaled"), "smoke")
    assert (c.ga.population, c.ga.pairs, c.ga.immigrants) == (20, 18, 1)
    b = sweep.budget_config(load_experiment("B-fixed"), "short")
    assert (b.budget.generations, b.budget.tests) == (500, 12)
    assert "budget 'short'" in b.description


def test_smoke_sweep_makes_ordinary_run_dirs(smoke: Path) -> None:
    for exp in SMOKE_EXPERIMENTS:
        for seed in (0, 1):
            d = smoke / exp / f"s{seed}"
            assert rd.is_finished(d) and rd.run_seed_of(d) == seed
            assert len(rd.read_history(d / rd.HISTORY_FILE)) == 3
            for name in (rd.CONFIG_FILE, rd.BEST_FILE, summary.SUMMARY_FILE, rd.RECORDING_FILE):
                assert (d / name).is_file(), d / name


def _row(md: str, exp: str, metric: str) -> list[str]:
    for line in md.splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if len(cells) == 12 and cells[0] == exp and cells[1] == metric:
            return cells
    raise AssertionError(f"no row {exp} / {metric}")


def test_report_rows_match_the_run_dirs(smoke: Path) -> None:
    md = (smoke / report.REPORT_FILE).read_text()
    assert "budget `smoke`" in md
    for group in ("Preliminary", "Table I", "B (cooperative capture)", "Table II", "D (generalization"):
        assert f"## {group}" in md
    for fig in paper.PAPER_FIGURES:  # every figure of the paper has its row
        cells = _row(md, fig.experiment, fig.metric)
        assert cells[2] == fig.paper_text
    # Our numbers are the run directories' own: last history row, mean over runs, t-interval.
    for exp, metric, col in (
        ("prelim-plain", "tests succeeded %", "success_pct"),
        ("A2", "Av. fitness", "fitness_mean"),
        ("A2", "Max fitness", "fitness_max"),
        ("B-fixed", "hit %", "hit_pct"),
        ("C-unscaled", "Av. fitness", "fitness_mean"),
    ):
        vals = [rd.read_history(smoke / exp / f"s{s}" / rd.HISTORY_FILE)[-1][col] for s in (0, 1)]
        mean = float(np.mean(vals))
        half = 12.706 * float(np.std(vals, ddof=1)) / math.sqrt(2)
        cells = _row(md, exp, metric)
        assert cells[3] == f"{mean:.2f} ± {half:.2f}", (exp, metric, cells)
        assert cells[4] == "2"
        fig = next(f for f in paper.PAPER_FIGURES if f.experiment == exp and f.metric == metric)
        assert cells[5] == f"{mean - fig.paper:+.2f}"
        assert cells[11] == "pop 20, 3 gen, 2 tests"
    # The fresh column is the best team re-flown, from summary.json.
    fresh = [summary.ensure_summary(smoke / "A2" / f"s{s}", 40)["fresh"]["success_pct"] for s in (0, 1)]
    assert _row(md, "A2", "Av. success %")[10].startswith(f"{np.mean(fresh):.2f}")
    # Experiments not in the sweep are there with n = 0.
    assert _row(md, "D-defense", "tests succeeded %")[4] == "0"
    assert "## Where ours differ from the paper" in md and "[success-1]" in md


def _estimate_text(vals: list[float]) -> str:
    """Mean ± the 95% t half-width of two runs' values, as the tables write it."""
    return f"{np.mean(vals):.2f} ± {12.706 * float(np.std(vals, ddof=1)) / math.sqrt(2):.2f}"


def test_report_reads_max_and_av_both_ways(smoke: Path) -> None:
    """Beside the last generation, "Max fitness" is read as the best of any generation (the last
    history row's fitness_best_so_far) and each population mean as the mean of each run's last
    LAST_GENERATIONS rows (a smoke run has fewer: all its rows), each with its diff from the paper;
    "Min. dist" has no second reading."""
    md = (smoke / report.REPORT_FILE).read_text()
    hist = {
        exp: [rd.read_history(smoke / exp / f"s{s}" / rd.HISTORY_FILE) for s in (0, 1)]
        for exp in ("prelim-plain", "A2", "B-fixed", "C-unscaled")
    }
    assert {len(h) for hs in hist.values() for h in hs} == {3} and readings.LAST_GENERATIONS > 3
    for exp in ("A2", "B-fixed", "C-unscaled"):
        best = [h[-1]["fitness_best_so_far"] for h in hist[exp]]
        cells = _row(md, exp, "Max fitness")
        fig = next(f for f in paper.PAPER_FIGURES if f.experiment == exp and f.metric == "Max fitness")
        assert cells[7] == _estimate_text(best), (exp, cells)
        assert cells[8] == f"{np.mean(best) - fig.paper:+.2f}"
    for exp, metric, col in (
        ("prelim-plain", "tests succeeded %", "success_pct"),
        ("A2", "Av. fitness", "fitness_mean"),
        ("A2", "Av. success %", "success_pct"),
        ("B-fixed", "hit %", "hit_pct"),
        ("C-unscaled", "Av. succ. %", "success_pct"),
    ):
        per_run = [float(np.mean([row[col] for row in h[-readings.LAST_GENERATIONS :]])) for h in hist[exp]]
        cells = _row(md, exp, metric)
        fig = next(f for f in paper.PAPER_FIGURES if f.experiment == exp and f.metric == metric)
        assert cells[7] == _estimate_text(per_run), (exp, metric, cells)
        assert cells[8] == f"{np.mean(per_run) - fig.paper:+.2f}"
    assert _row(md, "A2", "Min. dist from target (m)")[7:10] == ["–", "–", "–"]
    assert f"ours, best so far (Max) or last {readings.LAST_GENERATIONS} gen." in md


def test_last_mean_is_the_mean_of_the_last_generations() -> None:
    """``last_mean`` averages the last LAST_GENERATIONS rows of a longer run, rows without a
    value left out; ``best_so_far`` is the last row's fitness_best_so_far, not the last best."""
    n = readings.LAST_GENERATIONS + 10
    rows = [
        {
            "generation": g,
            "fitness_mean": float(g),
            "fitness_max": float(g % 7),
            "fitness_best_so_far": 100.0,
            "tag_distance_mean_m": math.nan if g % 2 else float(g),
        }
        for g in range(n)
    ]
    rec = runs.RunRecord("x", 0, Path("."), None, rows, True)
    assert readings.last_mean(rec, "fitness_mean") == float(np.mean(np.arange(10, n)))
    assert readings.last_mean(rec, "tag_distance_mean_m") == float(np.mean(np.arange(10, n, 2)))
    assert readings.last_mean(rec, "fitness_mean", 3) == float(n - 2)
    assert readings.best_so_far(rec) == 100.0 and readings.last_value(rec, "fitness_max") == float(
        (n - 1) % 7
    )


def test_flying_mavs_only_in_captured_tests(smoke: Path) -> None:
    """Note [fitness-2]: an episode ends when its target is captured or no MAV flies, so the MAVs
    still flying at the end (phi) are those of captured tests, at most all but the tagger (all but
    the two taggers under cooperative capture): in every smoke run's fresh episodes the share of
    MAV flights still flying is at most that fraction of the captured share."""
    from sitl.params import TEAM_SIZE

    dirs = sorted(smoke.glob("*/s*"))
    assert len(dirs) == 16
    for d in dirs:
        fresh = summary.ensure_summary(d, 40)["fresh"]
        taggers = 2 if rd.read_run_config(d).world.cooperative else 1
        assert (
            fresh["end_pct"]["flying"] <= (TEAM_SIZE - taggers) / TEAM_SIZE * fresh["success_pct"] + 1e-9
        ), d


def test_report_artifacts(smoke: Path) -> None:
    md = (smoke / report.REPORT_FILE).read_text()
    for name in ("fig3-A.png", "fig5-B.png", "fig6-table2.png", *(f"{e}.png" for e in SMOKE_EXPERIMENTS)):
        p = smoke / figures.PLOTS_DIR / name
        with Image.open(p) as im:
            assert im.format == "PNG" and im.size[0] > 500
        assert f"plots/{name}" in md
    assert (smoke / "reproduction.rrd").stat().st_size > 1000
    for exp in SMOKE_EXPERIMENTS:
        assert (smoke / "flights" / exp / "flight.rrd").stat().st_size > 1000
        assert (smoke / "flights" / exp / "outcome.json").is_file()


def test_variant_is_reported_beside_its_experiment(smoke: Path) -> None:
    md = (smoke / report.REPORT_FILE).read_text()
    assert "## Variants (investigations, not the paper's setting)" in md
    rows = [
        line.split(" | ") for line in md.splitlines() if line.startswith(f"| {SMOKE_VARIANT} | B-fixed |")
    ]
    assert [r[3] for r in rows[:-2]] == [label for _, label in variants_section.VARIANT_FIGURES]
    assert rows[-2][3] == "best team, fresh: success %"
    assert rows[-1][3].startswith("runs out of the tag-at-once optimum")
    for r in rows:
        # a study of the earlier reading of beta: both of its beta keys differ from B-fixed's
        assert (
            "fitness.beta_of: 'capturer' → 'closest_tag'; fitness.beta_without_tag: 'zero' → 'team_energy'"
            == r[2]
        )
        assert r[5] == "2" and r[7].rstrip(" |") == "2"
    for name, col in (("B-fixed", 4), (SMOKE_VARIANT, 6)):
        out = sum(
            rd.read_history(smoke / name / f"s{s}" / rd.HISTORY_FILE)[-1]["steps_mean"] >= 50 for s in (0, 1)
        )
        assert rows[-1][col] == f"{out} of 2"
    # The success row is the mean of each side's last-generation success_pct.
    for name, col in (("B-fixed", 4), (SMOKE_VARIANT, 6)):
        vals = [rd.read_history(smoke / name / f"s{s}" / rd.HISTORY_FILE)[-1]["success_pct"] for s in (0, 1)]
        assert rows[0][col].startswith(f"{np.mean(vals):.2f}")
    for name, col in (("B-fixed", 4), (SMOKE_VARIANT, 6)):
        vals = [summary.ensure_summary(smoke / name / f"s{s}", 40)["fresh"]["success_pct"] for s in (0, 1)]
        assert rows[-2][col].startswith(f"{np.mean(vals):.2f}")
    assert variants.variant_base("C-unscaled-beta-team", ["C-unscaled", "C-scaled"]) == "C-unscaled"
    assert variants.variant_base("B-fixed", ["B-fixed"]) is None
    # A study of the earlier beta reading sits beside that reading when its runs are there.
    with_runs = ["B-fixed-beta-closest", "B-fixed-beta-approached", "B-fixed-rising-tag"]
    assert variants.variant_base("B-fixed-beta-approached", ["B-fixed"], with_runs) == "B-fixed-beta-closest"
    assert variants.variant_base("B-fixed-rising-tag", ["B-fixed"], with_runs) == "B-fixed-beta-closest"
    assert (
        variants.variant_base("B-fixed-beta-closest", ["B-fixed"], with_runs) == "B-fixed"
    )  # even without runs
    assert variants.variant_base("B-fixed-beta-approached", ["B-fixed"], with_runs[1:]) == "B-fixed"


def test_sonar_beam_variant_rows_and_replay(smoke: Path) -> None:
    """An individual experiment's variant: its rows say what differs and carry no tag-at-once
    count (a fitness (2) matter); replaying one of its training tests flies it with the beam and
    gives the fitness the run recorded."""
    md = (smoke / report.REPORT_FILE).read_text()
    rows = [line.split(" | ") for line in md.splitlines() if line.startswith(f"| {SMOKE_BEAM} | A2 |")]
    assert [r[3] for r in rows] == [
        label
        for col, label in variants_section.VARIANT_FIGURES
        if col not in variants_section.COOPERATIVE_ONLY
    ] + ["best team, fresh: success %"]
    assert all(r[2] == "world.sonar_beam_deg: 0.0 → 30.0" for r in rows)
    src = resolve_replay(smoke / SMOKE_BEAM / "s0", 2, 0)
    assert src.sonar_beam_deg == 30.0
    last = rd.read_history(smoke / SMOKE_BEAM / "s0" / rd.HISTORY_FILE)[-1]
    assert src.fitness == last["fitness_max"]


def test_sensing_section(smoke: Path) -> None:
    """Each row of the sensing section is the mean over runs of the best teams' summary figures,
    for individual experiments only; a team's success against its own target equals its fresh
    success, and the tag shares add up to 100."""
    md = (smoke / report.REPORT_FILE).read_text()
    part = md[md.index(f"## {titles.SENSING_TITLE}") :]
    part = part[: part.index("\n### The evader at the wall")]
    table = {
        line.split(" | ")[0][2:]: line.split(" | ") for line in part.splitlines() if line.startswith("| ")
    }
    assert set(table) == {"experiment", "prelim-plain", "A2", SMOKE_BEAM, SMOKE_CLEAR}  # no cooperative rows
    assert table["A2"][1] == "evader /3" and table[SMOKE_BEAM][1] == "evader /3, beam 30°"
    assert table[SMOKE_CLEAR][1] == "evader /3, 5 m clear"
    for exp in ("prelim-plain", "A2", SMOKE_BEAM):
        fr = [summary.ensure_summary(smoke / exp / f"s{s}", 40)["fresh"] for s in (0, 1)]
        for j, label in enumerate(measures.OTHER_TARGETS):
            assert table[exp][3 + j] == f"{np.mean([f['success_pct_by_target'][label] for f in fr]):.1f}"
        own = "fixed" if exp == "prelim-plain" else "evader /3"
        for f in fr:
            assert f["success_pct_by_target"][own] == f["success_pct"]
            if f["hit_sensing_pct"] is not None:
                assert sum(f["hit_sensing_pct"].values()) == pytest.approx(100.0)
    assert "success_pct_by_target" not in summary.ensure_summary(smoke / "B-fixed" / "s0", 40)["fresh"]
    line = next(ln for ln in part.splitlines() if ln.startswith(f"- {SMOKE_BEAM} against A2 "))
    for j, label in enumerate(measures.OTHER_TARGETS):
        assert f"vs {label} {table['A2'][3 + j]} → {table[SMOKE_BEAM][3 + j]}% (" in line


def test_hit_sensing_by_hand() -> None:
    """A MAV heading north tags a fixed target 1.5 m ahead with the target on its front ray; with
    the target 1.2 m to the side the ray misses it (none), and only a beam sees it from the front."""
    from types import SimpleNamespace

    from sitl.params import TAG

    def one(tx, beam, reading_m):
        trace = SimpleNamespace(
            pos_m=np.zeros((1, 3, 1, 2)),
            heading_rad=np.zeros((1, 3, 1)),
            target_m=np.zeros((1, 3, 2)),
            ranges_cm=np.full((1, 3, 1, 3), 3001),
        )
        trace.target_m[0, 1] = (tx, 1.5)
        if reading_m is not None:  # what the world's front sonar read at the tag step
            trace.ranges_cm[0, 1, 0, 1] = round(reading_m * 100)
        stats = SimpleNamespace(
            end_reason=np.array([[TAG]]),
            end_step=np.array([[2]]),
            tag_distance_m=np.array([[math.hypot(tx, 1.5)]]),
        )
        return measures.hit_sensing_pct(stats, trace, beam)

    assert one(0.0, 0.0, 0.5) == {"front": 100.0, "side": 0.0, "none": 0.0}
    assert one(1.2, 0.0, None) == {"front": 0.0, "side": 0.0, "none": 100.0}
    assert one(1.2, 90.0, math.hypot(1.2, 1.5) - 1.0) == {"front": 100.0, "side": 0.0, "none": 0.0}
    assert one(0.0, 0.0, 0.7) == {"front": 0.0, "side": 0.0, "none": 100.0}  # the front read something else
    assert one(3.0, 0.0, None) is None  # 3.4 m away: not a counted tag


def test_evader_at_the_wall_table(smoke: Path) -> None:
    """Each cell of 'The evader at the wall' is the mean over runs of the best teams' success
    against that evader, kept 5 m clear, and the share of failed tests at a wall; a fixed-target
    team's success against a kept-clear evader is its own figure, not the free evader's."""
    md = (smoke / report.REPORT_FILE).read_text()
    part = md[md.index("### The evader at the wall") :]
    part = part[: part.index("\n## ")]
    table = {
        line.split(" | ")[0][2:]: line.split(" | ") for line in part.splitlines() if line.startswith("| ")
    }
    assert set(table) == {"experiment", "prelim-plain", "A2", SMOKE_BEAM, SMOKE_CLEAR}
    for exp in ("prelim-plain", "A2", SMOKE_BEAM, SMOKE_CLEAR):
        fr = [summary.ensure_summary(smoke / exp / f"s{s}", 40)["fresh"] for s in (0, 1)]
        for j, label in enumerate(measures.EVADER_TARGETS):
            free = np.mean([f["success_pct_by_target"][label] for f in fr])
            kept = np.mean([f["success_pct_by_target_clear"][label] for f in fr])
            walls = [
                f["failed_at_wall_pct_by_target"][label]
                for f in fr
                if f["failed_at_wall_pct_by_target"][label] is not None
            ]
            want = f"{free:.1f} → {kept:.1f} ({f'{np.mean(walls):.0f}' if walls else '–'})"
            assert table[exp][3 + j].strip(" |") == want, (exp, label)


def test_evader_clearance_variant_lines(smoke: Path) -> None:
    """The clearance variant's lines in 'The evader at the wall': its best teams beside A2's (the
    mean fresh success of each), and the populations beside the paper's A2 figure; its teams'
    success against their own evader kept clear is the same figure as against it free, since the
    variant's world already keeps it clear."""
    md = (smoke / report.REPORT_FILE).read_text()
    part = md[md.index("### The evader at the wall") :]
    part = part[: part.index("\n## ")]

    def fresh(exp):
        return [summary.ensure_summary(smoke / exp / f"s{s}", 40)["fresh"] for s in (0, 1)]

    def last(exp):
        return np.mean(
            [rd.read_history(smoke / exp / f"s{s}" / rd.HISTORY_FILE)[-1]["success_pct"] for s in (0, 1)]
        )

    best = next(ln for ln in part.splitlines() if ln.startswith(f"- {SMOKE_CLEAR} against A2 "))
    b, v = (np.mean([f["success_pct"] for f in fresh(e)]) for e in ("A2", SMOKE_CLEAR))
    assert f": {b:.1f} → {v:.1f}% (n = 2, 2)." in best
    pop = next(ln for ln in part.splitlines() if ln.startswith("- Evolved against the evader kept clear"))
    assert f"A2 {last('A2'):.1f} → {last(SMOKE_CLEAR):.1f}% (paper 78.28)" in pop
    for f in fresh(SMOKE_CLEAR):
        assert f["success_pct_by_target_clear"] == {
            k: f["success_pct_by_target"][k] for k in measures.EVADER_TARGETS
        }


def test_failed_at_wall_by_hand() -> None:
    """failed_at_wall_pct: of the tests not captured, those whose target ended within 1 m of a
    building or the map edge; captured tests do not count."""
    from types import SimpleNamespace

    from maps.loader import parse_map
    from sitl.params import CAPTURED, UNTAGGED

    m = parse_map(
        json.dumps(
            {
                "type": "FeatureCollection",
                "properties": {"name": "t", "size": [100, 100], "origin": [46.5, 6.5]},
                "features": [
                    {
                        "type": "Feature",
                        "properties": {"kind": "building"},
                        "geometry": {
                            "type": "Polygon",
                            "coordinates": [[[40, 40], [60, 40], [60, 60], [40, 60], [40, 40]]],
                        },
                    }
                ],
            }
        )
    )
    pos = [(50.0, 39.5), (0.9, 70.0), (20.0, 20.0), (50.0, 38.9), (50.0, 39.2)]
    st = [UNTAGGED, UNTAGGED, UNTAGGED, UNTAGGED, CAPTURED]
    stats = SimpleNamespace(target_pos_m=np.array(pos), target_state=np.array(st))
    # failed: 0.5 m from the building, 0.9 m from the west edge, 20 m from both, 1.1 m: 2 of 4
    assert measures.failed_at_wall_pct(stats, m) == 50.0
    stats.target_state = np.full(5, CAPTURED)
    assert measures.failed_at_wall_pct(stats, m) is None


def test_distance_readings_section(smoke: Path) -> None:
    """A2's rows of the readings tables: each cell the mean over runs of the best teams' readings."""
    md = (smoke / report.REPORT_FILE).read_text()
    assert "## Readings of Table I's distance columns" in md
    summaries = [summary.ensure_summary(smoke / "A2" / f"s{s}", 40) for s in (0, 1)]
    for value, metric, kinds in (
        ("107", "Av. dist from target", measures.DISTANCE_READINGS["tag_distance_mean_m"]),
        ("1.09", "Min. dist from target", measures.DISTANCE_READINGS["tag_distance_min_m"]),
    ):
        part = md[md.index(f'### "{metric}"') :]
        row = next(line for line in part.splitlines() if line.startswith(f"| A2 | {value} |"))
        cells = [c.strip() for c in row.strip().strip("|").split("|")]
        assert len(cells) == 3 + len(kinds) and cells[-1] == "2"
        for i, (key, _) in enumerate(kinds):
            vals = [s["fresh"]["distance_readings"][key] for s in summaries]
            if any(v is None for v in vals):
                continue
            assert cells[2 + i].startswith(f"{np.mean(vals):.2f}"), (key, cells)
    assert md.count("Nearest the paper's column on average: reading ") == 2
    # Only Table I has the columns: no row for the cooperative experiments.
    assert not any(line.startswith("| B-fixed | 71.82") for line in md.splitlines())


def test_discussion_reports_generation_0_of_cooperative_runs(smoke: Path) -> None:
    md = (smoke / report.REPORT_FILE).read_text()
    part = md[md.index("**B-fixed** (") :]
    line = next(ln for ln in part.splitlines() if ln.startswith("- First generation (random teams"))
    g0 = [rd.read_history(smoke / "B-fixed" / f"s{s}" / rd.HISTORY_FILE)[0] for s in (0, 1)]
    assert f"episodes of {np.mean([g['steps_mean'] for g in g0]):.1f} steps (" in line
    assert f"best team's fitness {np.mean([g['fitness_max'] for g in g0]):.1f}" in line
    last = [rd.read_history(smoke / "B-fixed" / f"s{s}" / rd.HISTORY_FILE)[-1] for s in (0, 1)]
    out = sum(r["steps_mean"] >= readings.TAG_AT_ONCE_STEPS for r in last)
    assert f"; {out} of 2 runs out of the tag-at-once optimum" in part.split("\n\n")[0]
    # The smoke sweep's B-fixed runs: which left the optimum decides whether the line is there.
    fresh = [
        summary.ensure_summary(smoke / "B-fixed" / f"s{s}", 40)["fresh"]
        for s in (0, 1)
        if last[s]["steps_mean"] >= readings.TAG_AT_ONCE_STEPS
    ]
    block = part.split("\n\n")[0]
    assert ("hit by two or more MAVs" in block) == bool(fresh)  # its figures: the next test


def test_discussion_splits_hits_of_runs_out_of_the_optimum(smoke: Path) -> None:
    """For cooperative runs out of the tag-at-once optimum, the discussion says how many fresh
    tests two MAVs hit and how many of those captured. The smoke runs are too short to leave it,
    so their last rows are marked as if they had (the line reads only steps_mean of the runs)."""
    got = runs.collect_runs(smoke, fresh_episodes=40, experiments=["B-fixed"])
    for r in got["B-fixed"]:
        r.rows[-1] = {**r.rows[-1], "steps_mean": float(readings.TAG_AT_ONCE_STEPS)}
    flagged = [
        row
        for row in comparison.comparison_rows(got)
        if row.figure.experiment == "B-fixed" and row.ours.n and row.figure.paper is not None
    ]
    text = "\n".join(discussion.discussion_lines(got, flagged, "smoke"))
    fresh = [r.summary["fresh"] for r in got["B-fixed"]]
    hit, two, cap = (np.mean([f[k] for f in fresh]) for k in ("hit_pct", "two_hits_pct", "success_pct"))
    assert (
        f"- Best teams of the 2 run(s) out of the tag-at-once optimum, on fresh placements: {hit:.1f}% of "
        f"tests hit, {two:.1f}% hit by two or more MAVs, {cap:.1f}% captured: in the other "
        f"{two - cap:.1f}%"
    ) in text


def _last(smoke: Path, exp: str, col: str) -> list[float]:
    return [rd.read_history(smoke / exp / f"s{s}" / rd.HISTORY_FILE)[-1][col] for s in (0, 1)]


def test_tag_at_once_split_is_counted_from_the_histories(smoke: Path) -> None:
    """The Variants section's closing lines: of the cooperative runs, how many left the tag-at-once
    optimum (last generation's steps_mean), and their spans only when both kinds exist."""
    md = (smoke / report.REPORT_FILE).read_text()
    coop = ["B-fixed", "C-unscaled", SMOKE_VARIANT, SMOKE_RISING]
    steps = [v for exp in coop for v in _last(smoke, exp, "steps_mean")]
    left = sum(v >= readings.TAG_AT_ONCE_STEPS for v in steps)
    line = next(ln for ln in md.splitlines() if ln.startswith("Runs of fitness (2) in this budget"))
    assert f": {left} of {len(steps)} left the tag-at-once optimum" in line
    assert ("mean episode lengths" in line) == (0 < left < len(steps))


def test_beam_population_line_compares_the_intervals(smoke: Path) -> None:
    """A sonar-beam variant's populations beside its experiment's: the mean last-generation success
    of each, and whether their 95% intervals overlap, computed from the histories."""
    md = (smoke / report.REPORT_FILE).read_text()
    base, var = (stats.Estimate.of(_last(smoke, e, "success_pct")) for e in ("A2", SMOKE_BEAM))
    word = {True: "overlap", False: "do not overlap"}[base.overlaps(var)]
    want = (
        f"- {SMOKE_BEAM} against A2 (populations: the last generation's success, Variants section): "
        f"{base.mean:.1f} → {var.mean:.1f}%; the 95% intervals {word}."
    )
    assert want in md.splitlines()


def test_largest_shift_line_carries_each_kinds_shift(smoke: Path) -> None:
    """The smoke sweep's line on the kinds of variant of A: each kind's shift of the populations'
    success from A2's, from the histories (which kind it names: the next test, by hand)."""
    md = (smoke / report.REPORT_FILE).read_text()
    a2 = np.mean(_last(smoke, "A2", "success_pct"))
    line = next(
        ln
        for ln in md.splitlines()
        if ln.startswith(
            (
                "- Of the kinds of variant of A1, A2, A3, A4 and A5",
                "- The kinds of variant of A1, A2, A3, A4 and A5",
            )
        )
    )
    for kind in ("-sonar-beam", "-evader-clearance"):
        assert f"{np.mean(_last(smoke, f'A2{kind}', 'success_pct')) - a2:+.1f}" in line, kind


def test_largest_shift_line_by_hand() -> None:
    """The kind of variant whose populations' success moved most from their experiments', on
    average over the experiments it was run for; a tie at the printed digits names none, and a
    single kind gives no line (there is nothing to compare)."""
    from evolve.study.sections import wall

    def rec(name: str, success: float) -> runs.RunRecord:
        return runs.RunRecord(name, 0, Path("."), None, [{"success_pct": success}], True)

    got = {
        "A2": [rec("A2", 50.0)],
        "A5": [rec("A5", 60.0)],
        "A2-sonar-beam": [rec("A2-sonar-beam", 55.0)],
        "A2-evader-clearance": [rec("A2-evader-clearance", 70.0)],
        "A5-evader-clearance": [rec("A5-evader-clearance", 90.0)],
    }
    assert wall._largest_shift_line(got) == (
        "- Of the kinds of variant of A1, A2, A3, A4 and A5 with runs here, '-evader-clearance' moves the last "
        "generation's success most: +25.0 points on average over 2 experiment(s); '-sonar-beam' +5.0 over 1."
    )
    got["A2-sonar-beam"] = [rec("A2-sonar-beam", 25.0)]  # -25: as far, the other way
    assert wall._largest_shift_line(got) == (
        "- The kinds of variant of A1, A2, A3, A4 and A5 with runs here move the last generation's success by as "
        "much: '-evader-clearance' +25.0 over 2, '-sonar-beam' -25.0 over 1 (points on average over the "
        "experiments)."
    )
    del got["A2-sonar-beam"]
    assert wall._largest_shift_line(got) is None


def test_population_readings_script(smoke: Path, capsys: pytest.CaptureFixture) -> None:
    """scripts/population_readings.py: A2's line is the mean over its runs of the readings of each
    run's last checkpointed population on fresh blocks."""
    import importlib.util

    spec = importlib.util.spec_from_file_location(
        "population_readings", Path(__file__).resolve().parents[1] / "scripts" / "population_readings.py"
    )
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    assert mod.main([str(smoke), "--blocks", "2"]) == 0
    line = next(ln for ln in capsys.readouterr().out.splitlines() if ln.startswith("A2 "))
    assert line.startswith("A2 (n = 2): [paper 107] mean-1 ")
    per_run = [mod.run_readings(smoke / "A2" / f"s{s}", 2) for s in (0, 1)]
    vals = [r["alpha_all_tests_m"] for r in per_run]
    assert f"mean-2 {np.mean(vals):.2f}," in line


def test_rising_tag_variant_writes_its_trigger_into_best_npz(smoke: Path) -> None:
    """best.npz of a rising-tag run says so, so that the swarm and mav-gs replay fly it as
    evolution did; replaying a training test gives the fitness the run recorded."""
    from autopilot.genome_file import load_genome

    md = (smoke / report.REPORT_FILE).read_text()
    assert any(
        line.startswith(
            f"| {SMOKE_RISING} | B-fixed | fitness.beta_of: 'capturer' → 'closest_tag'; "
            "network.tag_trigger: 'level' → 'rising' |"
        )
        for line in md.splitlines()
    )
    for s in (0, 1):
        assert load_genome(smoke / SMOKE_RISING / f"s{s}" / rd.BEST_FILE).tag_trigger == "rising"
        assert load_genome(smoke / "B-fixed" / f"s{s}" / rd.BEST_FILE).tag_trigger == "level"
    src = resolve_replay(smoke / SMOKE_RISING / "s0", 2, 0)
    assert src.tag_trigger == "rising"
    last = rd.read_history(smoke / SMOKE_RISING / "s0" / rd.HISTORY_FILE)[-1]
    assert src.fitness == last["fitness_max"]


def test_index_lists_each_budget_with_its_finished_runs(smoke: Path) -> None:
    index = (smoke.parent / report.REPORT_FILE).read_text()
    row = next(line for line in index.splitlines() if line.startswith("| smoke |"))
    assert "[smoke/REPRODUCTION.md](smoke/REPRODUCTION.md)" in row
    for exp in SMOKE_EXPERIMENTS:
        assert f"{exp} 2" in row


def test_curves_in_reproduction_rrd(smoke: Path) -> None:
    from rerun.chunk import RrdReader

    batches: dict[str, list] = {}
    for chunk in RrdReader(smoke / "reproduction.rrd").stream():
        if not chunk.is_static:
            batches.setdefault(chunk.entity_path, []).append(chunk.to_record_batch())
    for exp in SMOKE_EXPERIMENTS:
        got = batches[f"/reproduction/{exp}/runs/s1/fitness_max"]
        gens = [g for b in got for g in b.column("generation").to_pylist()]
        vals = [v[0] for b in got for v in b.column("Scalars:scalars").to_pylist()]
        want = [r["fitness_max"] for r in rd.read_history(smoke / exp / "s1" / rd.HISTORY_FILE)]
        assert [v for _, v in sorted(zip(gens, vals))] == pytest.approx(want)
        assert f"/reproduction/{exp}/mean/success_pct" in batches


def test_statistics() -> None:
    one = stats.Estimate.of([42.0])
    assert one.text() == "42.00 (n=1, no CI)" and one.contains(42.0) is None
    e = stats.Estimate.of([1.0, 2.0, 3.0, 4.0])
    assert e.mean == 2.5 and e.half == pytest.approx(3.182 * np.std([1, 2, 3, 4], ddof=1) / 2)
    assert stats.t975(40) == pytest.approx(2.021, abs=1e-3)
    assert stats.t975(120) == pytest.approx(1.980, abs=1e-3)


def test_fresh_seeds_are_not_evolution_seeds() -> None:
    fresh = set(summary.fresh_seeds(0, 4, 200).ravel().tolist())
    used = {int(s) for g in range(300) for r in range(10) for s in episode_seeds(r, g, 4)}
    assert len(fresh) == 200 and not fresh & used
    inside = summary.fresh_seeds(3, 12, 200) % 2 == 0  # same inside/outside split as evolution
    assert inside[:, :6].all() and not inside[:, 6:].any()


def test_changed_config_is_refused(smoke: Path) -> None:
    with pytest.raises(sweep.SweepError, match="different config"):
        sweep.plan_sweep(["A2"], 1, "smoke", smoke.parent, generations=5)


NAMES = ["prelim-downtown", "B-evader"]


@pytest.fixture(scope="module")
def local_sweep(tmp_path_factory: pytest.TempPathFactory) -> list[sweep.RunSpec]:
    """The reference: in this process, numba on every thread."""
    specs = sweep.plan_sweep(NAMES, 2, "smoke", tmp_path_factory.mktemp("local"), generations=4)
    res = sweep.run_local(specs, fresh_episodes=8)
    assert not res.failed, res.results
    return specs


def _same_files(a_specs: list[sweep.RunSpec], b_specs: list[sweep.RunSpec]) -> None:
    for a, b in zip(a_specs, b_specs):
        for name in (rd.HISTORY_FILE, rd.BEST_FILE, summary.SUMMARY_FILE):
            assert (a.run_dir / name).read_bytes() == (b.run_dir / name).read_bytes(), (a.label, name)


def test_process_pool_gives_identical_history(local_sweep: list[sweep.RunSpec], tmp_path: Path) -> None:
    specs = sweep.plan_sweep(NAMES, 2, "smoke", tmp_path, generations=4)
    res = sweep.run_local(specs, processes=2, fresh_episodes=8)
    assert not res.failed, res.results
    _same_files(local_sweep, specs)
    # A sweep handed no recorder factory records nothing (the CLI's smoke sweep above records).
    assert not any((sp.run_dir / rd.RECORDING_FILE).exists() for sp in [*specs, *local_sweep])


def test_local_and_ray_give_identical_history(local_sweep: list[sweep.RunSpec], tmp_path: Path) -> None:
    from evolve.study import sweep_ray

    if not sweep_ray.ray_available():
        pytest.skip("Ray is not installed here (optional extra: pip install -e '.[ray]')")
    import ray  # noqa: F401 - imported before the session on purpose: Ray reads its cluster switch at import

    specs = sweep.plan_sweep(NAMES, 2, "smoke", tmp_path, generations=4)
    with sweep_ray.ray_session():  # the sweep's own default: a local 2-CPU loopback-only instance
        res = sweep_ray.run_ray(specs, fresh_episodes=8)
        bound = _bound_addresses(_descendants(os.getpid())) if Path("/proc/net/tcp").exists() else None
    assert not res.failed, res.results
    if bound is not None:  # every socket Ray's processes listen on or bind is on the loopback interface
        assert bound, "found no Ray sockets to check"
        assert all(ip.is_loopback for ip in bound), sorted(map(str, bound))
    assert {r["status"] for r in res.results} == {"finished"}
    _same_files(local_sweep, specs)


def _descendants(pid: int) -> set[int]:
    """``pid``'s child processes, their children, ... (Linux /proc)."""
    parent: dict[int, int] = {}
    for p in Path("/proc").iterdir():
        if p.name.isdigit():
            try:
                stat = (p / "stat").read_text()
            except OSError:
                continue
            parent[int(p.name)] = int(stat.rsplit(")", 1)[1].split()[1])
    out, frontier = set(), {pid}
    while frontier:
        frontier = {c for c, pp in parent.items() if pp in frontier} - out
        out |= frontier
    return out


def _bound_addresses(pids: set[int]) -> list:
    """Local addresses of the TCP listening and UDP sockets that ``pids`` hold (/proc/net)."""
    import ipaddress

    inodes = set()
    for pid in pids:
        try:
            for fd in Path(f"/proc/{pid}/fd").iterdir():
                target = os.readlink(fd)
                if target.startswith("socket:["):
                    inodes.add(target[8:-1])
        except OSError:
            continue
    out = []
    for name, wanted in (("tcp", "0A"), ("tcp6", "0A"), ("udp", None), ("udp6", None)):
        try:
            lines = Path(f"/proc/net/{name}").read_text().splitlines()[1:]
        except OSError:
            continue
        for line in lines:
            f = line.split()
            if f[9] not in inodes or (wanted is not None and f[3] != wanted):
                continue
            hexaddr = f[1].split(":")[0]
            raw = b"".join(bytes.fromhex(hexaddr[i : i + 8])[::-1] for i in range(0, len(hexaddr), 8))
            ip = ipaddress.ip_address(raw)
            out.append(ip.ipv4_mapped or ip if ip.version == 6 else ip)
    return out


def _files(d: Path) -> dict[str, tuple[int, bytes]]:
    out = {}
    for p in sorted(d.rglob("*")):
        if p.is_file() and not p.name.startswith("."):
            out[str(p.relative_to(d))] = (p.stat().st_mtime_ns, p.read_bytes())
    return out


def _locked(d: Path) -> bool:
    try:
        fh = open(d / rd.LOCK_FILE, "a+")  # noqa: SIM115
    except OSError:
        return False
    try:
        fcntl.flock(fh.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        return True
    finally:
        fh.close()
    return False


def test_killed_sweep_resumes_without_redoing_finished_runs(tmp_path: Path) -> None:
    runs = 4
    cmd = [
        sys.executable,
        "-m",
        "ground_station.cli",
        "reproduce",
        "--budget",
        "smoke",
        "--generations",
        "120",
        "--runs",
        str(runs),
        "--experiments",
        "prelim-downtown",
        "--out",
        str(tmp_path),
        "--processes",
        "2",
        "--quiet",
        "--no-report",
        "--fresh-episodes",
        "8",
    ]
    dirs = [tmp_path / "smoke" / "prelim-downtown" / f"s{s}" for s in range(runs)]

    def rows(d: Path) -> int:
        try:
            return len(rd.read_history(d / rd.HISTORY_FILE))
        except (OSError, ValueError, StopIteration):
            return 0

    # The sweep runs in slices of a few milliseconds (SIGCONT ... SIGSTOP to its process group)
    # and is looked at between them, so it cannot get from "one run finished and one mid-way" to
    # "all done" unseen, however fast the machine: a run takes 120 generations.
    proc = subprocess.Popen(
        cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True
    )
    deadline = time.monotonic() + TIMEOUT_S
    try:
        while True:
            os.killpg(proc.pid, signal.SIGSTOP)
            finished = [d for d in dirs if rd.is_finished(d) and (d / summary.SUMMARY_FILE).is_file()]
            midway = [d for d in dirs if not rd.is_finished(d) and 1 <= rows(d) < 120]
            if finished and midway:
                break
            assert proc.poll() is None, (
                f"the sweep ended before it was seen mid-way: {proc.communicate()[1][-2000:]}"
            )
            assert time.monotonic() < deadline, "timed out waiting for a finished run and one mid-way"
            os.killpg(proc.pid, signal.SIGCONT)
            time.sleep(0.003)
        os.kill(proc.pid, signal.SIGKILL)  # the sweep itself dies in the state just seen
        try:  # its stopped workers wake to their parent-death signal (and let go of its pipes)
            os.killpg(proc.pid, signal.SIGCONT)
        except ProcessLookupError:
            pass  # none left
        proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(timeout=30)
    # The workers die with the sweep (no orphan keeps writing or holding a run's lock).
    deadline = time.monotonic() + 20
    while any(_locked(d) for d in dirs if d.is_dir()):
        assert time.monotonic() < deadline, "a sweep worker outlived the killed sweep"
        time.sleep(0.05)
    before = {d.name: _files(d) for d in finished}
    again = subprocess.run(cmd, capture_output=True, text=True, timeout=TIMEOUT_S)
    assert again.returncode == 0, again.stderr[-2000:]
    m = re.search(r"\((\d+) already finished\)", again.stderr)
    assert m and int(m.group(1)) >= len(finished)
    for d in finished:
        assert _files(d) == before[d.name], f"{d.name}: a finished run was touched"
    for d in dirs:
        assert rd.is_finished(d) and rows(d) == 120


def test_code_version_ignores_results_but_not_code(tmp_path: Path) -> None:
    """sweeps.jsonl records whether the code differed from its commit; results written by the sweep
    itself (tracked run files, sweeps.jsonl) must not count."""
    root = Path(sweep.__file__).resolve().parents[2]
    if not (root / ".git").exists():
        pytest.skip("not a git checkout")
    clone = tmp_path / "clone"
    subprocess.run(["git", "clone", "-q", "--shared", str(root), str(clone)], check=True, timeout=120)

    def version() -> dict:
        return sweep.code_version(clone)

    head = subprocess.run(
        ["git", "rev-parse", "HEAD"], cwd=clone, capture_output=True, text=True, check=True
    ).stdout.strip()
    assert version() == {"git_commit": head, "tracked_changes": False, "changes_scope": "code"}
    tracked_results = subprocess.run(
        ["git", "ls-files", "results"], cwd=clone, capture_output=True, text=True, check=True
    ).stdout.split()
    if tracked_results:
        with open(clone / tracked_results[0], "a") as f:
            f.write("\n")
        assert version()["tracked_changes"] is False
    with open(clone / "evolve" / "fitness.py", "a") as f:
        f.write("\n# changed\n")
    assert version()["tracked_changes"] is True


def test_code_line_tells_code_changes_from_old_dirty_entries(tmp_path: Path) -> None:
    import json

    entries = [
        {"git_commit": "a" * 40, "tracked_changes": False, "changes_scope": "code"},
        {"git_commit": "b" * 40, "tracked_changes": True},  # before CODE_PATHS: any tracked file
        {"git_commit": "c" * 40, "tracked_changes": False, "changes_scope": "code"},
        {"git_commit": "c" * 40, "tracked_changes": True, "changes_scope": "code"},
    ]
    (tmp_path / "sweeps.jsonl").write_text("".join(json.dumps(e) + "\n" for e in entries))
    [line] = header.code_lines(tmp_path)
    assert f"`{'a' * 12}`, " in line
    assert f"`{'b' * 12}` (tracked files differed: results or code, not recorded which)" in line
    assert f"`{'c' * 12}` (with uncommitted code changes)" in line
