"""``mav-gs runs`` and ``mav-gs runs compare`` on run directories of real (tiny) evolution runs,
the evolution.rrd those runs write (one entity per quantity, success in %), and the name of a
flight replayed from one of them.

The runs: prelim-plain at population 20 (best 4 make 5 copies), 2 tests, 4 generations, seeds 4
and 5 finished by ``mav-gs evolve`` (measured when written: seed 5's population success reaches
7.5 %, its best team's 100 %; most seeds stay at 0 this early); seed 2 stopped after 2 generations
as a Ctrl-C stops it (status interrupted); seed 3 a copy of seed 4 whose run.json says running
with nobody holding its lock (killed: unfinished)."""

from __future__ import annotations

import fcntl
import json
import math
import shutil
import struct
import zlib
from collections import defaultdict
from pathlib import Path

import pytest

from evolve import run_dir as rd
from evolve.config import load_experiment, with_overrides
from evolve.trainer import Trainer
from ground_station.cli import main
from ground_station.runs_cmd import compare_runs, comparison_panels, list_runs, read_run, write_comparison_png

GENERATIONS = 4
SETS = ("population=20", "parents=4", "copies=5", "tests=2", "flights_every=2")


def mav_gs(capsys, *args: str) -> tuple[int, str, str]:
    capsys.readouterr()
    rc = main(list(args))
    out, err = capsys.readouterr()
    return rc, out, err


@pytest.fixture(scope="module")
def runs(tmp_path_factory) -> Path:
    base = tmp_path_factory.mktemp("runs")
    for seed in (4, 5):
        argv = ["evolve", "--experiment", "prelim-plain", "--seed", str(seed), "--quiet"]
        argv += ["--generations", str(GENERATIONS)]
        argv += [w for s in SETS for w in ("--set", s)]
        assert main([*argv, "--out", str(base / "runs" / f"prelim-plain-s{seed}")]) == 0
    cfg = with_overrides(
        load_experiment("prelim-plain"), population=20, parents=4, copies=5, tests=2, generations=GENERATIONS
    )
    result = Trainer(
        cfg, 2, base / "runs" / "nested" / "prelim-plain-s2", handle_sigint=False, stop_after=2
    ).run()
    assert result.interrupted
    killed = base / "runs" / "prelim-plain-s3"
    shutil.copytree(base / "runs" / "prelim-plain-s4", killed)
    meta = json.loads((killed / rd.RUN_FILE).read_text())
    meta.update(status=rd.STATUS_RUNNING, run_seed=3)
    (killed / rd.RUN_FILE).write_text(json.dumps(meta))
    (base / "runs" / "notes").mkdir()  # not a run: skipped
    return base


