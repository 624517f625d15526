"""The layers hold: the import contracts of ``pyproject.toml`` pass on the tree and refuse a planted
violation, no two project modules import each other in a cycle, no part is imported behind an
``except ImportError`` or a dynamic import, and the numba cache directory is keyed by every file a
kernel can depend on (``maps/jit.py``)."""

from __future__ import annotations

import ast
import json
import os
import shutil
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import grimp
import pytest

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = ("sitl", "autopilot", "evolve", "ground_station", "maps")


def _lint_imports_exe() -> str:
    """The ``lint-imports`` of this interpreter (import-linter is in the test extra: a missing one
    fails here, it is not skipped)."""
    beside = Path(sys.executable).with_name("lint-imports")
    exe = str(beside) if beside.exists() else shutil.which("lint-imports")
    assert exe, "lint-imports not found: pip install -e '.[test]'"
    return exe


def _lint_imports(cwd: Path) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": str(cwd)}  # grimp finds the packages under cwd, not another copy
    return subprocess.run(
        [_lint_imports_exe(), "--no-logo", "--no-cache"],
        cwd=cwd,
        env=env,
        capture_output=True,
        text=True,
        timeout=180,
    )


def _copy_tree(dest: Path) -> Path:
    for pkg in PACKAGES:
        shutil.copytree(ROOT / pkg, dest / pkg, ignore=shutil.ignore_patterns("__pycache__"))
    shutil.copy2(ROOT / "pyproject.toml", dest / "pyproject.toml")
    return dest


def _contract_names() -> dict[str, str]:
    import tomllib

    cfg = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["importlinter"]
    return {c["id"]: c["name"] for c in cfg["contracts"]}


def _flat(text: str) -> str:
    """import-linter wraps long contract names over lines."""
    return " ".join(text.split())


def test_contracts_pass_on_the_tree():
    cfg = (ROOT / "pyproject.toml").read_text()
    assert "ignore_imports" not in cfg, "a contract ignores an import: fix the import instead"
    r = _lint_imports(ROOT)
    assert r.returncode == 0, r.stdout + r.stderr
    out = _flat(r.stdout)
    for name in _contract_names().values():
        assert f"{_flat(name)} KEPT" in out or f"{_flat(name)}KEPT" in out, f"contract not checked: {name}"


# (file, line appended, id of the contract that must refuse it)
PLANTED = [
    ("sitl/world.py", "import ground_station", "ground-station-top"),
    ("autopilot/network.py", "from sitl import world", "policy"),
    ("autopilot/main.py", "import sitl.geometry", "autopilot-no-world"),
    ("sitl/geometry.py", "import sitl.bus", "sitl-layers"),
    ("evolve/trainer.py", "import evolve.study.report", "evolve-layers"),
    ("evolve/fitness.py", "import rerun", "rerun-in-ground-station"),
    ("maps/loader.py", "import sitl.params", "maps-bottom"),
]


@pytest.mark.parametrize(("path", "line", "contract"), PLANTED, ids=[p[2] for p in PLANTED])
def test_a_planted_violation_is_refused(tmp_path, path, line, contract):
    """The checker analyses the copy (the violation exists only there) and names the contract."""
    copy = _copy_tree(tmp_path)
    with open(copy / path, "a") as f:
        f.write(f"\n{line}  # planted by tests/test_layers.py\n")
    r = _lint_imports(copy)
    out = _flat(r.stdout)
    name = _flat(_contract_names()[contract])
    assert r.returncode != 0, out
    assert f"{name} BROKEN" in out or f"{name}BROKEN" in out, out


def test_a_new_module_must_be_given_its_layer(tmp_path):
    copy = _copy_tree(tmp_path)
    (copy / "sitl" / "unplaced.py").write_text('"""A module no contract places."""\n')
    r = _lint_imports(copy)
    assert r.returncode != 0 and "sitl.unplaced" in r.stdout, r.stdout


