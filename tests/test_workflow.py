"""The researcher's workflow by its CLI (``mav-gs evolve``, ``mav-gs experiments``): a run
directory carries its map and code revision and replays after being moved; bad inputs leave
nothing behind; ``--set`` takes the files' keys and refuses unknown ones by name; a finished run
extends exactly; best_ever.npz; several seeds in one command.

Runs are tiny (plain map or a copy of it, 4 teams, 2 tests, a few generations) and run in-process,
so the kernels compile once for the whole file."""

from __future__ import annotations

import json
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest

from autopilot.genome_file import load_genome
from evolve import run_dir as rd
from evolve.config import experiment_paths, load_experiment, loads_experiment, with_overrides
from evolve.provenance import UNKNOWN, git_revision
from evolve.replay import resolve_replay
from evolve.trainer import Trainer
from ground_station.cli import main
from ground_station.errors import UserError
from ground_station.evolve_cmd import parse_seeds
from maps.loader import MAPS_DIR, load_map

ROOT = Path(__file__).resolve().parents[1]
TINY = """name = "mine"
[world]
map = "{map}"
[ga]
population = 4
parents = 2
copies = 2
[budget]
generations = {generations}
tests = 2
[record]
checkpoint_every = {every}
flights_every = {flights}
"""


def write_experiment(
    path: Path, map_value: str, generations: int = 3, every: int = 1, flights: int = 0
) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(TINY.format(map=map_value, generations=generations, every=every, flights=flights))
    return path


def write_map(path: Path, name: str = "grid") -> Path:
    """A map file of our own: the plain map under another name."""
    doc = json.loads((MAPS_DIR / "plain.geojson").read_text())
    doc["properties"]["name"] = name
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(doc))
    return path


def tiny_cfg(generations: int, **kw):
    return with_overrides(
        load_experiment("prelim-plain"),
        name="tiny",
        population=4,
        parents=2,
        copies=2,
        tests=2,
        generations=generations,
        **kw,
    )


def gs(*argv: str) -> int:
    return main([*argv, "--quiet"] if argv and argv[0] == "evolve" else list(argv))


def files_of(run: Path) -> dict[str, bytes]:
    """The deterministic files of a run directory (not run.json, not the recording)."""
    names = [rd.HISTORY_FILE, rd.BEST_FILE, rd.BEST_EVER_FILE, rd.CONFIG_FILE]
    out = {n: (run / n).read_bytes() for n in names}
    for g in rd.checkpoint_generations(run):
        out[f"gen-{g}"] = rd.checkpoint_path(run, g).read_bytes()
    return out


# ----------------------------------------------------------------------------------------------
# A run directory is self-contained
# ----------------------------------------------------------------------------------------------
def test_map_path_is_relative_to_the_experiment_file_and_the_moved_run_replays(tmp_path, monkeypatch, capsys):
    write_map(tmp_path / "maps" / "grid.geojson")
    toml = write_experiment(tmp_path / "exp" / "mine.toml", "../maps/grid.geojson")
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    monkeypatch.chdir(elsewhere)  # not the experiment file's folder
    assert gs("evolve", "-e", str(toml), "--out", "run") == 0, capsys.readouterr().err
    run = elsewhere / "run"
    assert loads_experiment((run / rd.CONFIG_FILE).read_text()).world.map == rd.MAP_FILE
    meta = json.loads((run / rd.RUN_FILE).read_text())
    copy = load_map(run / rd.MAP_FILE)
    assert meta["map"] == {"name": "grid", "content_sha256": copy.content_sha256, "file": rd.MAP_FILE}
    head = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "HEAD"], capture_output=True, text=True)
    assert head.returncode == 0, head.stderr  # the suite runs in a git checkout (CI: a clean clone)
    assert meta["git"]["commit"] == head.stdout.strip() and isinstance(meta["git"]["dirty"], bool)
    before = resolve_replay(run, 2, 1)

    moved = tmp_path / "far" / "away"
    moved.parent.mkdir()
    shutil.move(run, moved)
    shutil.rmtree(tmp_path / "maps")  # the original map is gone
    monkeypatch.chdir(tmp_path)
    after = resolve_replay(moved, 2, 1)
    assert np.array_equal(before.genome, after.genome) and before.seed == after.seed
    assert after.world.load_map().content_sha256 == copy.content_sha256
    assert gs("evolve", "--resume", str(moved), "--generations", "4") == 0, capsys.readouterr().err
    assert len(rd.read_history(moved / rd.HISTORY_FILE)) == 4
    assert gs("replay", str(moved), "--generation", "3", "--test", "0") == 0, capsys.readouterr().err


def test_git_revision_outside_a_checkout_is_unknown(tmp_path):
    assert git_revision(tmp_path) == {"commit": UNKNOWN, "dirty": UNKNOWN}


