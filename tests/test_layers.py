"""The project's layers, read from the source (every import, including those inside functions).

* The ``avatarposer`` core (everything in ``avatarposer/`` except ``avatarposer/cli/``) never imports
  ``sim_eval`` or ``mjcf``; those two may import the core; only ``avatarposer/cli/`` uses all three.
* No library module imports the CLI layer.
* No import cycles among the project's modules, lazy imports inside functions included.
* ``argparse`` only in ``avatarposer/cli/`` (``scripts/`` and ``benchmarks/`` are not scanned).
* The core's rooms sit on floors (``FLOORS``, as ``avatarposer/__init__.py`` lists them): a module imports
  only from its own room or a room on a lower floor, never one above.
"""
from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("avatarposer", "mjcf", "sim_eval")
CLI = "avatarposer.cli"
# The core's rooms, lowest floor first: a room imports only from its own floor and those below.
FLOORS = (
    ("avatarposer.errors", "avatarposer.config", "avatarposer.atomic", "avatarposer._moved", "avatarposer._lazy"),
    ("avatarposer.geometry",),
    ("avatarposer.data",),
    ("avatarposer.headset",),
    ("avatarposer.evaluate",),
    ("avatarposer.learn",),
    ("avatarposer.runtime",),
    ("avatarposer.live",),
    ("avatarposer.demo", "avatarposer.view"),
    ("avatarposer.cli", "avatarposer.__main__"),
)


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def _sources() -> dict[str, Path]:
    """Module name -> file, for every module of the three packages."""
    return {_module_name(p): p for package in PACKAGES for p in sorted((ROOT / package).rglob("*.py"))}


MODULES = _sources()


def _in(module: str, package: str) -> bool:
    return module == package or module.startswith(package + ".")


def _project_module(name: str) -> str | None:
    """The project module that importing ``name`` loads (its longest known prefix), or None."""
    parts = name.split(".")
    for n in range(len(parts), 0, -1):
        candidate = ".".join(parts[:n])
        if candidate in MODULES:
            return candidate
    return None


