"""The paper study's shape (evolve/study/): small modules with a docstring each, no import of
ground_station or rerun, no ``except ImportError``, and no import cycle among its modules (imports
inside functions count: a cycle is a cycle whenever it closes)."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

STUDY = Path(__file__).resolve().parents[1] / "evolve" / "study"
MAX_LINES = 500


def _modules() -> dict[str, Path]:
    out = {}
    for p in sorted(STUDY.rglob("*.py")):
        rel = p.relative_to(STUDY.parents[1]).with_suffix("")
        name = ".".join(rel.parts).removesuffix(".__init__")
        out[name] = p
    return out


def _imports(path: Path, name: str) -> set[str]:
    """Every module ``path`` imports, at any depth of its code (``from . import x`` resolved)."""
    out = set()
    pkg = name if path.name == "__init__.py" else name.rsplit(".", 1)[0]
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.Import):
            out |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                base = ".".join(
                    pkg.split(".")[: len(pkg.split(".")) - node.level + 1] + ([base] if base else [])
                )
            out.add(base)
            out |= {f"{base}.{a.name}" for a in node.names}
    return out


def test_the_cycle_check_can_fail() -> None:
    graph = {"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}
    assert _cycle(graph) == ["a", "b", "c", "a"]
    assert _cycle({"a": {"b"}, "b": set()}) is None


def _cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One import cycle of ``graph`` as a path that closes, or None."""
    state: dict[str, int] = {}

    def visit(n: str, path: list[str]) -> list[str] | None:
        state[n] = 1
        for m in sorted(graph.get(n, ())):
            if state.get(m) == 1:
                return path[path.index(m) :] + [m]
            if m not in state and (found := visit(m, [*path, m])) is not None:
                return found
        state[n] = 2
        return None

    for n in sorted(graph):
        if n not in state and (found := visit(n, [n])) is not None:
            return found
    return None


def test_no_import_cycle_in_the_study() -> None:
    mods = _modules()
    graph = {n: {m for m in _imports(p, n) if m in mods and m != n} for n, p in mods.items()}
    assert _cycle(graph) is None, _cycle(graph)


@pytest.mark.parametrize("name", sorted(_modules()))
def test_module_is_small_documented_and_imports_no_top_layer(name: str) -> None:
    path = _modules()[name]
    src = path.read_text(encoding="utf-8")
    tree = ast.parse(src)
    assert len(src.splitlines()) <= MAX_LINES, name
    assert ast.get_docstring(tree), f"{name}: no docstring saying what the file owns"
    bad = {m for m in _imports(path, name) if m.split(".")[0] in ("ground_station", "rerun")}
    assert not bad, (name, bad)
    for node in ast.walk(tree):
        if isinstance(node, ast.ExceptHandler) and node.type is not None:
            names = {n.id for n in ast.walk(node.type) if isinstance(n, ast.Name)}
            assert not names & {"ImportError", "ModuleNotFoundError"}, f"{name}: except ImportError"
