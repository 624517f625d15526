"""Clear errors everywhere (issue 13, item 6): a full disk, a read-only folder, a missing path,
bad dtypes in genome files, memory-sized config keys, NaN in JSON and Ctrl-C during the imports
end with one line naming the path, file, field or key, the exit statuses of ``sitl.cli_errors``
(2 bad input, 1 the system refused, 130 interrupted), no traceback, and nothing half-written.

The full-disk and read-only tests mount a small tmpfs inside a private mount namespace
(``unshare -m``), so the mount can never outlive the test or show outside it; they are skipped,
saying so, where ``unshare -m`` cannot mount (no root)."""

from __future__ import annotations

import errno
import json
import os
import re
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from autopilot.genome_file import FIELDS, GenomeError, GenomeFile, load_genome, save_genome
from autopilot.network import layout_for
from evolve import run_dir as rd
from evolve.config import (
    FLIGHTS_MAX,
    GENERATIONS_MAX,
    HIDDEN_MAX,
    POPULATION_MAX,
    RUNS_MAX,
    TESTS_MAX,
    ConfigError,
    list_experiments,
    list_variants,
    load_experiment,
    loads_experiment,
    recorded_flights,
    to_toml,
    with_overrides,
)
from evolve.trainer import Trainer
from maps.files import atomic_write_json, atomic_write_text
from sitl.outcome import json_safe, outcome_dict

REPO = Path(__file__).resolve().parents[1]
ENV = {**os.environ, "PYTHONPATH": os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")])}


def mav_gs(*args: str, cwd: Path | None = None, timeout: float = 120) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "ground_station.cli", *args],
        capture_output=True,
        text=True,
        cwd=cwd,
        env=ENV,
        timeout=timeout,
    )


def one_error_line(stderr: str) -> str:
    """The single line mav-gs printed: no traceback, and no other line of its own. Lines of rerun's
    own logger (its writer thread reports a full disk before the SDK raises) may come before it."""
    assert "Traceback" not in stderr, stderr
    ours = [ln for ln in stderr.splitlines() if ln.startswith("mav-gs")]
    others = [ln for ln in stderr.splitlines() if ln.strip() and not ln.startswith("mav-gs")]
    assert len(ours) == 1, stderr
    assert all(re.search(r"re_\w+::", ln) for ln in others), (
        others
    )  # rerun's log lines name their re_* module
    return ours[0]


def tiny_config(generations: int = 40) -> object:
    """Population 20 on the plain map, a flight every 5 generations (the recording fills a disk fast)."""
    return with_overrides(
        load_experiment("prelim-plain"),
        name="tiny",
        population=20,
        parents=4,
        copies=5,
        generations=generations,
        tests=2,
        checkpoint_every=5,
        flights_every=5,
    )


# ----------------------------------------------------------------------------------------------
# A private mount namespace with a small tmpfs
# ----------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def can_mount(tmp_path_factory) -> None:
    probe = tmp_path_factory.mktemp("probe")
    r = subprocess.run(
        ["unshare", "-m", "sh", "-c", f"mount -t tmpfs -o size=64k tmpfs {probe} && umount {probe}"],
        capture_output=True,
        text=True,
        timeout=30,
    )
    if r.returncode != 0:
        pytest.skip(
            f"unshare -m cannot mount a tmpfs here ({r.stderr.strip() or r.returncode}): "
            "the full-disk and read-only tests need it"
        )


