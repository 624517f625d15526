"""scripts/evolved_impaired.py on tiny runs the test evolves (prelim-downtown and its shipped
variant prelim-downtown-impaired, two seeds each, population 20, 2 tests, 2 generations), whose
best.npz the test replaces by hand-built homing nets (``conftest.homing_genome``) that capture: the
impaired world is the keys where the variant's config.toml differs from the base's; each run's
figure in each world is what its team scores on the transfer placements in that world, computed
here without the script; the gap is the per-run change; --render-only rebuilds the same table; a
variant that differs in a key that is not an impairment, or a missing transfer, is refused with a
message naming the file."""

from __future__ import annotations

import importlib.util
import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from autopilot.genome_file import load_genome
from evolve import run_dir as rd
from evolve.config import load_experiment, with_overrides
from evolve.generation import build_parts
from evolve.study.transfer import transfer_seeds
from evolve.trainer import Trainer
from maps.loader import load_map
from sitl.params import CAPTURED
from tests.conftest import homing_genome, save_test_genome

REPO = Path(__file__).resolve().parents[1]
EXP = "prelim-downtown"
VARIANT = EXP + "-impaired"
EPISODES = 32
DOWNTOWN = load_map("downtown")
TINY = dict(population=20, parents=4, copies=5, tests=2, generations=2)


def _script():
    spec = importlib.util.spec_from_file_location(
        "evolved_impaired", REPO / "scripts" / "evolved_impaired.py"
    )
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.fixture(scope="module")
def made(tmp_path_factory) -> tuple[Path, Path, dict]:
    """(results folder of the four tiny runs, the script's --out, its JSON)."""
    root = tmp_path_factory.mktemp("ei")
    results = root / "results"
    for name in (EXP, VARIANT):
        for seed in (0, 1):
            run = results / name / f"s{seed}"
            Trainer(with_overrides(load_experiment(name), **TINY), seed, run, handle_sigint=False).run()
            # A team that captures, so that the two worlds can differ: a hand-built homing net.
            save_test_genome(
                run / rd.BEST_FILE,
                homing_genome(
                    False,
                    noise=0.2 * (seed + 2 * (name == VARIANT)),
                    seed=seed,
                    diagonal_m=DOWNTOWN.diagonal_m,
                ),
                cooperative=False,
            )
    out = root / "out"
    argv = ["--out", str(out), "--results", str(results), "--experiments", EXP, "--episodes", str(EPISODES)]
    assert _script().main(argv) == 0
    return results, out, json.loads((out / "evolved-impaired.json").read_text())


def _success_pct(run: Path, world: dict) -> float:
    """The run's best.npz on the transfer placements in ``world`` (keys over its own config)."""
    cfg = rd.read_run_config(run)
    ev = build_parts(with_overrides(cfg, **world), rd.run_seed_of(run)).evaluator
    genome = np.asarray(load_genome(run / rd.BEST_FILE).genome, dtype=np.float64)[None, :]
    stats, _ = ev.evaluate(genome, transfer_seeds(EPISODES))
    return 100.0 * float(np.mean(stats.target_state == CAPTURED))


def test_the_impaired_world_is_where_the_variant_differs(made):
    _, _, data = made
    base, variant = load_experiment(EXP).world, load_experiment(VARIANT).world
    e = data["experiments"][EXP]
    keys = {
        "gps_noise_m",
        "gps_quantum_m",
        "compass_noise_deg",
        "sonar_noise_cm",
        "sonar_dropout_p",
        "sensor_link_loss_p",
        "command_link_loss_p",
    }
    assert set(e["impaired_world"]) == keys
    assert e["impaired_world"] == {k: getattr(variant, k) for k in keys}
    assert e["noiseless_world"] == {k: getattr(base, k) for k in keys}
    assert all(getattr(base, k) == 0.0 for k in keys)


def test_each_figure_is_the_team_flown_in_that_world_and_the_gap_is_per_run(made):
    results, _, data = made
    e = data["experiments"][EXP]
    assert e["episodes_per_run"] == EPISODES and set(e["groups"]) == {EXP, VARIANT}
    worlds = {"noiseless": e["noiseless_world"], "impaired": e["impaired_world"]}
    changed = 0
    for group, row in e["groups"].items():
        runs = [results / group / f"s{s}" for s in (0, 1)]
        assert sorted(row["runs"]) == sorted(str(r) for r in runs)
        pct = {w: [_success_pct(r, worlds[w]) for r in runs] for w in worlds}
        for w in worlds:
            assert row[w]["success_pct_mean"] == pytest.approx(np.mean(pct[w]), abs=1e-12)
            assert row[w]["episodes"] == 2 * EPISODES
            assert row[w]["captured"] == round(sum(pct[w]) * EPISODES / 100.0)
        diffs = np.subtract(pct["impaired"], pct["noiseless"])
        assert row["gap_pct_points"]["mean"] == pytest.approx(diffs.mean(), abs=1e-12)
        changed += int(np.any(diffs != 0.0))
    assert changed > 0  # the impairments change what some team does: the two worlds are not one


def test_render_only_rebuilds_the_same_table(made, tmp_path):
    results, out, _ = made
    copy = tmp_path / "out"
    shutil.copytree(out, copy)
    (copy / "EVOLVED-IMPAIRED.md").unlink()
    assert (
        _script().main(["--out", str(copy), "--results", str(results), "--experiments", EXP, "--render-only"])
        == 0
    )
    md = (copy / "EVOLVED-IMPAIRED.md").read_text()
    assert md == (out / "EVOLVED-IMPAIRED.md").read_text()
    assert "| with impairments (`prelim-downtown-impaired`) | 2 |" in md
    (copy / f"{EXP}-impaired-world" / "transfer.json").unlink()
    with pytest.raises(SystemExit, match=r"impaired-world/transfer.json: missing"):
        _script().main(["--out", str(copy), "--results", str(results), "--experiments", EXP, "--render-only"])


def test_a_variant_differing_in_another_key_is_refused_naming_its_config(made, tmp_path):
    results, _, _ = made
    bad = tmp_path / "results"
    shutil.copytree(results, bad)
    config = bad / VARIANT / "s0" / "config.toml"
    text = config.read_text()
    assert 'map = "downtown"' in text
    config.write_text(text.replace('map = "downtown"', 'map = "plain"'))
    with pytest.raises(
        SystemExit, match=r"s0/config.toml and .* differ in \[world\] map: not impairment keys"
    ):
        _script().main(["--out", str(tmp_path / "o"), "--results", str(bad), "--experiments", EXP])
    assert not (tmp_path / "o").exists()
