"""Whole runs with the library optimizers: resume after kill -9 byte-identical, learning on
prelim-plain, and the comparison harness (bench/optimizers.py) at a smoke budget.

The kill test drives ``mav-gs evolve`` as tests/test_resume.py does for the GA (polling the run
directory, never sleeps standing for events), against an uninterrupted in-process run.
"""

from __future__ import annotations

import signal
import sys
from pathlib import Path

import numpy as np
import pytest

from evolve import run_dir as rd
from evolve.config import load_experiment, to_toml, with_overrides
from evolve.optimizer_params import OPTIMIZER_EXTRAS
from evolve.trainer import Trainer
from tests.test_resume import TIMEOUT_S, finish, history_rows, start, wait_until

ROOT = Path(__file__).resolve().parents[1]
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


@pytest.mark.parametrize("name", list(FILES))
def test_kill_9_then_resume_is_byte_identical(name, tmp_path):
    """Killed between two checkpoints (generation 10 written, 13+ rows appended), resumed: the
    history, best team and config end byte-identical to an uninterrupted run."""
    cfg = with_overrides(
        shipped(name), name="small", generations=24, tests=2, checkpoint_every=5, flights_every=0
    )
    ref = tmp_path / "ref"
    Trainer(cfg, 5, ref, handle_sigint=False).run()
    toml = tmp_path / "small.toml"
    toml.write_text(to_toml(cfg))
    out = tmp_path / "run"
    proc = start(toml, out, "--seed", "5")
    wait_until(proc, lambda: history_rows(out) >= 13, "13 history rows")
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=TIMEOUT_S)
    rows, ckpt = history_rows(out), rd.checkpoint_generations(out)[-1]
    assert rows < 24 and ckpt < rows, (rows, ckpt)  # killed mid-run, with rows to recompute
    code, _, err = finish(start(toml, out, "--resume"))
    assert code == 0, err
    for f in (rd.HISTORY_FILE, rd.BEST_FILE, rd.CONFIG_FILE):
        assert (out / f).read_bytes() == (ref / f).read_bytes(), f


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