def imports(module: str) -> list[tuple[str, int, str]]:
    """(imported name, line, statement) for every import in ``module``: top level, in functions and classes."""
    path = MODULES[module]
    tree = ast.parse(path.read_text(), str(path))
    package = module if path.name == "__init__.py" else module.rpartition(".")[0]
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found += [(alias.name, node.lineno, f"import {alias.name}") for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = ".".join(package.split(".")[:len(package.split(".")) - node.level + 1])
                source = ".".join(filter(None, (base, node.module)))
            else:
                source = node.module
            text = f"from {'.' * node.level}{node.module or ''} import {', '.join(a.name for a in node.names)}"
            found.append((source, node.lineno, text))
            # ``from package import submodule`` loads the submodule too.
            found += [(f"{source}.{a.name}", node.lineno, text) for a in node.names if f"{source}.{a.name}" in MODULES]
    return found


def _graph() -> dict[str, dict[str, tuple[int, str]]]:
    """module -> {imported project module: (line, statement)}."""
    graph: dict[str, dict[str, tuple[int, str]]] = {}
    for module in MODULES:
        edges = graph.setdefault(module, {})
        for name, line, text in imports(module):
            target = _project_module(name)
            # A package that contains ``module`` is always loaded before it: no edge.
            if target is not None and not _in(module, target):
                edges.setdefault(target, (line, text))
    return graph


def strongly_connected_components(graph: dict[str, dict]) -> list[list[str]]:
    """Tarjan's algorithm: the components of ``graph`` (node -> successors), each a sorted list."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    components: list[list[str]] = []

    def visit(node: str) -> None:
        index[node] = low[node] = len(index)
        stack.append(node)
        on_stack.add(node)
        for succ in graph.get(node, ()):
            if succ not in index:
                visit(succ)
                low[node] = min(low[node], low[succ])
            elif succ in on_stack:
                low[node] = min(low[node], index[succ])
        if low[node] == index[node]:
            component = []
            while True:
                member = stack.pop()
                on_stack.discard(member)
                component.append(member)
                if member == node:
                    break
            components.append(sorted(component))

    for node in sorted(graph):
        if node not in index:
            visit(node)
    return components


def _where(module: str, line: int, text: str) -> str:
    return f"{module} ({MODULES[module].relative_to(ROOT)}:{line}): {text}"


def _offenders(modules, bad_import) -> list[str]:
    """One line per import statement of ``modules`` that imports a name for which ``bad_import`` is true."""
    return sorted({_where(m, line, text) for m in modules for name, line, text in imports(m) if bad_import(name)})


def test_the_scan_sees_lazy_imports():
    """The scan finds imports inside functions, and resolves relative ones."""
    found = {name for name, _, _ in imports("avatarposer.evaluate.baselines")}
    assert "avatarposer.geometry.ik" in found and "torch" in found  # ``from .ik import refine_arms`` sits in a function
    assert {"avatarposer.cli.demo", "avatarposer.cli.train"} <= set(MODULES)


def test_core_never_imports_sim_eval_or_mjcf():
    core = [m for m in MODULES if _in(m, "avatarposer") and not _in(m, CLI)]
    bad = _offenders(core, lambda name: _in(name, "sim_eval") or _in(name, "mjcf"))
    assert not bad, "the avatarposer core imports sim_eval or mjcf (compose them in avatarposer/cli/):\n" + "\n".join(bad)


def test_libraries_never_import_the_cli_layer():
    libraries = [m for m in MODULES if not _in(m, CLI) and m != "avatarposer.__main__"]  # __main__ runs the CLI
    bad = _offenders(libraries, lambda name: _in(name, CLI))
    assert not bad, "library modules import the CLI layer avatarposer.cli:\n" + "\n".join(bad)


def test_argparse_only_in_the_cli_layer():
    bad = _offenders([m for m in MODULES if not _in(m, CLI)], lambda name: _in(name, "argparse"))
    assert not bad, "argparse outside avatarposer/cli/ (move the parser there):\n" + "\n".join(bad)


def floor_of(module: str) -> int | None:
    """The floor (index into ``FLOORS``) of a core module, or None outside the core (and for the package root)."""
    return next((i for i, rooms in enumerate(FLOORS) if any(_in(module, room) for room in rooms)), None)


def test_every_core_module_has_a_floor():
    core = [m for m in MODULES if _in(m, "avatarposer") and m != "avatarposer"]
    assert not [m for m in core if floor_of(m) is None], "add these modules' room to FLOORS"


def test_rooms_import_only_from_their_floor_or_below():
    graph = _graph()
    bad = [_where(m, *graph[m][t]) + f"  (floor {floor_of(m)} imports floor {floor_of(t)})"
           for m in graph if floor_of(m) is not None for t in graph[m]
           if floor_of(t) is not None and floor_of(t) > floor_of(m)]
    assert not bad, "an import runs back up the floors (see FLOORS):\n" + "\n".join(sorted(bad))


def test_no_import_cycles():
    graph = _graph()
    cycles = [c for c in strongly_connected_components(graph) if len(c) > 1]
    lines = []
    for component in cycles:
        lines.append("cycle among " + ", ".join(component) + ":")
        lines += ["  " + _where(m, *graph[m][t]) for m in component for t in component if t in graph[m]]
    assert not cycles, "import cycles (lazy imports in functions count too):\n" + "\n".join(lines)


@pytest.mark.parametrize("graph, expected", [
    ({"a": {"b": 0}, "b": {"c": 0}, "c": {"a": 0}, "d": {"a": 0}}, [["a", "b", "c"], ["d"]]),
    ({"a": {"b": 0}, "b": {}}, [["b"], ["a"]]),
])
def test_cycle_finder(graph, expected):
    assert strongly_connected_components(graph) == expected