def _strongly_connected(graph: dict[str, set[str]]) -> list[list[str]]:
    """Tarjan's components of ``graph`` (iterative: the import graph is deep)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    out: list[list[str]] = []
    for root in sorted(graph):
        if root in index:
            continue
        work = [(root, iter(sorted(graph[root])))]
        index[root] = low[root] = len(index)
        stack.append(root)
        on_stack.add(root)
        while work:
            v, it = work[-1]
            w = next(it, None)
            if w is not None:
                if w not in index:
                    index[w] = low[w] = len(index)
                    stack.append(w)
                    on_stack.add(w)
                    work.append((w, iter(sorted(graph[w]))))
                elif w in on_stack:
                    low[v] = min(low[v], index[w])
                continue
            work.pop()
            if work:
                low[work[-1][0]] = min(low[work[-1][0]], low[v])
            if low[v] == index[v]:
                comp = []
                while True:
                    w = stack.pop()
                    on_stack.discard(w)
                    comp.append(w)
                    if w == v:
                        break
                out.append(sorted(comp))
    return out


def test_no_import_cycles_between_project_modules():
    g = grimp.build_graph(*PACKAGES, cache_dir=None)
    graph = {m: set(g.find_modules_directly_imported_by(m)) - {m} for m in g.modules}
    assert len(graph) > 50  # the whole project was read
    cycles = [c for c in _strongly_connected(graph) if len(c) > 1]
    lines = []
    for comp in cycles:
        a, b = comp[0], next(m for m in comp[1:] if g.find_shortest_chain(comp[0], m))
        chain = g.find_shortest_chain(a, b) + g.find_shortest_chain(b, a)[1:]
        lines.append(" -> ".join(chain))
    assert not cycles, "import cycles:\n" + "\n".join(lines)


def test_strongly_connected_finds_a_cycle():
    assert _strongly_connected({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"], ["d"]]


# The one dynamic import allowed: the plugin mechanism (``maps.plugins.import_user_module`` imports the
# module a genome or experiment file names, ``module:Name``, for a controller or a fitness function).
ALLOWED_DYNAMIC = {("maps/plugins.py", "import_user_module")}
_DYNAMIC = {
    "import_module",
    "__import__",
    "spec_from_file_location",
    "module_from_spec",
    "SourceFileLoader",
    "run_module",
    "run_path",
    "reload",
}
_HIDING = {"ImportError", "ModuleNotFoundError"}


def _names(node: ast.AST | None) -> set[str]:
    if node is None:
        return set()
    return {
        n.id if isinstance(n, ast.Name) else n.attr
        for n in ast.walk(node)
        if isinstance(n, (ast.Name, ast.Attribute))
    }


def _findings(path: Path, rel: str) -> list[str]:
    tree = ast.parse(path.read_text(), filename=rel)
    found = []

    def visit(node: ast.AST, func: str) -> None:
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
            func = node.name
        if isinstance(node, ast.ExceptHandler) and _names(node.type) & _HIDING:
            found.append(f"{rel}:{node.lineno} except {', '.join(sorted(_names(node.type) & _HIDING))}")
        if isinstance(node, ast.Call) and _names(node.func) & _DYNAMIC and (rel, func) not in ALLOWED_DYNAMIC:
            found.append(f"{rel}:{node.lineno} dynamic import ({ast.unparse(node.func)}) in {func}")
        for child in ast.iter_child_nodes(node):
            visit(child, func)

    visit(tree, "<module>")
    return found


def test_no_hidden_or_dynamic_imports():
    found = []
    for pkg in PACKAGES:
        for path in sorted((ROOT / pkg).rglob("*.py")):
            found += _findings(path, path.relative_to(ROOT).as_posix())
    assert not found, "\n".join(found)
    # The allowed call site exists (an allowance for code that is gone would hide a new one there).
    src = (ROOT / "maps" / "plugins.py").read_text()
    assert "importlib.import_module(module)" in src


def test_the_checker_of_hidden_imports_can_fail(tmp_path):
    p = tmp_path / "x.py"
    p.write_text(
        textwrap.dedent("""
        import importlib
        try:
            import foo
        except (ImportError, OSError):
            foo = None
        def f():
            return importlib.import_module("bar"), __import__("baz")
    """)
    )
    assert len(_findings(p, "x.py")) == 3


# ---------------------------------------------------------------- the numba cache key (maps/jit.py)
_LIST_DISPATCHERS = """
import importlib, json, pkgutil, sys
from numba.core.dispatcher import Dispatcher
names = []
for pkg in {packages!r}:
    names.append(pkg)
    names += [m.name for m in pkgutil.walk_packages([pkg], pkg + ".")]
