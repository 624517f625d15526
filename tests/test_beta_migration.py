"""The runs made before fitness (2) took the paper's beta: they read as the earlier reading, live
on as the ``-beta-closest`` variants (``evolve.run_dir.rename_experiment``, the one migration) and
still reproduce what they recorded."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from autopilot.genome_file import load_genome
from evolve import run_dir as rd
from evolve.config import load_experiment, to_toml, with_overrides
from evolve.seeds import episode_seeds
from evolve.study.sweep import budget_config
from evolve.trainer import Trainer, build_parts

RESULTS = Path(__file__).resolve().parent.parent / "results"


def test_a_committed_pre_change_b_run_reads_as_the_earlier_beta_and_reproduces_its_last_row():
    """B-fixed's seed-0 run at the paper budget, written before the key existed (no beta_of in its
    config.toml): it resolves to the closest tagger's beta, and its last generation's best team,
    flown again on that generation's tests, scores the recorded fitness_max and success; under
    the paper's reading the same flights score less (they would not have been this run)."""
    run = RESULTS / "paper" / "B-fixed-beta-closest" / "s0"
    text = (run / rd.CONFIG_FILE).read_text(encoding="utf-8")
    assert "beta_of" not in text
    cfg = rd.read_run_config(run)
    assert cfg.fitness.beta_of == "closest_tag"
    assert cfg == budget_config(load_experiment("B-fixed-beta-closest"), "paper")
    last = rd.read_history(run / rd.HISTORY_FILE)[-1]
    assert last["generation"] == cfg.budget.generations - 1
    gf = load_genome(run / rd.BEST_FILE)
    parts = build_parts(cfg, rd.run_seed_of(run))
    seeds = episode_seeds(rd.run_seed_of(run), int(last["generation"]), cfg.budget.tests)
    assert [int(s) for s in seeds] == gf.provenance["episode_seeds"]
    stats, _ = parts.evaluator.evaluate(gf.genome[None], seeds)
    f = parts.fitness_fn(stats, cfg.budget.tests)[0]
    assert f == pytest.approx(last["fitness_max"], rel=1e-12) and f == pytest.approx(gf.fitness, rel=1e-12)
    captured = 100.0 * np.mean(stats.target_state == 2)
    assert captured == pytest.approx(last["best_team_success_pct"], abs=1e-9)
    paper = build_parts(budget_config(load_experiment("B-fixed"), "paper"), 0).fitness_fn(
        stats, cfg.budget.tests
    )[0]
    assert paper < f


def _finished_run(tmp_path: Path, name: str, beta_of: str) -> tuple[Path, object]:
    cfg = with_overrides(
        load_experiment("B-fixed"),
        name=name,
        beta_of=beta_of,
        population=10,
        parents=2,
        copies=5,
        generations=2,
        tests=2,
        checkpoint_every=0,
        flights_every=0,
    )
    out = tmp_path / name / "s0"
    Trainer(cfg, 0, out, handle_sigint=False, recorder_factory=None).run()
    for g in rd.checkpoint_generations(out):  # committed results keep no checkpoints
        rd.checkpoint_path(out, g).unlink()
    return out, cfg


def test_rename_experiment_moves_a_run_under_the_variants_name_and_keeps_it_exact(tmp_path):
    src, old_cfg = _finished_run(tmp_path, "B-fixed", "closest_tag")
    history = (src / rd.HISTORY_FILE).read_bytes()
    genome = load_genome(src / rd.BEST_FILE).genome
    variant = with_overrides(old_cfg, name="B-fixed-beta-closest", description="the earlier reading")
    dest = rd.rename_experiment(src, tmp_path / "B-fixed-beta-closest" / "s0", variant)
    assert not src.exists() and not [p for p in dest.parent.iterdir() if p.name.startswith(".")]
    assert rd.read_run_config(dest) == variant and (dest / rd.CONFIG_FILE).read_text() == to_toml(variant)
    assert (dest / rd.HISTORY_FILE).read_bytes() == history
    gf = load_genome(dest / rd.BEST_FILE)
    np.testing.assert_array_equal(gf.genome, genome)
    assert gf.experiment == "B-fixed-beta-closest" and gf.provenance["experiment"] == "B-fixed-beta-closest"
    assert gf.provenance["config_sha256"] == rd.config_sha256(variant)
    assert rd.read_run_json(dest)["experiment"] == "B-fixed-beta-closest"


def test_rename_experiment_refuses_another_config_an_unfinished_run_and_an_existing_dest(tmp_path):
    src, old_cfg = _finished_run(tmp_path, "B-fixed", "closest_tag")
    paper = with_overrides(old_cfg, name="X", beta_of="capturer")
    with pytest.raises(rd.RunDirError, match="beta_of"):
        rd.rename_experiment(src, tmp_path / "X" / "s0", paper)
    same = with_overrides(old_cfg, name="Y")
    (tmp_path / "Y" / "s0").mkdir(parents=True)
    with pytest.raises(rd.RunDirError, match="already exists"):
        rd.rename_experiment(src, tmp_path / "Y" / "s0", same)
    (src / rd.CHECKPOINT_DIR).mkdir(exist_ok=True)
    (src / rd.CHECKPOINT_DIR / "gen-000001.npz").write_bytes(b"x")
    with pytest.raises(rd.RunDirError, match="finished run without checkpoints"):
        rd.rename_experiment(src, tmp_path / "Z" / "s0", with_overrides(old_cfg, name="Z"))
    assert (src / rd.CONFIG_FILE).is_file()  # nothing moved
