"""Whole runs with the library optimizers: a crash between checkpoints and a kill -9 each resumed
byte-identical, learning on prelim-plain, and the comparison harness (bench/optimizers.py) at a
smoke budget.

The kill test drives ``mav-gs evolve`` as tests/test_resume.py does for the GA (polling the run
directory, never sleeps standing for events), against an uninterrupted in-process run; the
crash test runs every optimizer in-process, as test_resume's crash test does the GA's.
"""

from __future__ import annotations

import signal
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from evolve import run_dir as rd
from evolve.config import load_experiment, to_toml, with_overrides
from evolve.optimizer_params import OPTIMIZER_EXTRAS
from evolve.trainer import Trainer
from tests.test_resume import TIMEOUT_S, history_rows, start

ROOT = Path(__file__).resolve().parents[1]
START_TIMEOUT_S = 300.0  # a cold process with pyribs on a loaded 2-core machine
FILES = {
    "cma_es": "prelim-plain-cma-es",
    "sep_cma_es": "prelim-plain-sep-cma-es",
    "openai_es": "prelim-plain-openai-es",
    "cma_me": "prelim-plain-cma-me",
}


def shipped(name: str):
    if OPTIMIZER_EXTRAS.get(name) == "qd":
        pytest.importorskip("ribs")
    return load_experiment(FILES[name])


def small(name: str):
    return with_overrides(
        shipped(name), name="small", generations=24, tests=2, checkpoint_every=5, flights_every=0
    )


def assert_same_results(a: Path, b: Path) -> None:
    for f in (rd.HISTORY_FILE, rd.BEST_FILE, rd.CONFIG_FILE):
        assert (a / f).read_bytes() == (b / f).read_bytes(), f


class Crash(Exception):
    pass


def crash_at(generation: int):
    def hook(result):
        if result.generation == generation:
            raise Crash

    return hook


@pytest.mark.parametrize("name", list(FILES))
def test_crash_between_checkpoints_then_resume_is_byte_identical(name, tmp_path):
    """A run that dies after generation 13 (checkpoints 5 and 10 written) and is resumed in a fresh
    Trainer ends byte-identical to an uninterrupted run: the library state in the checkpoint is
    complete."""
    cfg = small(name)
    Trainer(cfg, 5, tmp_path / "ref", handle_sigint=False).run()
    out = tmp_path / "run"
    with pytest.raises(Crash):
        Trainer(cfg, 5, out, handle_sigint=False, on_result=crash_at(13)).run()
    assert history_rows(out) == 14 and rd.checkpoint_generations(out) == [5, 10]
    res = Trainer(cfg, 5, out, resume=True, handle_sigint=False).run()
    assert res.finished and res.resumed_from == 10
    assert_same_results(tmp_path / "ref", out)


# A process start costs the import of the libraries' stacks (tens of seconds on a busy machine;
# cma_me adds pyribs' numba compilation): one kill test, through the CLI, of one library
# optimizer. Every optimizer's checkpoint is shown complete by the crash test above, and the
# CLI's kill path is the GA's (tests/test_resume.py).
@pytest.mark.parametrize("name", ["cma_es"])
def test_kill_9_then_resume_is_byte_identical(name, tmp_path):
    """``mav-gs evolve`` killed between two checkpoints (13+ rows, generation 10 the latest),
    then ``--resume``: history, best team and config byte-identical to an uninterrupted run."""
    cfg = small(name)
    ref = tmp_path / "ref"
    Trainer(cfg, 5, ref, handle_sigint=False).run()
    toml = tmp_path / "small.toml"
    toml.write_text(to_toml(cfg))
    out = tmp_path / "run"
    proc = start(toml, out, "--seed", "5")
    deadline = time.monotonic() + START_TIMEOUT_S
    while history_rows(out) < 13 and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.005)  # polling the run directory, not waiting out an event
    assert proc.poll() is None, proc.communicate()[1][-2000:]
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=TIMEOUT_S)
    rows, ckpt = history_rows(out), rd.checkpoint_generations(out)[-1]
    assert 13 <= rows < 24 and ckpt < rows, (rows, ckpt)  # killed mid-run, with rows to recompute
    resumed = start(toml, out, "--resume")
    _, err = resumed.communicate(timeout=START_TIMEOUT_S)
    assert resumed.returncode == 0, err
    assert_same_results(ref, out)


