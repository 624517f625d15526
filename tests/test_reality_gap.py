"""The reality-gap study (``evolve.study.reality_gap``) and ``mav-gs reality-gap`` on a tiny
finished run of prelim-downtown that the test evolves (population 20, 2 tests, 2 generations):
the off level is the team's noiseless success on the same placements, flown independently; a
level is deterministic; the command writes its three files and never the run directory; bad
input and a Ctrl-C are one line and leave nothing behind."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from autopilot.genome_file import load_genome
from evolve import run_dir as rd
from evolve.config import load_experiment, with_overrides
from evolve.generation import build_parts
from evolve.study import reality_gap as gap
from evolve.study.stats import wilson
from evolve.trainer import Trainer
from ground_station import reality_gap_cmd
from ground_station.cli import main
from sitl.params import CAPTURED
from tests.conftest import tree_digests

SMALL = (
    gap.Impairment("gps_noise_m", "GPS noise σ", "m", (0.0, 20.0)),
    gap.Impairment("command_link_loss_p", "command link loss", "probability", (0.0, 0.6)),
)


@pytest.fixture(scope="module")
def run(tmp_path_factory) -> Path:
    cfg = with_overrides(
        load_experiment("prelim-downtown"), population=20, parents=4, copies=5, tests=2, generations=2
    )
    out = tmp_path_factory.mktemp("gap") / "prelim-downtown-s3"
    Trainer(cfg, 3, out, handle_sigint=False).run()
    assert (out / rd.BEST_FILE).is_file()
    return out


def test_the_off_level_is_the_noiseless_success_flown_independently(run):
    res = gap.fly_run(run, episodes=16, impairments=SMALL)
    cfg, seed = rd.read_run_config(run), rd.run_seed_of(run)
    ev = build_parts(cfg, seed).evaluator
    genome = load_genome(run / rd.BEST_FILE).genome[None, :]
    seeds = gap.gap_seeds(cfg.budget.tests, 16).ravel()
    stats, _ = ev.evaluate(genome, seeds)
    want = int(np.sum(stats.target_state == CAPTURED))
    assert res["episodes"] == seeds.size == 16
    assert res["noiseless"]["captured"] == want
    for imp in SMALL:
        off = res["points"][imp.key][0]
        assert off["level"] == 0 and off["captured"] == want and off["success_pct"] == 100.0 * want / 16


def test_a_level_is_deterministic_and_its_placements_the_same_for_every_run(run):
    a = gap.fly_run(run, episodes=16, impairments=SMALL)
    b = gap.fly_run(run, episodes=16, impairments=SMALL[::-1])
    assert a["points"] == b["points"]
    assert np.array_equal(gap.gap_seeds(2, 16), gap.gap_seeds(2, 16))
    s = gap.summarize([a, a], SMALL)["prelim-downtown"]["impairments"]["gps_noise_m"][1]
    k = a["points"]["gps_noise_m"][1]["captured"]
    assert s["captured"] == 2 * k and s["episodes"] == 32 and s["success_pct_t95_half"] == 0.0
    assert s["wilson95_pct"] == list(wilson(2 * k, 32))


def test_the_command_writes_its_three_files_and_leaves_the_run_as_it_was(run, tmp_path, capsys):
    before = tree_digests(run)
    out = tmp_path / "out"
    assert main(["reality-gap", str(run.parent), "--out", str(out), "--episodes", "2", "--quiet"]) == 0
    assert tree_digests(run) == before
    data = json.loads((out / "reality-gap.json").read_text())
    assert [r["path"] for r in data["runs"]] == [str(run)]
    assert data["provenance"]["command"].startswith("mav-gs reality-gap ")
    md = (out / "REALITY-GAP.md").read_text()
    for imp in gap.IMPAIRMENTS:
        assert f"(`{imp.key}`" in md
    assert (out / "reality-gap.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    (out / "REALITY-GAP.md").unlink()
    assert main(["reality-gap", "--out", str(out), "--render-only"]) == 0
    assert (out / "REALITY-GAP.md").read_text() == md  # the note is the data's, rebuilt alike


def test_bad_input_is_one_line_naming_the_path(run, tmp_path, capsys):
    empty = tmp_path / "empty"
    empty.mkdir()
    unfinished = tmp_path / "unfinished"
    unfinished.mkdir()
    (unfinished / rd.CONFIG_FILE).write_text((run / rd.CONFIG_FILE).read_text())
    for path, words in (
        (tmp_path / "nope", "no such run directory"),
        (empty, "no run directory below it"),
        (unfinished, "no best.npz"),
    ):
        capsys.readouterr()
        assert main(["reality-gap", str(path), "--out", str(tmp_path / "o")]) == 2
        err = capsys.readouterr().err.strip()
        assert err.count("\n") == 0 and str(path) in err and words in err
    assert main(["reality-gap", str(run), "--out", str(tmp_path / "o"), "--episodes", "0"]) == 2
    assert "--episodes" in capsys.readouterr().err
    assert main(["reality-gap", "--out", str(tmp_path / "o"), "--render-only"]) == 2
    assert str(tmp_path / "o" / "reality-gap.json") in capsys.readouterr().err
    assert not (tmp_path / "o").exists()


def test_ctrl_c_is_one_line_and_writes_nothing(run, tmp_path, capsys, monkeypatch):
    def interrupt(done, total, text):
        raise KeyboardInterrupt

    monkeypatch.setattr(reality_gap_cmd, "_progress", interrupt)
    capsys.readouterr()
    assert main(["reality-gap", str(run), "--out", str(tmp_path / "o"), "--episodes", "2"]) == 130
    assert capsys.readouterr().err.strip() == "mav-gs: interrupted"
    assert not (tmp_path / "o").exists()
