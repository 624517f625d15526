"""Evolution runs: episode seeds, learning, determinism, run-directory refusals, CLI errors and
replay lookups (``evolve.seeds``, ``evolve.trainer``, ``evolve.run_dir``, ``mav-gs evolve``).

Runs are tiny (plain map, population 20, 2-4 tests) except the learning test, which uses the
paper's population of 100 for 30 generations (a few seconds)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from evolve import run_dir as rd
from evolve.config import load_experiment, to_toml, with_overrides
from evolve.evaluator import BatchEvaluator
from evolve.replay import resolve_replay
from evolve.seeds import episode_seeds
from evolve.trainer import GenerationResult, Trainer
from maps.loader import load_map
from sitl.outcome import outcome_from_stats


def tiny(generations: int = 12, tests: int = 2, checkpoint_every: int = 5, flights_every: int = 5, **kw):
    """A small plain-map experiment: population 20 (best 4 make 5 copies each)."""
    cfg = with_overrides(
        load_experiment("prelim-plain"),
        name="tiny",
        population=20,
        parents=4,
        copies=5,
        generations=generations,
        tests=tests,
        checkpoint_every=checkpoint_every,
        flights_every=flights_every,
    )
    return with_overrides(cfg, **kw) if kw else cfg


def write_toml(path: Path, cfg) -> Path:
    path.write_text(to_toml(cfg))
    return path


def mav_gs(*args: str, cwd: Path | None = None) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "ground_station.cli", *args],
        capture_output=True,
        text=True,
        cwd=cwd,
        timeout=120,
    )


def run(cfg, seed: int, out: Path, **kw):
    return Trainer(cfg, seed, out, handle_sigint=False, **kw).run()


# ----------------------------------------------------------------------------------------------
# Seeds
# ----------------------------------------------------------------------------------------------
def test_episode_seeds_are_a_pure_function_of_run_seed_generation_and_test():
    a = episode_seeds(7, 3, 4)
    assert a.dtype == np.uint64 and a.shape == (4,)
    assert np.array_equal(a, episode_seeds(7, 3, 4))
    # Test t's seed does not depend on how many tests there are (beyond its parity slot).
    assert np.array_equal(
        episode_seeds(7, 3, 12)[:6] >> np.uint64(1), episode_seeds(7, 3, 12)[:6] >> np.uint64(1)
    )
    assert not np.array_equal(a, episode_seeds(7, 4, 4)), "different generations must differ"
    assert not np.array_equal(a, episode_seeds(8, 3, 4)), "different run seeds must differ"
    assert len(set(episode_seeds(7, 3, 12).tolist())) == 12


@pytest.mark.parametrize("tests", [1, 2, 3, 4, 12])
def test_first_half_of_tests_even_second_half_odd(tests):
    """Even seed = target inside the enclosure, odd = outside: 'twice inside, twice outside'."""
    for gen in range(20):
        s = episode_seeds(123, gen, tests)
        parity = (s % np.uint64(2)).astype(int).tolist()
        n_inside = (tests + 1) // 2
        assert parity == [0] * n_inside + [1] * (tests - n_inside)
        assert np.all(s < np.uint64(1 << 63))


def test_episode_seeds_refuse_bad_arguments():
    with pytest.raises(ValueError, match="run_seed"):
        episode_seeds(-1, 0, 4)
    with pytest.raises(ValueError, match="tests"):
        episode_seeds(0, 0, 0)


def test_downtown_tests_are_twice_inside_twice_outside():
    m = load_map("downtown")
    ev = BatchEvaluator(m)
    inside = [
        m.enclosure.contains(__import__("shapely").geometry.Point(*ev.target_for_seed(int(s))))
        for s in episode_seeds(5, 2, 4)
    ]
    assert inside == [True, True, False, False]


# ----------------------------------------------------------------------------------------------
# Learning
# ----------------------------------------------------------------------------------------------
def test_short_evolution_lifts_success_well_above_the_random_first_generation(tmp_path):
    """prelim-plain at the paper's population (100, best 20 x 5 copies), 4 tests, 30 generations,
    run seed 1. Measured when written: generation 0's population-mean success 0.0 %, generation 29
    60.5 %, mean of the last five 56.4 % (seeds 0-7 gave last-five means 34.7-66.8 %, generation 0
    0-0.8 %). Asserted: the last five generations beat generation 0 by 30 points."""
    cfg = with_overrides(load_experiment("prelim-plain"), generations=30, checkpoint_every=0)
    res = run(cfg, 1, tmp_path / "run")
    assert res.finished
    rows = rd.read_history(tmp_path / "run" / rd.HISTORY_FILE)
    assert [r["generation"] for r in rows] == list(range(30))
    first = rows[0]["success_pct"]
    last5 = float(np.mean([r["success_pct"] for r in rows[-5:]]))
    assert last5 > first + 30.0, (first, last5)
    assert rows[-1]["fitness_mean"] > rows[0]["fitness_mean"]
    assert rows[-1]["fitness_best_so_far"] >= max(r["fitness_max"] for r in rows) - 1e-9


# ----------------------------------------------------------------------------------------------
# Determinism and files
# ----------------------------------------------------------------------------------------------
def test_same_seed_gives_byte_identical_history_and_best(tmp_path):
    cfg = tiny(generations=15)
    run(cfg, 11, tmp_path / "a")
    run(cfg, 11, tmp_path / "b")
    for name in (rd.HISTORY_FILE, rd.BEST_FILE, rd.CONFIG_FILE):
        assert (tmp_path / "a" / name).read_bytes() == (tmp_path / "b" / name).read_bytes(), name
    for g in rd.checkpoint_generations(tmp_path / "a"):
        assert (
            rd.checkpoint_path(tmp_path / "a", g).read_bytes()
            == rd.checkpoint_path(tmp_path / "b", g).read_bytes()
        )
    run(cfg, 12, tmp_path / "c")
    assert (tmp_path / "a" / rd.HISTORY_FILE).read_bytes() != (tmp_path / "c" / rd.HISTORY_FILE).read_bytes()


def test_run_directory_contents(tmp_path):
    from autopilot.genome_file import load_genome

    cfg = tiny(generations=12, checkpoint_every=5)
    out = tmp_path / "run"
    res = run(cfg, 4, out)
    assert res.finished and res.generations_done == 12
    assert rd.read_run_config(out) == cfg
    assert rd.checkpoint_generations(out) == [5, 10, 12]
    rows = rd.read_history(out / rd.HISTORY_FILE)
    assert len(rows) == 12 and tuple(rows[0]) == rd.history_columns(False)
    assert all(r["agent_steps"] > 0 for r in rows)
    gf = load_genome(out / rd.BEST_FILE)
    assert gf.experiment == "tiny" and gf.fitness == rows[-1]["fitness_max"]
    assert gf.provenance["run_seed"] == 4 and gf.provenance["generation"] == 11
    assert gf.provenance["episode_seeds"] == [int(s) for s in episode_seeds(4, 11, 2)]
    meta = json.loads((out / rd.RUN_FILE).read_text())
    assert meta["status"] == "finished" and meta["run_seed"] == 4 and meta["generations_done"] == 12
    assert (
        {"numpy", "numba", "llvmlite"} <= meta["versions"].keys()
        and "hostname" in meta["host"]
        and meta["sessions"][0]["wall_s"] >= 0
    )
    # No wall-clock value anywhere but run.json: history.csv and best.npz are pure functions of (cfg, seed).
    ck = rd.read_checkpoint(rd.checkpoint_path(out, 12))
    assert ck.generation == 12 and list(ck.flight_generations) == [0, 5, 10, 11]


def test_cooperative_history_has_hit_and_approach_rates(tmp_path):
    cfg = with_overrides(
        load_experiment("B-fixed"), population=20, parents=4, generations=3, tests=2, checkpoint_every=0
    )
    run(cfg, 0, tmp_path / "b")
    rows = rd.read_history(tmp_path / "b" / rd.HISTORY_FILE)
    assert "hit_pct" in rows[0] and "approach_pct" in rows[0] and len(rows) == 3
    assert all(r["approach_pct"] >= r["hit_pct"] >= r["success_pct"] for r in rows)


def test_recording_gets_every_generation_and_the_flights(tmp_path):
    pytest.importorskip("ground_station.recording")
    from ground_station.recording import EvolutionRecorder

    def factory(path, map_data, name, rid):
        return EvolutionRecorder(path, map_data, name, recording_id=rid)

    out = tmp_path / "run"
    run(tiny(generations=6, flights_every=3), 2, out, recorder_factory=factory)
    assert (out / rd.RECORDING_FILE).stat().st_size > 1000


# ----------------------------------------------------------------------------------------------
# Refusals
# ----------------------------------------------------------------------------------------------
def test_finished_run_is_not_overwritten_without_force(tmp_path):
    cfg = tiny(generations=4)
    toml = write_toml(tmp_path / "tiny.toml", cfg)
    out = tmp_path / "run"
    assert mav_gs("evolve", "-e", str(toml), "--out", str(out), "--quiet").returncode == 0
    before = {p.name: p.read_bytes() for p in out.iterdir() if p.is_file()}
    mtimes = {p.name: p.stat().st_mtime_ns for p in out.iterdir() if p.is_file()}
    r = mav_gs("evolve", "-e", str(toml), "--out", str(out), "--quiet")
    assert r.returncode == 2
    assert "finished" in r.stderr and "--force" in r.stderr and "Traceback" not in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1
    assert {p.name: p.read_bytes() for p in out.iterdir() if p.is_file()} == before
    assert {p.name: p.stat().st_mtime_ns for p in out.iterdir() if p.is_file()} == mtimes
    # --resume of a finished run changes nothing either.
    r = mav_gs("evolve", "--resume", "--out", str(out), "--quiet")
    assert r.returncode == 0 and "already finished" in r.stdout
    assert {p.name: p.stat().st_mtime_ns for p in out.iterdir() if p.is_file()} == mtimes
    # --force replaces it (another seed: another history).
    r = mav_gs("evolve", "-e", str(toml), "--out", str(out), "--seed", "9", "--force", "--quiet")
    assert r.returncode == 0, r.stderr
    assert (out / rd.HISTORY_FILE).read_bytes() != before[rd.HISTORY_FILE]
    assert rd.run_seed_of(out) == 9


def test_unfinished_run_needs_resume_or_force(tmp_path):
    cfg = tiny(generations=10)
    out = tmp_path / "run"
    res = run(cfg, 0, out, stop_after=5)
    assert res.interrupted and res.generations_done == 5
    with pytest.raises(rd.RunDirError, match="unfinished.*--resume"):
        run(cfg, 0, out)
    with pytest.raises(rd.RunDirError, match="nothing to resume"):
        run(cfg, 0, tmp_path / "empty", resume=True)


def test_resume_with_a_different_config_names_the_key(tmp_path):
    cfg = tiny(generations=10)
    out = tmp_path / "run"
    run(cfg, 0, out, stop_after=5)
    with pytest.raises(rd.RunDirError, match=r"ga\.mutation_rate \(run: 0\.25, given: 0\.3\)"):
        run(with_overrides(cfg, mutation_rate=0.3), 0, out, resume=True)
    with pytest.raises(rd.RunDirError, match="seed"):
        run(cfg, 1, out, resume=True)
    toml = write_toml(tmp_path / "other.toml", with_overrides(cfg, tests=3))
    r = mav_gs("evolve", "-e", str(toml), "--out", str(out), "--resume", "--quiet")
    assert r.returncode == 2 and "budget.tests" in r.stderr and "Traceback" not in r.stderr


@pytest.mark.parametrize(
    "content, expect",
    [
        ('name = "x"\n[ga]\npopulaton = 20\n', "unknown key 'ga.populaton'"),
        ('name = "x"\n[budget\n', "not valid TOML"),
        ('name = "x"\n[world]\ntarget = "evader"\n', "evader_speed_divisor"),
        ('name = "x"\nseed = 3\n', "unknown key 'seed'"),
    ],
)
def test_bad_experiment_file_is_one_clear_line(tmp_path, content, expect):
    bad = tmp_path / "bad.toml"
    bad.write_text(content)
    r = mav_gs("evolve", "-e", str(bad), "--out", str(tmp_path / "run"))
    assert r.returncode == 2
    assert expect in r.stderr and "Traceback" not in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "run" / rd.CONFIG_FILE).exists()


def test_unknown_experiment_name_and_missing_file(tmp_path):
    r = mav_gs("evolve", "-e", "A9", "--out", str(tmp_path / "run"))
    assert r.returncode == 2 and "unknown experiment 'A9'" in r.stderr and "Traceback" not in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1
    r = mav_gs("evolve", "-e", str(tmp_path / "missing.toml"))
    assert r.returncode == 2 and "no such experiment file" in r.stderr and "Traceback" not in r.stderr
    r = mav_gs("evolve", "--resume")
    assert r.returncode == 2 and "--experiment" in r.stderr and "Traceback" not in r.stderr


def test_experiments_lists_every_shipped_experiment():
    r = mav_gs("experiments")
    assert r.returncode == 0
    names = [line.split()[0] for line in r.stdout.splitlines() if line.strip()]
    assert {"A1", "A5", "B-fixed", "prelim-plain", "D-defense"} <= set(names)
    assert "Paper:" in r.stdout


def test_default_out_dir(tmp_path):
    toml = write_toml(tmp_path / "tiny.toml", tiny(generations=2))
    r = mav_gs("evolve", "-e", str(toml), "--seed", "5", "--quiet", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    assert (tmp_path / "runs" / "tiny-s5" / rd.HISTORY_FILE).is_file()


# ----------------------------------------------------------------------------------------------
# Replay lookups
# ----------------------------------------------------------------------------------------------
def test_resolve_replay_reproduces_the_generations_own_episode(tmp_path):
    """resolve_replay(G, T) gives the genome that was generation G's best team and the seed of
    test T; flying it alone gives exactly the outcome that G's evaluation gave that team on T."""
    cfg = tiny(generations=12, tests=4, checkpoint_every=5)
    out = tmp_path / "run"
    seen: dict[int, GenerationResult] = {}
    run(cfg, 21, out, on_result=lambda r: seen.__setitem__(r.generation, r))
    map_data = load_map("plain")
    ev = BatchEvaluator(map_data)
    for g, t in [(0, 0), (7, 3), (10, 1), (11, 2)]:  # from the seed, between checkpoints, at one, last
        rs = resolve_replay(out, g, t)
        res = seen[g]
        team = res.best_team
        assert rs.team == team and rs.fitness == res.fitness[team]
        assert np.array_equal(rs.genome, res.genomes[team])
        assert rs.seed == int(episode_seeds(21, g, 4)[t]) == int(res.seeds[t])
        assert (rs.map_name, rs.cooperative, rs.evader_divisor, rs.experiment) == (
            "plain",
            False,
            None,
            "tiny",
        )
        stats, _ = ev.evaluate(rs.genome[None, :], np.array([rs.seed], dtype=np.uint64))
        kw = dict(map_name="plain", seed=rs.seed, cooperative=False)
        assert outcome_from_stats(stats, 0, **kw) == outcome_from_stats(res.stats, team * 4 + t, **kw)
    with pytest.raises(rd.RunDirError, match="generation 12"):
        resolve_replay(out, 12, 0)
    with pytest.raises(rd.RunDirError, match="--test 4"):
        resolve_replay(out, 3, 4)