# Generations, and the success points the last five generations' population mean must gain over
# generation 0's. Measured when written (seed 1): see docs/optimizers.md, "Tests".
LEARN = {"cma_es": (40, 7.0), "sep_cma_es": (40, 15.0), "openai_es": (40, 40.0), "cma_me": (40, 25.0)}


@pytest.mark.parametrize("name", list(FILES))
def test_learns_on_prelim_plain(name, tmp_path):
    """The shipped prelim-plain file, run seed 1, a small budget: the population's success (mean
    of the last five generations) beats generation 0's by the margin of LEARN."""
    gens, margin = LEARN[name]
    cfg = with_overrides(shipped(name), generations=gens, checkpoint_every=0, flights_every=0)
    rows: list[dict] = []
    Trainer(cfg, 1, tmp_path / "run", handle_sigint=False, on_generation=lambda r, t: rows.append(r)).run()
    first = rows[0]["success_pct"]
    last5 = float(np.mean([r["success_pct"] for r in rows[-5:]]))
    assert last5 >= first + margin, (first, last5, [round(r["success_pct"]) for r in rows])


def test_comparison_harness_at_a_smoke_budget(tmp_path):
    """bench/optimizers.py runs every optimizer (and the GA) on an experiment at an equal episode
    budget and writes a report with one row per optimizer, the GA first."""
    sys.path.insert(0, str(ROOT / "bench"))
    try:
        import optimizers as bench_optimizers
    finally:
        sys.path.remove(str(ROOT / "bench"))
    names = ["ga", "sep_cma_es", "cma_es"]
    report = bench_optimizers.main(
        [
            "--out",
            str(tmp_path / "cmp"),
            "--experiments",
            "prelim-plain",
            "--optimizers",
            ",".join(names),
            "--runs",
            "2",
            "--episodes",
            "400",
            "--held-out",
            "20",
        ]
    )
    text = (tmp_path / "cmp" / "optimizers.md").read_text()
    assert report == text
    rows = [line for line in text.splitlines() if line.startswith("| ") and "prelim-plain" not in line]
    labels = [line.split("|")[1].strip() for line in rows[1:] if not line.startswith("| ---")]
    assert labels[: len(names)] == ["paper GA (baseline)", "sep_cma_es", "cma_es"]
    assert "Wilson" in text and "400 episodes" in text
    for name in names:
        runs = sorted((tmp_path / "cmp" / "prelim-plain" / name).iterdir())
        assert [r.name for r in runs] == ["s0", "s1"] and all(rd.is_finished(r) for r in runs)


def test_comparison_report_counts_runs_ended_at_tag_at_once():
    """The report's tag-at-once column counts, for fitness (2) only, the runs whose last generation's
    mean episode was shorter than docs/MODEL.md's TAG_AT_ONCE_STEPS; a run exactly at the threshold
    has left the optimum, as in the paper report's reading."""
    sys.path.insert(0, str(ROOT / "bench"))
    try:
        import optimizers as bench_optimizers
    finally:
        sys.path.remove(str(ROOT / "bench"))
    from evolve.study.readings import TAG_AT_ONCE_STEPS

    def run(steps: float) -> bench_optimizers.RunOutcome:
        return bench_optimizers.RunOutcome(None, 10.0, 5, 20, 1.0, steps)

    lengths = [1.0, TAG_AT_ONCE_STEPS - 0.5, float(TAG_AT_ONCE_STEPS), 900.0]
    results = {exp: {"ga": [run(s) for s in lengths]} for exp in ("B-fixed", "A2")}
    text = bench_optimizers.report(results, {"B-fixed": 4800, "A2": 800}, {"B-fixed": True, "A2": False})
    b_row, a_row = [line for line in text.splitlines() if line.startswith("| paper GA")]
    assert b_row.split("|")[6].strip() == "2 of 4"
    assert a_row.split("|")[6].strip() == "–"