for name in sorted(names):  # alphabetical: autopilot.controller comes before anything imports maps.jit
    importlib.import_module(name)
import maps.jit as jit
seen = []
for name in sorted(names):
    for attr, obj in vars(sys.modules[name]).items():
        if isinstance(obj, Dispatcher) and obj.py_func.__module__ == name:
            cache = getattr(obj._cache, "_cache_path", None)
            seen.append([name, attr, obj.py_func.__code__.co_filename, cache])
print(json.dumps({{"root": str(jit._ROOT), "sources": jit.KERNEL_SOURCES, "cache_dir": jit.CACHE_DIR, "seen": seen}}))
"""


def _run_py(code: str, cwd: Path, extra_env: dict[str, str] | None = None) -> dict:
    env = {**os.environ, "PYTHONPATH": str(cwd), **(extra_env or {})}
    r = subprocess.run(
        [sys.executable, "-c", code], cwd=cwd, env=env, capture_output=True, text=True, timeout=300
    )
    assert r.returncode == 0, r.stderr[-3000:]
    return json.loads(r.stdout.strip().splitlines()[-1])


def test_every_kernel_caches_into_the_digest_of_its_own_sources():
    """After every project module is imported, every numba dispatcher defined in the project has
    its source file among the digested files and caches into the digest directory."""
    got = _run_py(_LIST_DISPATCHERS.format(packages=PACKAGES), ROOT)
    sources = set(got["sources"])
    assert {
        "maps/jit.py",
        "maps/constants.py",
        "sitl/params.py",
        "sitl/world.py",
        "evolve/evaluator.py",
        "autopilot/network.py",
        "autopilot/elman.py",
    } <= sources
    assert len(got["seen"]) > 20
    for module, attr, filename, cache in got["seen"]:
        rel = Path(filename).resolve().relative_to(got["root"]).as_posix()
        assert rel in sources, f"{module}.{attr}: {rel} is not digested"
        assert cache is not None and cache.startswith(got["cache_dir"]), (
            f"{module}.{attr} caches into {cache}"
        )


_DIGEST = (
    'import json, maps.jit as j; print(json.dumps({"sources": j.KERNEL_SOURCES, "cache_dir": j.CACHE_DIR}))'
)


def test_a_new_kernel_module_changes_the_cache_key(tmp_path):
    copy = _copy_tree(tmp_path / "tree")
    env = {"NUMBA_CACHE_DIR": str(tmp_path / "nc")}
    here = _run_py(_DIGEST, ROOT, env)
    before = _run_py(_DIGEST, copy, env)
    assert before == here  # the key depends on the sources' content, not on where they lie
    (copy / "evolve" / "planted.py").write_text(
        "from maps.jit import kernel\n\n\n@kernel\ndef f(x):\n    return x\n"
    )
    after = _run_py(_DIGEST, copy, env)
    assert "evolve/planted.py" in after["sources"] and after["cache_dir"] != before["cache_dir"]
    with open(copy / "maps" / "constants.py", "a") as f:  # a constant a kernel reads is part of the key too
        f.write("\n# edited\n")
    assert _run_py(_DIGEST, copy, env)["cache_dir"] != after["cache_dir"]


def test_the_cache_key_scan_is_cheap():
    import maps.jit as jit

    times = []
    for _ in range(5):
        t0 = time.perf_counter()
        assert jit.kernel_sources() == jit.KERNEL_SOURCES
        times.append(time.perf_counter() - t0)
    assert sorted(times)[2] < 0.25, times  # measured ~4 ms; generous for a loaded CI machine