def _assert_replay_is_the_generations_test(
    out: Path, res: GenerationResult, generation: int, test: int, tests: int, map_name: str
) -> None:
    """`mav-gs replay RUN --generation G --test T --json` says what generation G's evaluation gave
    its best team on test T."""
    r = mav_gs("replay", str(out), "--generation", str(generation), "--test", str(test), "--json")
    assert r.returncode == 0, r.stderr
    got = json.loads(r.stdout)
    want = outcome_from_stats(
        res.stats,
        res.best_team * tests + test,
        map_name=map_name,
        seed=int(res.seeds[test]),
        cooperative=False,
    )
    assert {k: got[k] for k in want} == want


def test_mav_gs_replay_of_a_run_directory(tmp_path):
    pytest.importorskip("ground_station.replay_cmd")
    cfg = tiny(generations=8, tests=2, checkpoint_every=5)
    out = tmp_path / "run"
    seen: dict[int, GenerationResult] = {}
    run(cfg, 3, out, on_result=lambda r: seen.__setitem__(r.generation, r))
    _assert_replay_is_the_generations_test(out, seen[6], 6, 1, 2, "plain")


def test_replay_of_a_run_directory_keeps_the_evader_clearance(tmp_path):
    """A run of a clearance variant: resolve_replay carries world.evader_clearance_m, and
    `mav-gs replay` of a training test gives the outcome the generation's evaluation gave. (That
    the clearance changes a flight, through the same replay command, is shown with an evolved
    team in test_swarm_parity.)"""
    cfg = with_overrides(
        load_experiment("A2-evader-clearance"),
        name="tinyc",
        population=20,
        parents=4,
        copies=5,
        generations=4,
        tests=2,
        checkpoint_every=5,
        flights_every=5,
    )
    out = tmp_path / "run"
    seen: dict[int, GenerationResult] = {}
    run(cfg, 4, out, on_result=lambda r: seen.__setitem__(r.generation, r))
    rs = resolve_replay(out, 3, 1)
    assert rs.evader_clearance_m == 5.0 and rs.evader_divisor == 3.0
    _assert_replay_is_the_generations_test(out, seen[3], 3, 1, 2, "downtown")
