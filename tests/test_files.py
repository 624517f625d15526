"""maps.files: the one atomic-write helper (a failed write keeps the old file, leaves no temporary
file and names the real path), and no other module renames files into place by itself."""

from __future__ import annotations

import ast
import errno
from pathlib import Path

import numpy as np
import pytest

from maps import files

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = ("sitl", "autopilot", "evolve", "ground_station", "maps")


def test_atomic_path_renames_on_success_and_keeps_the_old_file_on_failure(tmp_path):
    target = tmp_path / "grid.npz"
    target.write_bytes(b"old")
    with files.atomic_path(target, suffix=".npz") as tmp:
        assert tmp.parent == tmp_path and tmp.name.endswith(".npz") and tmp != target
        np.savez(tmp, a=np.arange(3))
    with np.load(target) as z:
        assert z["a"].tolist() == [0, 1, 2]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["grid.npz"]

    with pytest.raises(RuntimeError), files.atomic_path(target) as tmp:
        tmp.write_bytes(b"half")
        raise RuntimeError("writer failed")
    with np.load(target) as z:
        assert z["a"].tolist() == [0, 1, 2]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["grid.npz"]


def test_a_failed_rename_names_the_real_file_and_leaves_nothing(tmp_path, monkeypatch):
    target = tmp_path / "flight.rrd"

    def refuse(src, dst):
        raise OSError(errno.EROFS, "Read-only file system", str(src))

    monkeypatch.setattr(files.os, "replace", refuse)
    with pytest.raises(OSError) as info, files.atomic_path(target, suffix=".rrd") as tmp:
        tmp.write_bytes(b"data")
    assert info.value.errno == errno.EROFS and info.value.filename == str(target)
    assert list(tmp_path.iterdir()) == []
    with pytest.raises(OSError) as info:
        files.atomic_write_text(target, "x")
    assert info.value.filename == str(target) and list(tmp_path.iterdir()) == []


def test_written_files_get_the_mode_open_would_give(tmp_path):
    files.atomic_write_json(tmp_path / "a.json", {"x": float("nan")})
    with files.atomic_path(tmp_path / "b.bin") as tmp:
        tmp.write_bytes(b"1")
    for name in ("a.json", "b.bin"):
        assert (tmp_path / name).stat().st_mode & 0o777 == files.FILE_MODE
    assert (tmp_path / "a.json").read_text() == '{\n  "x": null\n}\n'


def test_no_module_but_maps_files_renames_a_file_into_place():
    """One atomic-write helper: every other ``os.replace`` in project code is a finding, except the
    run directory's rename of a whole directory (``evolve.run_dir.rename_experiment``)."""
    found = []
    for pkg in PACKAGES:
        for path in sorted((ROOT / pkg).rglob("*.py")):
            rel = path.relative_to(ROOT).as_posix()
            for node in ast.walk(ast.parse(path.read_text(), rel)):
                if (
                    isinstance(node, ast.Call)
                    and isinstance(node.func, ast.Attribute)
                    and node.func.attr in ("replace", "rename")
                    and isinstance(node.func.value, ast.Name)
                    and node.func.value.id == "os"
                ):
                    found.append(f"{rel}:{node.lineno}")
    allowed = {"maps/files.py"}
    rest = [f for f in found if f.split(":")[0] not in allowed]
    assert len(rest) == 1 and rest[0].startswith("evolve/run_dir.py:"), rest
