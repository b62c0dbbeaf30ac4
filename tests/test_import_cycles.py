"""No import cycles among the project's modules (packages dgps, physics, robots).

Every import counts, at module level and inside functions alike: a function-local import only
moves a cycle from import time to call time, it does not remove the two modules' dependence on
each other. Imports under `if TYPE_CHECKING:` do not count (they never run). The graph is read off
the source with `ast`, nothing is imported: `import a.b` and `from a import b` (b a submodule)
are edges to the module a.b, `from a.b import name` (name no submodule) an edge to a.b, and a
package stands for its __init__.py.
"""
from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("dgps", "physics", "robots")


def project_modules(root: Path, packages: tuple[str, ...]) -> dict[str, Path]:
    """Module name -> source file for every .py file of `packages` under `root`
    ('dgps.task.reaching' -> dgps/task/reaching.py, 'dgps.lqg' -> dgps/lqg/__init__.py)."""
    modules = {}
    for pkg in packages:
        for path in sorted((root / pkg).rglob("*.py")):
            parts = list(path.relative_to(root).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts.pop()
            modules[".".join(parts)] = path
    return modules


def _is_type_checking(test: ast.expr) -> bool:
    """`TYPE_CHECKING` or `typing.TYPE_CHECKING`."""
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or \
        (isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING")


def _imports(tree: ast.AST):
    """Every Import / ImportFrom node of `tree`, skipping the bodies of `if TYPE_CHECKING:`."""
    stack = [tree]
    while stack:
        node = stack.pop()
        if isinstance(node, (ast.Import, ast.ImportFrom)):
            yield node
        if isinstance(node, ast.If) and _is_type_checking(node.test):
            stack.extend(node.orelse)
            continue
        stack.extend(ast.iter_child_nodes(node))


def _resolve(node: ast.Import | ast.ImportFrom, module: str, is_package: bool, known: dict) -> list[str]:
    """The project modules an import node of `module` refers to (external ones dropped)."""
    if isinstance(node, ast.Import):
        return [a.name for a in node.names if a.name in known]
    if node.level:  # relative: from the importing module's package, one level up per extra dot
        package = module if is_package else module.rpartition(".")[0]
        parts = package.split(".")
        parts = parts[:len(parts) - (node.level - 1)]
        base = ".".join(parts + ([node.module] if node.module else []))
    else:
        base = node.module or ""
    targets = []
    for alias in node.names:
        sub = f"{base}.{alias.name}"
        if sub in known:  # `from pkg import submodule`
            targets.append(sub)
        elif base in known:
            targets.append(base)
    return targets


def import_graph(root: Path, packages: tuple[str, ...]) -> dict[str, dict[str, int]]:
    """module -> {imported project module: line number of the first such import}."""
    known = project_modules(root, packages)
    graph: dict[str, dict[str, int]] = {}
    for module, path in known.items():
        tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
        edges = graph.setdefault(module, {})
        for node in _imports(tree):
            for target in _resolve(node, module, path.name == "__init__.py", known):
                if target != module:
                    edges[target] = min(edges.get(target, node.lineno), node.lineno)
    return graph


def strongly_connected_components(graph: dict[str, dict[str, int]]) -> list[list[str]]:
    """Tarjan's algorithm, iterative (no recursion limit): the components, each sorted."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    on_stack: set[str] = set()
    stack: list[str] = []
    components = []
    for start in sorted(graph):
        if start in index:
            continue
        index[start] = low[start] = len(index)
        stack.append(start)
        on_stack.add(start)
        work = [(start, iter(sorted(graph[start])))]
        while work:
            node, children = work[-1]
            for child in children:
                if child not in index:
                    index[child] = low[child] = len(index)
                    stack.append(child)
                    on_stack.add(child)
                    work.append((child, iter(sorted(graph.get(child, ())))))
                    break
                if child in on_stack:
                    low[node] = min(low[node], index[child])
            else:  # every child done
                work.pop()
                if work:
                    parent = work[-1][0]
                    low[parent] = min(low[parent], low[node])
                if low[node] == index[node]:
                    component = []
                    while True:
                        member = stack.pop()
                        on_stack.discard(member)
                        component.append(member)
                        if member == node:
                            break
                    components.append(sorted(component))
    return components


def _cycle_through(graph: dict[str, dict[str, int]], component: list[str]) -> list[str]:
    """One cycle inside `component`, from its first module back to it (breadth-first: a shortest one)."""
    members = set(component)
    start = component[0]
    came_from: dict[str, str] = {}
    frontier = [start]
    while frontier:
        nxt = []
        for node in frontier:
            for child in sorted(graph[node]):
                if child not in members:
                    continue
                if child == start:
                    path = [node]
                    while path[-1] != start:
                        path.append(came_from[path[-1]])
                    return [start, *reversed(path[:-1]), start]
                if child not in came_from:
                    came_from[child] = node
                    nxt.append(child)
        frontier = nxt
    raise AssertionError(f"no cycle through {start} in {component}")


def import_cycles(root: Path, packages: tuple[str, ...]) -> list[str]:
    """A description of each cycle (a strongly connected component of more than one module):
    'a -> b (a.py:3) -> a (b.py:12)', one cycle per component, plus the component's members."""
    graph = import_graph(root, packages)
    known = project_modules(root, packages)
    out = []
    for component in strongly_connected_components(graph):
        if len(component) < 2:
            continue
        cycle = _cycle_through(graph, component)
        steps = [cycle[0]] + [f"{b} ({known[a].relative_to(root)}:{graph[a][b]})" for a, b in zip(cycle, cycle[1:])]
        out.append(" -> ".join(steps) + (f"  [component: {', '.join(component)}]" if len(component) > len(cycle) - 1
                                           else ""))
    return out


def test_the_project_has_no_import_cycles():
    cycles = import_cycles(ROOT, PACKAGES)
    assert not cycles, "import cycles:\n  " + "\n  ".join(cycles)


def test_the_config_is_the_bottom_of_dgps():
    """dgps.config (the schema and its validation) imports no other dgps module, in functions
    neither: every part of dgps may import it. Below it only the robot and the physics packages."""
    graph = import_graph(ROOT, PACKAGES)
    assert not [m for m in graph["dgps.config"] if m.split(".")[0] == "dgps"], graph["dgps.config"]
    below = {m for m in graph["dgps.config"] if m != "robots" and not m.startswith("robots.")}
    assert below <= {"physics.distance"}, below


def test_the_graph_sees_every_package_and_its_imports():
    graph = import_graph(ROOT, PACKAGES)
    assert {"dgps.config", "dgps.task.reaching", "physics.distance", "robots.loader"} <= set(graph)
    assert "robots.loader" in graph["robots"]  # a relative import (`from .loader import ...`)
    assert "dgps.lqg" in graph["dgps.algo.dualist_bounds"]  # a package import counts as its __init__


def _write(root: Path, files: dict[str, str]) -> None:
    for name, text in files.items():
        path = root / name
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text)


def test_the_checker_finds_a_cycle_through_a_function_local_import(tmp_path):
    _write(tmp_path, {
        "pkg/__init__.py": "",
        "pkg/a.py": "from pkg import b\n",
        "pkg/b.py": "def f():\n    from pkg.a import thing\n    return thing\n",
        "pkg/c.py": "import pkg.a\n",  # imports into the cycle, not part of it
    })
    cycles = import_cycles(tmp_path, ("pkg",))
    assert cycles == ["pkg.a -> pkg.b (pkg/a.py:1) -> pkg.a (pkg/b.py:2)"]


def test_the_checker_resolves_relative_and_package_imports_and_skips_type_checking(tmp_path):
    _write(tmp_path, {
        "pkg/__init__.py": "from .sub import y\n",
        "pkg/sub/__init__.py": "",
        "pkg/sub/y.py": "from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    import pkg\nelse:\n    pass\n",
        "pkg/sub/z.py": "from .. import sub\nfrom ..sub import y\n",
        "pkg/loop1.py": "import pkg.loop2\n",
        "pkg/loop2.py": "import typing\nif typing.TYPE_CHECKING:\n    import pkg.loop1\nelse:\n"
                        "    from . import loop3\n",
        "pkg/loop3.py": "from pkg import loop1\n",
    })
    graph = import_graph(tmp_path, ("pkg",))
    assert graph["pkg"] == {"pkg.sub.y": 1}
    assert graph["pkg.sub.y"] == {}  # under TYPE_CHECKING
    assert graph["pkg.sub.z"] == {"pkg.sub": 1, "pkg.sub.y": 2}
    assert import_cycles(tmp_path, ("pkg",)) == [
        "pkg.loop1 -> pkg.loop2 (pkg/loop1.py:1) -> pkg.loop3 (pkg/loop2.py:5) -> pkg.loop1 (pkg/loop3.py:1)"]
