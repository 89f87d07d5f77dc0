"""The modules of locomon_edge.frames import each other without a cycle (read by AST, nothing imported):
the BLF reader needs only the batch, the codec none of its siblings, and no sibling goes through the
package's ``__init__`` (which imports them all)."""

from __future__ import annotations

import ast
from pathlib import Path

import locomon_edge

PACKAGE = Path(locomon_edge.__file__).resolve().parent / "frames"
QUALNAME = "locomon_edge.frames"


def sibling_imports(path: Path) -> set[str]:
    """The modules of the package that ``path`` imports anywhere in its body (also inside functions);
    ``"__init__"`` for the package itself."""
    out: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.ImportFrom):
            if node.level == 1:
                base = node.module
            elif node.level == 0 and node.module and (node.module + ".").startswith(QUALNAME + "."):
                base = node.module[len(QUALNAME) + 1:] or None
            else:
                continue
            if base is None:  # from . import x  /  from locomon_edge.frames import x
                out.update(a.name if (PACKAGE / f"{a.name}.py").is_file() else "__init__" for a in node.names)
            else:
                out.add(base.split(".")[0])
        elif isinstance(node, ast.Import):
            for a in node.names:
                if a.name == QUALNAME:
                    out.add("__init__")
                elif a.name.startswith(QUALNAME + "."):
                    out.add(a.name[len(QUALNAME) + 1:].split(".")[0])
    return out


def import_graph() -> dict[str, set[str]]:
    return {p.stem: sibling_imports(p) for p in sorted(PACKAGE.glob("*.py"))}


def find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One cycle of ``graph`` as a list of modules (first == last), or None."""
    state: dict[str, int] = {}  # 1 = on the current path, 2 = done
    path: list[str] = []

    def visit(m: str) -> list[str] | None:
        state[m] = 1
        path.append(m)
        for n in sorted(graph.get(m, ())):
            if state.get(n) == 1:
                return path[path.index(n):] + [n]
            if n not in state and (c := visit(n)) is not None:
                return c
        path.pop()
        state[m] = 2
        return None

    for m in sorted(graph):
        if m not in state and (c := visit(m)) is not None:
            return c
    return None


def test_no_module_of_the_package_imports_a_sibling_in_a_cycle():
    graph = import_graph()
    assert set(graph) >= {"__init__", "batch", "codec", "dbc", "recordings", "blf"}
    assert find_cycle(graph) is None, find_cycle(graph)
    for m, deps in graph.items():
        assert m == "__init__" or "__init__" not in deps, f"{m} imports the package's __init__"


def test_each_module_imports_only_the_siblings_below_it():
    graph = import_graph()
    assert graph["batch"] == set()
    assert graph["codec"] == set()
    assert graph["blf"] == {"batch"}
    assert graph["dbc"] == {"codec"}
    assert graph["recordings"] == {"batch", "blf"}


def test_the_cycle_finder_finds_one():
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert find_cycle({"a": {"b"}, "b": set()}) is None


def test_the_numba_cache_digest_covers_the_jitted_modules_of_the_package():
    from locomon_edge import _numba_cache

    found = {p.relative_to(_numba_cache.PACKAGE).as_posix() for p in _numba_cache.jitted_modules()}
    assert {"frames/codec.py", "frames/blf.py"} <= found
    assert not found & {"frames/batch.py", "frames/dbc.py", "frames/recordings.py", "frames/__init__.py"}