def in_small_tmpfs(tmp_path: Path, size: str, script: str, *, read_only: bool = False) -> None:
    """Run the bash ``script`` in a new mount namespace with a tmpfs of ``size`` mounted at
    $MNT (= tmp_path/mnt); $OUT (= tmp_path/out) is outside it. The tmpfs is unmounted at the end,
    and in any case vanishes with the namespace."""
    mnt, out = tmp_path / "mnt", tmp_path / "out"
    mnt.mkdir()
    out.mkdir()
    opts = f"size={size}" + (",ro" if read_only else "")
    body = (
        f'set -u\nmount -t tmpfs -o {opts} tmpfs "$MNT" || exit 99\ntrap \'umount "$MNT"\' EXIT\n{script}\n'
    )
    r = subprocess.run(
        ["unshare", "-m", "bash", "-c", body],
        capture_output=True,
        text=True,
        timeout=600,
        env={**ENV, "MNT": str(mnt), "OUT": str(out), "PY": sys.executable},
        cwd=tmp_path,
    )
    assert r.returncode == 0, (r.returncode, r.stdout, r.stderr)


def _gs(args: str, name: str) -> str:
    """A bash line: run mav-gs, keep its stdout, stderr and exit status in $OUT/name.*."""
    return f'"$PY" -m ground_station.cli {args} > "$OUT/{name}.out" 2> "$OUT/{name}.err"; echo $? > "$OUT/{name}.rc"'


def _result(out: Path, name: str) -> tuple[int, str]:
    return int((out / f"{name}.rc").read_text()), (out / f"{name}.err").read_text()


def test_evolve_on_a_full_disk_names_the_file_and_resumes_exactly(tmp_path, can_mount):
    """A run whose disk fills mid-run stops with one line naming the file that failed (exit 1),
    leaves no temporary file, and resumed elsewhere ends byte-identical to an uninterrupted run."""
    cfg = tiny_config()
    toml = tmp_path / "tiny.toml"
    toml.write_text(to_toml(cfg))
    in_small_tmpfs(
        tmp_path,
        "600k",
        _gs(f"evolve -e {toml} --out $MNT/run --quiet", "evolve") + '\ncp -a "$MNT/run" "$OUT/run"',
    )
    out = tmp_path / "out"
    rc, stderr = _result(out, "evolve")
    line = one_error_line(stderr)
    assert rc == 1, stderr
    failed = line.split(": ")[2]  # "mav-gs evolve: error: PATH: No space left on device (ENOSPC); ..."
    assert Path(failed).parent in (tmp_path / "mnt" / "run", tmp_path / "mnt" / "run" / rd.CHECKPOINT_DIR), (
        line
    )
    assert "No space left on device (ENOSPC)" in line and f"--resume --out {tmp_path / 'mnt' / 'run'}" in line
    copied = out / "run"
    assert [p.name for p in copied.rglob("*.tmp")] == []
    rows_before = len(rd.read_history(copied / rd.HISTORY_FILE))
    assert rows_before < cfg.budget.generations  # the disk filled mid-run, not after it
    reference = Trainer(cfg, 0, tmp_path / "reference", handle_sigint=False).run()
    resumed = Trainer(cfg, 0, copied, resume=True, handle_sigint=False).run()
    assert reference.finished and resumed.finished
    for name in (rd.HISTORY_FILE, rd.BEST_FILE):
        assert (copied / name).read_bytes() == (tmp_path / "reference" / name).read_bytes(), name


def test_replay_record_on_a_full_disk_leaves_no_half_recording(tmp_path, can_mount):
    genome = save_genome(tmp_path / "g.npz", _genome_file())
    in_small_tmpfs(
        tmp_path,
        "16k",
        _gs(f"replay {genome} --map plain --record $MNT/rec", "replay") + '\nls -A "$MNT" > "$OUT/left"',
    )
    out = tmp_path / "out"
    rc, stderr = _result(out, "replay")
    line = one_error_line(stderr)
    assert rc == 1 and f"{tmp_path / 'mnt' / 'rec' / 'flight.rrd'}: " in line, stderr
    assert (out / "left").read_text().split() == []  # no outcome.json of a record without its .rrd, no .tmp