@pytest.mark.parametrize(
    ("extra", "expect"),
    [
        (("--set", "world.map=missing.geojson"), "missing.geojson: no such map file"),
        (("--set", "world.map=nowhere"), "unknown map 'nowhere'"),
        (("--set", "populaton=8"), "unknown key 'populaton' (did you mean 'population'?)"),
        (("--set", "budget.tests=zero"), "'budget.tests' must be an integer"),
        (("--set", "controller=nomodule:Nope"), "nomodule"),
        (("--set", "fitness.kind=nomodule:f"), "'fitness.kind': fitness 'nomodule:f': there is no module"),
    ],
)
def test_bad_inputs_are_one_line_and_create_nothing(tmp_path, monkeypatch, capsys, extra, expect):
    toml = write_experiment(tmp_path / "mine.toml", "plain")
    monkeypatch.chdir(tmp_path)
    assert gs("evolve", "-e", str(toml), "--out", "out/run", *extra) == 2
    err = capsys.readouterr().err.strip()
    assert expect in err and len(err.splitlines()) == 1, err
    assert not (tmp_path / "out").exists()
    assert not (tmp_path / "runs").exists()


@pytest.mark.parametrize(
    "extra", [("--set", "generations=2"), ("--set", "generations=7", "--generations", "2")]
)
def test_set_generations_or_the_flag(tmp_path, monkeypatch, capsys, extra):
    """--set generations=N is budget.generations; the --generations flag, given too, wins."""
    toml = write_experiment(tmp_path / "mine.toml", "plain", generations=9)
    monkeypatch.chdir(tmp_path)
    assert gs("evolve", "-e", str(toml), "--out", "run", *extra) == 0, capsys.readouterr().err
    assert len(rd.read_history(tmp_path / "run" / rd.HISTORY_FILE)) == 2


def test_set_takes_the_files_keys_a_map_relative_to_the_working_directory(tmp_path, monkeypatch, capsys):
    write_map(tmp_path / "cwd" / "my.geojson", name="mine-map")
    toml = write_experiment(tmp_path / "exp" / "mine.toml", "plain", generations=9)
    monkeypatch.chdir(tmp_path / "cwd")
    args = ("-e", str(toml), "--set", "world.map=my.geojson", "--set", "budget.generations=2")
    assert gs("evolve", *args, "--set", "mutation_rate=0.5") == 0, capsys.readouterr().err
    cfg = rd.read_run_config(tmp_path / "cwd" / "runs" / "mine-s0")
    assert (cfg.world.map, cfg.budget.generations, cfg.ga.mutation_rate) == (rd.MAP_FILE, 2, 0.5)
    assert json.loads((tmp_path / "cwd/runs/mine-s0" / rd.RUN_FILE).read_text())["map"]["name"] == "mine-map"
    # the issue's own command line, resolved (A3 itself is too long a run for a test)
    capsys.readouterr()
    show = ("experiments", "show", "A3", "--set", "world.map=my.geojson", "--set", "budget.generations=500")
    assert gs(*show) == 0
    a3 = loads_experiment(capsys.readouterr().out)
    assert (a3.world.map, a3.budget.generations) == (str(tmp_path / "cwd" / "my.geojson"), 500)
    assert a3 == with_overrides(load_experiment("A3"), map=str(tmp_path / "cwd/my.geojson"), generations=500)


def test_experiments_paths_and_show(capsys):
    assert gs("experiments", "--paths") == 0
    lines = [line.split() for line in capsys.readouterr().out.splitlines() if len(line.split()) == 2]
    listed = dict((name, Path(path)) for name, path in lines)
    assert listed == dict(experiment_paths()) and all(p.is_file() for p in listed.values())
    assert "A3" in listed and "B-fixed" in listed
    assert gs("experiments", "show", "B-fixed", "--set", "generations=7") == 0
    text = capsys.readouterr().out
    # every key written, defaults included (a record leaves some out): it reads back as the run's
    for key in ("tag_trigger", "controller", "beta_without_tag", "beta_approached_only", "beta_of"):
        assert f"\n{key} = " in text, key
    assert loads_experiment(text) == with_overrides(load_experiment("B-fixed"), generations=7)
    assert gs("experiments", "show", "B-fixed", "--set", "hiden=3") == 2
    assert "unknown key 'hiden' (did you mean 'hidden'?)" in capsys.readouterr().err


# ----------------------------------------------------------------------------------------------
# Extending a finished run; best_ever.npz
# ----------------------------------------------------------------------------------------------
def test_extending_a_finished_run_equals_a_run_started_with_the_larger_budget(tmp_path):
    """20 -> 40 is the 40-generation run at a tenth of the scale: 6 generations extended to 12
    (checkpoints every 3, flights every 4: the 6-generation run also flew its last, generation 5,
    which the 12-generation run does not), then interrupted at 9 and resumed."""
    short, long_ = (
        tiny_cfg(6, checkpoint_every=3, flights_every=4),
        tiny_cfg(12, checkpoint_every=3, flights_every=4),
    )
    Trainer(long_, 3, tmp_path / "long", handle_sigint=False).run()
    ext = tmp_path / "ext"
    assert Trainer(short, 3, ext, handle_sigint=False).run().finished
    assert [int(g) for g in rd.read_checkpoint(rd.checkpoint_path(ext, 6)).flight_generations] == [0, 4, 5]
    stopped = Trainer(long_, 3, ext, resume=True, handle_sigint=False, stop_after=9).run()
    assert stopped.interrupted and stopped.resumed_from == 6
    done = Trainer(long_, 3, ext, resume=True, handle_sigint=False).run()
    assert done.finished and done.resumed_from == 9
    assert files_of(ext) == files_of(tmp_path / "long")
    assert json.loads((ext / rd.RUN_FILE).read_text())["generations"] == 12


