"""The packages' layers, read from their source with ``ast`` (nothing is imported): the library packages
(trainer, export, emulator, firmware) never import the CLI package ``nestrelay``, and no import circle
runs inside trainer/. Every import statement counts, a function's own as much as a module's, except
those under ``if TYPE_CHECKING:`` (annotations only: never run)."""

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
LIBRARIES = ("trainer", "export", "emulator", "firmware")
# drivers inside the library folders that sit above the CLI package, as hil_scripts/ does
DRIVERS = {"firmware.fuzz.run": "the fuzz driver: makes its seed export through the pipeline",
           "emulator.can.cgen": "the generator's command line (main) uses the CLI's one-line parser; "
                                "its generators return strings and import nothing of nestrelay"}


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _is_type_checking(node: ast.If) -> bool:
    test = node.test
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or \
        (isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING")


def _imports(tree: ast.AST, module: str) -> set[str]:
    """The modules ``tree`` imports (absolute names; relative imports resolved against ``module``)."""
    found: set[str] = set()

    def visit(node: ast.AST) -> None:
        if isinstance(node, ast.If) and _is_type_checking(node):
            for child in node.orelse:
                visit(child)
            return
        if isinstance(node, ast.Import):
            found.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                package = module.split(".")[: -node.level]
                base = ".".join([*package, base] if base else package)
            found.add(base)
            found.update(f"{base}.{alias.name}" for alias in node.names)   # `from pkg import module`
        for child in ast.iter_child_nodes(node):
            visit(child)

    visit(tree)
    return found


def import_graph(packages) -> dict[str, set[str]]:
    """``{module: the package modules it imports}`` over the ``packages`` folders' source files."""
    sources = {_module_name(p): p for pkg in packages for p in (ROOT / pkg).rglob("*.py")}
    graph = {}
    for name, path in sources.items():
        graph[name] = _imports(ast.parse(path.read_text(), str(path)), name)
    return graph


def find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One import circle among the graph's own modules (as a path that returns to its start), or None."""
    state: dict[str, int] = {}   # 1: on the current path, 2: done
    path: list[str] = []

    def walk(node: str) -> list[str] | None:
        state[node] = 1
        path.append(node)
        for nxt in sorted(graph[node] & graph.keys()):
            if state.get(nxt) == 1:
                return path[path.index(nxt):] + [nxt]
            if nxt not in state and (cycle := walk(nxt)):
                return cycle
        path.pop()
        state[node] = 2
        return None

    for node in sorted(graph):
        if node not in state and (cycle := walk(node)):
            return cycle
    return None


@pytest.mark.parametrize("package", LIBRARIES)
def test_no_library_imports_the_cli_package(package):
    graph = import_graph([package])
    bad = {m: sorted(i for i in imps if i == "nestrelay" or i.startswith("nestrelay."))
           for m, imps in graph.items() if m not in DRIVERS}
    assert {m: i for m, i in bad.items() if i} == {}


def test_no_import_circle_inside_trainer():
    graph = import_graph(["trainer"])
    assert len(graph) > 10 and find_cycle(graph) is None, find_cycle(graph)


def test_the_cycle_finder_finds_a_circle():
    """The checks above can fail: a circle is found (and its path shown), a tree is not."""
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert find_cycle({"a": {"b", "c"}, "b": {"c"}, "c": {"numpy"}}) is None
    tree = ast.parse("from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    import x\ndef f():\n    import y\n")
    assert _imports(tree, "m") == {"typing", "typing.TYPE_CHECKING", "y"}


def test_firmware_is_the_lowest_layer():
    """The firmware package (its C binding, layout and the shared cffi builder every kernel uses) imports
    none of the other packages, so each of them may import it."""
    graph = import_graph(["firmware"])
    others = ("trainer", "export", "emulator", "nestrelay")
    bad = {m: sorted(i for i in imps if i.split(".")[0] in others) for m, imps in graph.items() if m not in DRIVERS}
    assert "firmware.cffi_kernel" in graph and {m: i for m, i in bad.items() if i} == {}