def test_read_only_folder_is_one_line_naming_the_path(tmp_path, can_mount):
    genome = save_genome(tmp_path / "g.npz", _genome_file())
    script = "\n".join(
        [
            _gs("evolve -e prelim-plain --generations 2 --out $MNT/run --quiet", "evolve"),
            _gs("genome random --out $MNT/g.npz", "genome"),
            _gs(f"replay {genome} --map plain --record $MNT/rec", "replay"),
            _gs("map show plain --out $MNT/plain.png", "map"),
        ]
    )
    in_small_tmpfs(tmp_path, "1m", script, read_only=True)
    mnt, out = tmp_path / "mnt", tmp_path / "out"
    for name, path in (
        ("evolve", mnt / "run"),
        ("genome", mnt / "g.npz"),
        ("replay", mnt / "rec"),
        ("map", mnt / "plain.png"),
    ):
        rc, stderr = _result(out, name)
        line = one_error_line(stderr)
        assert rc == 1, (name, stderr)
        assert f"{path}: Read-only file system (EROFS)" in line, (name, line)


def test_missing_and_wrong_paths_are_one_line(tmp_path):
    not_dir = tmp_path / "file.txt"
    not_dir.write_text("x")
    cases = [
        (
            ["replay", str(tmp_path / "nope.npz"), "--map", "plain"],
            2,
            f"{tmp_path / 'nope.npz'}: no such genome file",
        ),
        (
            ["evolve", "-e", str(tmp_path / "nope.toml")],
            2,
            f"{tmp_path / 'nope.toml'}: no such experiment file",
        ),
        (["evolve", "-e", "prelim-plain", "--out", str(not_dir)], 2, f"{not_dir}: not a directory"),
        (
            ["genome", "random", "--out", str(not_dir / "g.npz")],
            1,
            f"{not_dir / 'g.npz'}: {not_dir} is not a directory (ENOTDIR)",
        ),
    ]
    for args, status, needle in cases:
        r = mav_gs(*args)
        line = one_error_line(r.stderr)
        assert r.returncode == status and needle in line, (args, r.returncode, line)
    assert not_dir.read_text() == "x"


def test_permission_denied_and_out_of_memory_name_the_file_and_exit_1(tmp_path, monkeypatch, capsys):
    """Root ignores file modes, so EACCES is made by the temporary file's creation failing as it would."""
    import ground_station.genome_cmd
    from ground_station.cli import main

    def denied(*a, **kw):
        raise PermissionError(errno.EACCES, "Permission denied", str(tmp_path / ".g.npz.abc.tmp"))

    monkeypatch.setattr("maps.files.tempfile.mkstemp", denied)  # the one atomic-write helper
    assert main(["genome", "random", "--out", str(tmp_path / "g.npz")]) == 1
    assert capsys.readouterr().err == f"mav-gs: error: {tmp_path / 'g.npz'}: Permission denied (EACCES)\n"
    assert list(tmp_path.iterdir()) == []

    def huge(*a, **kw):
        raise MemoryError(
            "Unable to allocate 74.5 GiB for an array with shape (10000000000,) and data type float64"
        )

    monkeypatch.setattr(ground_station.genome_cmd, "save_genome", huge)
    assert main(["genome", "random", "--out", str(tmp_path / "g.npz")]) == 1
    assert capsys.readouterr().err == (
        "mav-gs: error: out of memory: Unable to allocate 74.5 GiB for an array "
        "with shape (10000000000,) and data type float64\n"
    )


def test_swarm_programs_report_os_and_memory_errors_in_one_line(tmp_path, capsys):
    """``sitl.proc.run_main`` (mav-sitl, mav-autopilot, mav-swarm): the same line and exit status."""
    import signal

    from sitl.proc import run_main

    saved = {sig: signal.getsignal(sig) for sig in (signal.SIGTERM, signal.SIGHUP)}  # run_main sets them
    try:

        def full():
            raise OSError(errno.ENOSPC, "No space left on device", str(tmp_path / "outcome.json"))

        assert run_main("mav-swarm", full) == 1
        assert (
            capsys.readouterr().err
            == f"mav-swarm: error: {tmp_path / 'outcome.json'}: No space left on device (ENOSPC)\n"
        )

        def big():
            raise MemoryError()

        assert run_main("mav-sitl", big) == 1
        assert capsys.readouterr().err == "mav-sitl: error: out of memory\n"
    finally:
        for sig, handler in saved.items():
            signal.signal(sig, handler)