def test_extension_is_refused_unless_it_adds_generations(tmp_path, capsys):
    out = tmp_path / "run"
    Trainer(tiny_cfg(3, checkpoint_every=0, flights_every=0), 0, out, handle_sigint=False).run()
    before = files_of(out)
    for n in ("3", "2"):
        assert gs("evolve", "--resume", str(out), "--generations", n) == 2
        err = capsys.readouterr().err
        assert f"finished with 3 generations; --generations {n} does not extend it (give more than 3)" in err
    assert files_of(out) == before


def test_best_ever_is_the_best_team_of_any_generation_and_survives_a_resume(tmp_path):
    cfg = tiny_cfg(10, checkpoint_every=2, flights_every=0, mutation_rate=1.0)
    Trainer(cfg, 1, tmp_path / "straight", handle_sigint=False).run()
    Trainer(cfg, 1, tmp_path / "broken", handle_sigint=False, stop_after=5).run()
    Trainer(cfg, 1, tmp_path / "broken", resume=True, handle_sigint=False).run()
    a = (tmp_path / "straight" / rd.BEST_EVER_FILE).read_bytes()
    assert a == (tmp_path / "broken" / rd.BEST_EVER_FILE).read_bytes()
    rows = rd.read_history(tmp_path / "straight" / rd.HISTORY_FILE)
    fits = [r["fitness_max"] for r in rows]
    best_gen = int(np.argmax(fits))
    gf = load_genome(tmp_path / "straight" / rd.BEST_EVER_FILE)
    assert gf.provenance["generation"] == best_gen and gf.provenance["fitness"] == max(fits) == gf.fitness
    assert gf.provenance["best_of_generations"] == 10
    # the team it holds scores that fitness on its generation's tests
    rs = resolve_replay(tmp_path / "straight", best_gen, 0)
    assert np.array_equal(rs.genome, gf.genome) and rs.fitness == gf.fitness


# ----------------------------------------------------------------------------------------------
# Several seeds in one command
# ----------------------------------------------------------------------------------------------
def test_parse_seeds():
    assert parse_seeds("0-3") == [0, 1, 2, 3]
    assert parse_seeds("0,3,5") == [0, 3, 5]
    assert parse_seeds("5,0-2,1") == [5, 0, 1, 2]
    for bad in ("", "a", "3-1", "-1", "0-"):
        with pytest.raises(UserError, match="--seeds"):
            parse_seeds(bad)


def test_seeds_run_each_into_its_own_directory_and_an_interruption_keeps_the_finished(
    tmp_path, monkeypatch, capsys
):
    toml = write_experiment(tmp_path / "mine.toml", "plain", generations=3, every=1)
    monkeypatch.chdir(tmp_path)
    real_init = Trainer.__init__

    def interrupt_seed_1(self, cfg, run_seed, run_dir, **kw):  # Ctrl-C during seed 1's generation 2
        real_init(self, cfg, run_seed, run_dir, **kw)
        if run_seed == 1:
            self.stop_after = 2

    monkeypatch.setattr(Trainer, "__init__", interrupt_seed_1)
    assert gs("evolve", "-e", str(toml), "--seeds", "0-2") == 130
    err = capsys.readouterr().err
    assert f"resume with: mav-gs evolve --experiment {toml} --seeds 0-2 --resume" in err
    runs = tmp_path / "runs"
    assert rd.is_finished(runs / "mine-s0") and not rd.is_finished(runs / "mine-s1")
    assert not (runs / "mine-s2").exists()
    seed0 = files_of(runs / "mine-s0")
    monkeypatch.setattr(Trainer, "__init__", real_init)
    assert gs("evolve", "-e", str(toml), "--seeds", "0-2") == 2  # without --resume: refused, nothing run
    assert "runs/mine-s0 holds a finished run: add --resume" in capsys.readouterr().err
    assert gs("evolve", "-e", str(toml), "--seeds", "0-2", "--resume") == 0
    out = capsys.readouterr().out
    assert "already finished" in out and "mine seed 1: 3 generations" in out and "mine seed 2" in out
    assert files_of(runs / "mine-s0") == seed0
    for seed in (1, 2):
        straight = tmp_path / f"straight-{seed}"
        Trainer(load_experiment(toml), seed, straight, handle_sigint=False).run()
        assert files_of(runs / f"mine-s{seed}") == files_of(straight)