def test_runs_lists_each_run_with_its_fields(runs, capsys, monkeypatch):
    monkeypatch.chdir(runs)  # default folders: runs/ (and results/, absent here)
    rc, out, err = mav_gs(capsys, "runs", "--json")
    assert rc == 0, err
    listed = {r["path"]: r for r in json.loads(out)}
    assert list(listed) == [
        "runs/nested/prelim-plain-s2",
        "runs/prelim-plain-s3",
        "runs/prelim-plain-s4",
        "runs/prelim-plain-s5",
    ]
    for seed in (4, 5):
        r = listed[f"runs/prelim-plain-s{seed}"]
        rows = rd.read_history(runs / r["path"] / rd.HISTORY_FILE)
        best = max(range(GENERATIONS), key=lambda g: (rows[g]["fitness_max"], -g))
        assert r == {
            "path": f"runs/prelim-plain-s{seed}",
            "experiment": "prelim-plain",
            "seed": seed,
            "generations_done": GENERATIONS,
            "generations_planned": GENERATIONS,
            "final_success_pct": rows[-1]["success_pct"],
            "best_fitness": rows[best]["fitness_max"],
            "best_fitness_generation": best,
            "fresh_success_pct": None,  # no summary.json outside a study
            "status": "finished",
        }
    assert listed["runs/nested/prelim-plain-s2"]["status"] == "interrupted"
    assert listed["runs/nested/prelim-plain-s2"]["generations_done"] == 2
    assert listed["runs/prelim-plain-s3"]["status"] == "unfinished"
    with open(runs / "runs" / "prelim-plain-s3" / rd.LOCK_FILE, "a+") as lock:  # as mav-gs evolve holds it
        fcntl.flock(lock.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        assert read_run(Path("runs/prelim-plain-s3")).status == "running"

    # The table: a header and one aligned row per run.
    rc, out, _ = mav_gs(capsys, "runs", "runs")
    lines = out.splitlines()
    assert rc == 0 and lines[0].split()[:4] == ["run", "experiment", "seed", "generations"]
    assert len(lines) == 1 + 4
    assert {len(line.split()) for line in lines[1:]} == {9}
    s0 = next(line for line in lines if line.startswith("runs/prelim-plain-s4 "))
    assert s0.split()[3] == f"{GENERATIONS}/{GENERATIONS}" and s0.endswith("finished")
    assert lines[1].index("interrupted") == s0.index("finished")  # the status column lines up


def test_runs_refuses_a_missing_folder_and_compare_options(runs, capsys):
    rc, _, err = mav_gs(capsys, "runs", str(runs / "nope"))
    assert rc == 2 and err.strip() == f"mav-gs: error: runs: no such folder: {runs / 'nope'}"
    rc, _, err = mav_gs(capsys, "runs", str(runs), "--out", "x.png")
    assert rc == 2 and "--out and --quantity belong to `mav-gs runs compare" in err
    rc, _, err = mav_gs(capsys, "runs", "compare", str(runs / "runs" / "notes"))
    assert rc == 2 and "no run directory" in err
    rc, _, err = mav_gs(capsys, "runs", "compare", str(runs / "runs"), "--out", str(runs / "plot.jpg"))
    assert rc == 2 and "give a .png file name" in err
    assert list_runs([runs / "runs" / "notes"]) == []


def test_runs_compare_prints_and_plots_one_line_per_run(runs, capsys, tmp_path):
    a, b = runs / "runs" / "prelim-plain-s5", runs / "runs" / "prelim-plain-s4"
    png = tmp_path / "cmp.png"
    rc, out, err = mav_gs(
        capsys, "runs", "compare", str(a), str(b), "--quantity", "success", "--out", str(png)
    )
    assert rc == 0, err
    lines = out.splitlines()
    assert lines[0].split() == ["run", "quantity", "generations", "final", "best", "best", "at", "gen"]
    rows_a = rd.read_history(a / rd.HISTORY_FILE)
    best_a = max(r["success_pct"] for r in rows_a)
    assert lines[1].split() == [
        "prelim-plain",
        "s5",
        "success",
        str(GENERATIONS),
        f"{rows_a[-1]['success_pct']:.2f}",
        f"{best_a:.2f}",
        str(next(r["generation"] for r in rows_a if r["success_pct"] == best_a)),
    ]
    assert lines[2].startswith("prelim-plain s4 ") and lines[-1] == f"plotted {png}"

    rc, out, _ = mav_gs(capsys, "runs", "compare", str(a), "--quantity", "tag-distance", "--json")
    (curve,) = json.loads(out)["tag-distance"]
    dist = [r["tag_distance_mean_m"] for r in rows_a]
    finite = [d for d in dist if math.isfinite(d)]  # NaN: nobody tagged in that generation
    assert finite and curve["label"] == "prelim-plain s5"
    assert curve["best"] == min(finite) and curve["best_generation"] == dist.index(
        min(finite)
    )  # lower is better
    assert curve["values"] == [d if math.isfinite(d) else None for d in dist]

    # A valid PNG (signature, IHDR size, CRC), nothing else left beside it.
    data = png.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    length, kind = struct.unpack(">I4s", data[8:16])
    assert kind == b"IHDR" and length == 13
    width, height = struct.unpack(">II", data[16:24])
    assert (width, height) == (960, 30 + 380)  # a title and one panel
    assert struct.unpack(">I", data[29:33])[0] == zlib.crc32(data[12:29])
    assert [p.name for p in tmp_path.iterdir()] == ["cmp.png"]

    # The data drawn: one panel per quantity, one line per run, success in %.
    comp = compare_runs([runs / "runs"], ["fitness", "success"])  # a folder stands for its runs
    assert [c.label for c in comp.curves["success"]] == [
        "prelim-plain s2",
        "prelim-plain s3",
        "prelim-plain s4",
        "prelim-plain s5",
    ]
    panels = write_comparison_png(tmp_path / "all.png", comp)
    assert [p.ylabel for p in panels] == ["fitness", "%"]
    assert [len(p.series) for p in panels] == [4, 4]
    s0 = comp.curves["success"][3]
    assert s0.values == [r["success_pct"] for r in rows_a] and s0.generations == list(range(GENERATIONS))
    assert any(v > 1.0 for c in comp.curves["success"] for v in c.values)  # %, not a fraction
    assert len(comparison_panels(compare_runs([a], ["hit"]))) == 0  # not cooperative: no hit %


def test_evolution_rrd_has_one_entity_per_quantity_and_success_in_percent(runs):
    from rerun.chunk import RrdReader

    run = runs / "runs" / "prelim-plain-s5"
    rows = rd.read_history(run / rd.HISTORY_FILE)
    reader = RrdReader(run / rd.RECORDING_FILE)
    assert [r.application_id for r in reader.recordings()] == ["mavswarm evolution prelim-plain-s5"]
    values: dict[str, dict[int, float]] = defaultdict(dict)
    flights = set()
    for chunk in reader.stream():
        path = chunk.entity_path
        if path.startswith("/evolution/") and not chunk.is_static:
            batch = chunk.to_record_batch()
            for g, v in zip(
                batch.column("generation").to_pylist(), batch.column("Scalars:scalars").to_pylist()
            ):
                values[path][g] = v[0]
        elif path.startswith("/flights/"):
            flights.add(path.split("/")[2])
    assert set(values) == {
        "/evolution/fitness/fitness_max",
        "/evolution/fitness/fitness_mean",
        "/evolution/fitness/fitness_best_so_far",
        "/evolution/percent_of_tests/success_pct",
        "/evolution/percent_of_tests/best_team_success_pct",
        "/evolution/distance_m/tag_distance_mean_m",
        "/evolution/distance_m/tag_distance_min_m",
        "/evolution/steps/steps_mean",
        "/evolution/agent_steps/agent_steps",
    }  # no best_team: an index is not a quantity
    success = values["/evolution/percent_of_tests/success_pct"]
    assert success == {g: r["success_pct"] for g, r in enumerate(rows)}  # % as history.csv has it
    best_team = values["/evolution/percent_of_tests/best_team_success_pct"]
    assert best_team == {g: r["best_team_success_pct"] for g, r in enumerate(rows)}
    assert all(0.0 <= v <= 100.0 for v in (*success.values(), *best_team.values()))
    assert max(best_team.values()) == 100.0  # a team that captured on both tests: 100, not 1
    assert flights == {"gen_00000", "gen_00002", "gen_00003"}  # flights_every 2, and the last


def test_a_replayed_flight_is_named_after_its_run_and_seed(runs, capsys, tmp_path):
    from rerun.chunk import RrdReader

    best = runs / "runs" / "prelim-plain-s5" / rd.BEST_FILE
    rc, _, err = mav_gs(
        capsys, "replay", str(best), "--map", "plain", "--seed", "7", "--record", str(tmp_path / "a")
    )
    assert rc == 0, err
    reader = RrdReader(tmp_path / "a" / "flight.rrd")
    name = f"prelim-plain-s5 gen {GENERATIONS - 1} seed 7 on plain"
    assert [r.application_id for r in reader.recordings()] == [f"mavswarm flight {name}"]
    (props,) = [c for c in reader.stream() if c.entity_path == "/__properties"]
    assert props.to_record_batch().column("RecordingInfo:name").to_pylist() == [[name]]
    assert reader.recordings()[0].recording_id.startswith("prelim-plain-s5-gen-3-seed-7-on-plain-")