# ----------------------------------------------------------------------------------------------
# Config bounds
# ----------------------------------------------------------------------------------------------
BOUNDS = [
    ("ga", "population", POPULATION_MAX),
    ("budget", "tests", TESTS_MAX),
    ("network", "hidden", HIDDEN_MAX),
    ("budget", "generations", GENERATIONS_MAX),
    ("budget", "runs", RUNS_MAX),
]


def _experiment_file(tmp_path: Path, **values: int) -> Path:
    """prelim-plain as a run would record it, with some key lines set to ``values`` (every key
    name is unique across the sections, and the record writes each one on a line of its own)."""
    text = to_toml(load_experiment("prelim-plain"))
    for key, value in values.items():
        text, n = re.subn(rf"^{key} = .*$", f"{key} = {value}", text, flags=re.M)
        assert n == 1, key
    path = tmp_path / f"{'-'.join(values)}-{'-'.join(map(str, values.values()))}.toml"
    path.write_text(text)
    return path


@pytest.mark.parametrize("section,key,bound", BOUNDS, ids=[b[1] for b in BOUNDS])
def test_memory_sizing_keys_are_bounded_by_name(tmp_path, section, key, bound):
    """At its bound a key is accepted; above it the file and the dotted key are named, with why."""
    helpers = {"parents": bound // 5, "copies": 5} if key == "population" else {}
    at_bound = _experiment_file(tmp_path, **{key: bound}, **helpers)
    cfg = loads_experiment(at_bound.read_text(), source=str(at_bound))
    assert getattr(getattr(cfg, section), key) == bound
    for huge in (bound + 1, 10**9, 10**12):
        path = _experiment_file(tmp_path, **{key: huge})
        with pytest.raises(
            ConfigError,
            match=rf"^{re.escape(str(path))}: '{section}\.{key}' must be <= {bound} "
            rf"\(.+\), got {huge}$",
        ):
            loads_experiment(path.read_text(), source=str(path))


def test_the_papers_values_are_well_inside_the_bounds():
    """Population x 100, tests x 50, hidden x 50, generations x 20, flights x 40 of every shipped
    experiment still fit."""
    for name, _ in list_experiments() + list_variants():
        cfg = load_experiment(name)
        assert cfg.ga.population * 100 <= POPULATION_MAX and cfg.budget.tests * 50 <= TESTS_MAX, name
        assert cfg.network.hidden * 50 <= HIDDEN_MAX and cfg.budget.generations * 20 <= GENERATIONS_MAX, name
        assert recorded_flights(cfg.budget.generations, cfg.record.flights_every) * 40 <= FLIGHTS_MAX, name


def test_recorded_flights_and_mutation_range_are_bounded():
    cfg = load_experiment("B-fixed")
    assert with_overrides(cfg, flights_every=6).record.flights_every == 6  # 0, 6, ..., 4998 and 4999: 835
    with pytest.raises(
        ConfigError,
        match=r"'record\.flights_every' = 4 records 1251 flights over "
        r"budget\.generations = 5000; at most 1000",
    ):
        with_overrides(cfg, flights_every=4)
    with pytest.raises(ConfigError, match=r"'ga\.mutation_range' must be <= 1000 \(genes must stay finite\)"):
        with_overrides(cfg, mutation_range=1e308)


def test_mav_gs_refuses_huge_values_in_one_line(tmp_path):
    r = mav_gs("evolve", "-e", "prelim-plain", "--generations", str(10**12), "--out", str(tmp_path / "run"))
    line = one_error_line(r.stderr)
    assert (
        r.returncode == 2 and "'budget.generations' must be <= 100000" in line and "got 1000000000000" in line
    )
    path = _experiment_file(tmp_path, population=10**8)
    r = mav_gs("evolve", "-e", str(path), "--out", str(tmp_path / "run"))
    line = one_error_line(r.stderr)
    assert r.returncode == 2 and f"{path}: 'ga.population' must be <= 10000" in line
    r = mav_gs("genome", "random", "--hidden", str(10**9), "--out", str(tmp_path / "g.npz"))
    assert r.returncode == 2 and "--hidden must be in 1..1000" in one_error_line(r.stderr)
    assert not (tmp_path / "run").exists() and not (tmp_path / "g.npz").exists()


# ----------------------------------------------------------------------------------------------
# Genome files: every field of the wrong dtype, shape or value
# ----------------------------------------------------------------------------------------------
def _genome_file(**kw) -> GenomeFile:
    lay = layout_for(False)
    return GenomeFile(genome=np.linspace(-1, 1, lay.genome_length), layout=lay, experiment="t", **kw)


BAD_FIELDS = {
    "format int": ("format", np.array(5), "must be the string 'mavswarm-genome', got int64"),
    "format bytes": (
        "format",
        np.array(b"mavswarm-genome"),
        "must be the string 'mavswarm-genome', got |S15",
    ),
    "format array": ("format", np.array(["mavswarm-genome"] * 2), "must be the string 'mavswarm-genome'"),
    "model_version string": ("model_version", np.array("one"), "must be an integer, got <U3"),
    "model_version float": ("model_version", np.array(1.5), "must be an integer, got float64"),
    "model_version array": ("model_version", np.array([1, 1]), "must be an integer, got int64 of shape (2,)"),
    "model_version other": ("model_version", np.array(7), "is 7; this mavswarm flies model version 1"),
    "layout strings": ("layout", np.array(["7", "15", "2"]), "must be three integers"),
    "layout floats": ("layout", np.array([7.0, 15.5, 2.0]), "must be three integers"),
    "layout 2-D": ("layout", np.array([[7, 15, 2]]), "must be three integers"),
    "layout no hidden": ("layout", np.array([7, 0, 2]), "must be three integers"),
    "genome strings": ("genome", np.array(["a"] * 152), "must be float64, got <U1"),
    "genome bool": ("genome", np.ones(152, bool), "must be float64, got bool"),
    "genome complex": ("genome", np.ones(152, complex), "must be float64, got complex128"),
    "genome float32": ("genome", np.ones(152, np.float32), "must be float64, got float32"),
    "genome int": ("genome", np.ones(152, np.int64), "must be float64, got int64"),
    "genome 2-D": ("genome", np.ones((1, 152)), "has shape (1, 152), feedforward 7-15-2 needs (152,)"),
    "genome NaN": (
        "genome",
        np.r_[np.ones(151), np.nan],
        "has 1 non-finite genes (the first, gene 151, is nan)",
    ),
    "genome inf": (
        "genome",
        np.r_[np.inf, np.ones(151)],
        "has 1 non-finite genes (the first, gene 0, is inf)",
    ),
    "fitness string": ("fitness", np.array("high"), "must be a finite float64 scalar or NaN"),
    "fitness array": ("fitness", np.array([1.0, 2.0]), "must be a finite float64 scalar or NaN"),
    "fitness inf": ("fitness", np.array(np.inf), "must be a finite float64 scalar or NaN"),
    "experiment int": ("experiment", np.array(3), "must be a string, got int64"),
    "experiment array": ("experiment", np.array(["a", "b"]), "must be a string, got <U1 of shape (2,)"),
    "provenance int": ("provenance", np.array(3), "must be a string holding a JSON object, got int64"),
    "provenance list": (
        "provenance",
        np.array("[1, 2]"),
        "must be a string holding a JSON object, got JSON list",
    ),
    "provenance NaN": ("provenance", np.array('{"fitness": NaN}'), "is not JSON with finite numbers"),
    "provenance junk": ("provenance", np.array("{"), "is not JSON with finite numbers"),
    "tag_trigger int": ("tag_trigger", np.array(1), "must be a string, got int64"),
    "unknown field": ("controller_v2", np.array("elman"), "is not one this mavswarm knows"),
}


@pytest.mark.parametrize("case", list(BAD_FIELDS))
def test_every_wrong_field_is_refused_naming_file_and_field(tmp_path, case):
    field, value, message = BAD_FIELDS[case]
    good = save_genome(tmp_path / "good.npz", _genome_file(tag_trigger="rising"))
    with np.load(good) as z:
        data = {k: z[k] for k in z.files}
    data[field] = value
    bad = tmp_path / "bad.npz"
    with open(bad, "wb") as fh:
        np.savez(fh, **data)
    with pytest.raises(GenomeError) as info:
        load_genome(bad)
    assert str(info.value).startswith(f"{bad}: field '{field}' ") and message in str(info.value), str(
        info.value
    )


def test_mav_gs_genome_show_of_a_bad_dtype_is_one_line(tmp_path):
    good = save_genome(tmp_path / "good.npz", _genome_file())
    with np.load(good) as z:
        data = {k: z[k] for k in z.files}
    data["model_version"] = np.array("one")
    np.savez(tmp_path / "bad.npz", **data)
    r = mav_gs("genome", "show", str(tmp_path / "bad.npz"))
    assert r.returncode == 2
    assert one_error_line(r.stderr) == (
        f"mav-gs: error: {tmp_path / 'bad.npz'}: field 'model_version' must be "
        "an integer, got <U3 of shape () 'one'"
    )


def test_every_committed_genome_file_still_loads():
    """The checks are strict, not new rules: every best.npz the project wrote reads back."""
    files = sorted((REPO / "results").rglob("best.npz"))
    assert len(files) > 100
    for path in files:
        with np.load(path) as z:
            assert set(z.files) <= set(FIELDS), path
        load_genome(path)


def test_provenance_with_nan_is_refused_on_save(tmp_path):
    with pytest.raises(GenomeError, match=r"g\.npz: provenance holds a NaN or infinite number"):
        save_genome(tmp_path / "g.npz", _genome_file(provenance={"fitness": float("nan")}))
    assert list(tmp_path.iterdir()) == []


# ----------------------------------------------------------------------------------------------
# No NaN in JSON
# ----------------------------------------------------------------------------------------------
def _strict_json(text: str):
    def refuse(name: str):
        raise AssertionError(f"{name} in JSON")

    return json.loads(text, parse_constant=refuse)


def test_nan_end_position_becomes_null():
    nan = float("nan")
    out = outcome_dict(
        map_name="plain",
        seed=0,
        cooperative=False,
        steps=5,
        target_state=0,
        target_pos_m=[nan, 1.0],
        end_reason=np.array([0, 1]),
        end_step=np.array([5, 3]),
        end_pos_m=np.array([[nan, 2.0], [np.inf, -np.inf]]),
        energy_left=np.array([nan, 1.0]),
        tag_distance_m=np.array([nan, nan]),
        extra={"late_steps": 0, "fitness": np.float64(nan)},
    )
    back = _strict_json(json.dumps(out, allow_nan=False))
    assert [m["end_position_m"] for m in back["mavs"]] == [[None, 2.0], [None, None]]
    assert back["mavs"][0]["energy_left"] is None and back["target"]["position_m"] == [None, 1.0]
    assert back["fitness"] is None and back["late_steps"] == 0
    assert json_safe({"a": [np.float32(np.inf), (1.5, np.int64(2))], "b": np.bool_(True)}) == {
        "a": [None, [1.5, 2]],
        "b": True,
    }


def test_mav_gs_replay_of_an_overflowing_genome_writes_null_positions(tmp_path):
    """Genes of 1e308 are finite (accepted) but overflow the network: the MAVs fly to NaN."""
    lay = layout_for(False)
    genome = save_genome(
        tmp_path / "huge.npz", GenomeFile(genome=np.full(lay.genome_length, 1e308), layout=lay)
    )
    r = mav_gs("replay", str(genome), "--map", "plain", "--json", "--record", str(tmp_path / "rec"))
    assert r.returncode == 0, r.stderr
    printed = _strict_json(r.stdout)
    written = _strict_json((tmp_path / "rec" / "outcome.json").read_text())
    assert printed == written
    assert [m["end_position_m"] for m in printed["mavs"]] == [[None, None]] * 4


def test_run_json_holds_no_nan(tmp_path):
    atomic_write_json(tmp_path / "x.json", {"per_generation": float("nan"), "n": [1, float("inf")]})
    assert _strict_json((tmp_path / "x.json").read_text()) == {"n": [1, None], "per_generation": None}


# ----------------------------------------------------------------------------------------------
# Ctrl-C while mav-gs imports its modules
# ----------------------------------------------------------------------------------------------
# What the installed ``mav-gs`` script runs, with a Ctrl-C delivered the moment MODULE is first
# imported (a signal to the process itself, exactly what the terminal sends).
_INTERRUPTED_ENTRY = textwrap.dedent("""
    import os, signal, sys

    class InterruptOn:
        def __init__(self, name):
            self.name = name

        def find_spec(self, name, path=None, target=None):
            if name == self.name:
                sys.meta_path.remove(self)
                os.kill(os.getpid(), signal.SIGINT)
            return None

    sys.meta_path.insert(0, InterruptOn(sys.argv[1]))
    from ground_station.cli import main
    sys.exit(main(sys.argv[2:]))
""")


@pytest.mark.parametrize("module", ["numpy", "numpy.linalg", "numba", "shapely", "evolve.config"])
def test_ctrl_c_during_the_imports_is_one_line_and_130(tmp_path, module):
    """numpy.linalg is the hard case: numpy's C start-up turns the KeyboardInterrupt into an
    ImportError and prints the interrupt's traceback on its way."""
    entry = tmp_path / "entry.py"
    entry.write_text(_INTERRUPTED_ENTRY)
    genome = save_genome(tmp_path / "g.npz", _genome_file())
    r = subprocess.run(
        [sys.executable, str(entry), module, "replay", str(genome), "--map", "plain"],
        capture_output=True,
        text=True,
        env=ENV,
        timeout=120,
    )
    assert (r.returncode, r.stderr, r.stdout) == (130, "mav-gs: interrupted\n", "")


def test_no_temporary_files_after_failed_atomic_writes(tmp_path, monkeypatch):
    """A write that fails mid-file (here: the disk is full at fsync) removes its temporary file,
    keeps the old file and names the real file."""
    target = tmp_path / "history.csv"
    target.write_text("old\n")

    def full(fd):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(rd.os, "fsync", full)
    with pytest.raises(OSError) as info:
        atomic_write_text(target, "new\n")
    assert info.value.errno == errno.ENOSPC and info.value.filename == str(target)
    assert target.read_text() == "old\n" and [p.name for p in tmp_path.iterdir()] == ["history.csv"]


def test_a_damaged_history_cell_and_a_huge_seed_are_one_line(tmp_path, capsys):
    from evolve import run_dir as rd

    h = tmp_path / "history.csv"
    h.write_text("generation,fitness_max\n0,1.5\n1,abc\n")
    with pytest.raises(
        rd.RunDirError, match=r"history\.csv: row 2, column 'fitness_max': not a number \('abc'\)"
    ):
        rd.read_history(h)
    from ground_station.cli import main

    g = tmp_path / "g.npz"
    assert main(["genome", "random", "--seed", "1", "--out", str(g)]) == 0
    capsys.readouterr()
    assert main(["replay", str(g), "--map", "plain", "--seed", str(2**64)]) == 2
    assert "--seed must be in [0, 2**63)" in capsys.readouterr().err
