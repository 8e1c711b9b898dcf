"""Import layering of the package: the import-linter contracts in pyproject.toml, no private names
imported across subpackages, rooms (datasets, synth, store) entered only through their public names,
nothing importing the deprecated fastv2c.data, and no import cycles between fastv2c modules.

All of them read the source tree (``fastv2c/`` beside this folder); none imports the package's modules.
Imports made by string (``importlib.import_module("...")``) are invisible to import-linter and grimp;
the private-name test checks literal ``importlib.import_module`` arguments as well.
"""

from __future__ import annotations

import ast
import importlib.util
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = "fastv2c"
SOURCE = ROOT / PACKAGE
#: Underscore names that are public by convention.
ALLOWED_UNDERSCORE = {"__future__", "__version__"}


# --------------------------------------------------------------------------------------------------
# helpers


def _require_this_checkout():
    """lint-imports and grimp check the ``fastv2c`` that imports, which must be this tree's."""
    spec = importlib.util.find_spec(PACKAGE)
    origin = Path(spec.origin).resolve().parent if spec and spec.origin else None
    if origin != SOURCE.resolve():
        pytest.fail(f"import {PACKAGE} resolves to {origin}, not {SOURCE}: lint-imports and grimp would check that "
                    f"tree (install this checkout: pip install -e .)", pytrace=False)


def _modules():
    """``(module name, path, is_package)`` for every .py under fastv2c/."""
    out = []
    for path in sorted(SOURCE.rglob("*.py")):
        rel = path.relative_to(ROOT)
        if "__pycache__" in rel.parts:
            continue
        parts = list(rel.with_suffix("").parts)
        is_package = parts[-1] == "__init__"
        if is_package:
            parts = parts[:-1]
        out.append((".".join(parts), path, is_package))
    return out


def _unit(module: str) -> str:
    """The layer a module belongs to: ``fastv2c.<first component>`` (``fastv2c`` for the root package)."""
    return ".".join(module.split(".")[:2])


def _resolve_from(module: str, is_package: bool, node: ast.ImportFrom) -> str | None:
    """Absolute module of a ``from X import ...`` (relative imports resolved against ``module``)."""
    if node.level == 0:
        return node.module
    base = module.split(".") if is_package else module.split(".")[:-1]
    if node.level - 1 > len(base):
        return None
    base = base[:len(base) - (node.level - 1)]
    return ".".join(base + ([node.module] if node.module else []))


def _import_targets(module: str, is_package: bool, tree: ast.AST):
    """``(line, dotted target)`` for every import of a fastv2c name: ``import a.b`` gives ``a.b``,
    ``from a.b import c`` gives ``a.b.c``, ``importlib.import_module("a.b")`` gives ``a.b``."""
    def ours(name):
        return name == PACKAGE or name.startswith(PACKAGE + ".")

    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                if ours(alias.name):
                    yield node.lineno, alias.name
        elif isinstance(node, ast.ImportFrom):
            base = _resolve_from(module, is_package, node)
            if base and ours(base):
                for alias in node.names:
                    yield node.lineno, base if alias.name == "*" else f"{base}.{alias.name}"
        elif isinstance(node, ast.Call) and node.args:
            func = node.func
            name = func.attr if isinstance(func, ast.Attribute) else getattr(func, "id", None)
            arg = node.args[0]
            if name == "import_module" and isinstance(arg, ast.Constant) and isinstance(arg.value, str) \
                    and ours(arg.value):
                yield node.lineno, arg.value


def _private_imports():
    """Imports of an underscore module or attribute of another subpackage, as readable lines."""
    problems = []
    for module, path, is_package in _modules():
        tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
        for line, target in _import_targets(module, is_package, tree):
            parts = target.split(".")
            private = [p for p in parts[1:] if p.startswith("_") and p not in ALLOWED_UNDERSCORE]
            if private and _unit(target) != _unit(module):
                problems.append(f"{path.relative_to(ROOT)}:{line}: {module} imports private name "
                                f"{private[0]!r} ({target}) from {_unit(target)}")
    return problems


def _function_level_lines():
    """``{(module, line)}`` of the imports made inside a function (lazy imports)."""
    lines = set()
    for module, path, _ in _modules():
        tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
        for fn in ast.walk(tree):
            if isinstance(fn, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda)):
                for node in ast.walk(fn):
                    if isinstance(node, (ast.Import, ast.ImportFrom)):
                        lines.add((module, node.lineno))
    return lines


def _strongly_connected(nodes, successors):
    """Tarjan's algorithm, iterative: the strongly connected components of the graph."""
    index, low, on_stack, stack, comps = {}, {}, set(), [], []
    counter = 0
    for start in sorted(nodes):
        if start in index:
            continue
        work = [(start, iter(sorted(successors(start))))]
        index[start] = low[start] = counter
        counter += 1
        stack.append(start)
        on_stack.add(start)
        while work:
            v, it = work[-1]
            for w in it:
                if w not in index:
                    index[w] = low[w] = counter
                    counter += 1
                    stack.append(w)
                    on_stack.add(w)
                    work.append((w, iter(sorted(successors(w)))))
                    break
                if w in on_stack:
                    low[v] = min(low[v], index[w])
            else:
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
                    comps.append(sorted(comp))
    return comps


def _cycle_through(start, members, successors):
    """A shortest cycle ``start -> ... -> start`` inside ``members`` (breadth-first)."""
    parent = {}
    frontier = [start]
    while frontier:
        nxt = []
        for v in frontier:
            for w in sorted(successors(v)):
                if w not in members:
                    continue
                if w == start:
                    path = [v]
                    while path[-1] != start:
                        path.append(parent[path[-1]])
                    return path[::-1] + [start]  # start -> ... -> v -> start
                if w not in parent:
                    parent[w] = v
                    nxt.append(w)
        frontier = nxt
    return None


# --------------------------------------------------------------------------------------------------
# tests


def test_import_linter_contracts():
    """``lint-imports`` with the contracts in pyproject.toml passes (its report is shown on failure)."""
    pytest.importorskip("importlinter", reason="import-linter is in the test extra: pip install -e '.[test]'")
    _require_this_checkout()
    script = Path(sys.executable).with_name("lint-imports")
    cmd = [str(script)] if script.exists() else \
        [sys.executable, "-c", "from importlinter.cli import lint_imports_command; lint_imports_command()"]
    env = {**os.environ, "NO_COLOR": "1", "TERM": "dumb"}
    # --no-cache: no .import_linter_cache folder in the checkout. No timeout on purpose.
    proc = subprocess.run([*cmd, "--no-cache", "--no-logo", str(ROOT / "pyproject.toml")], cwd=ROOT, env=env,
                          capture_output=True, text=True)
    if proc.returncode != 0:
        pytest.fail(f"lint-imports failed (exit {proc.returncode}):\n{proc.stdout}\n{proc.stderr}", pytrace=False)


def test_walker_sees_private_imports(tmp_path):
    """The walker catches the forms it should and leaves same-subpackage imports alone."""
    src = ("from fastv2c.voxel.warp import _bad_flag\n"
           "from fastv2c.voxel import _core, warp as _warp\n"
           "import fastv2c.voxel._warp_kernels\n"
           "from ..voxel import _core\n"
           "from . import _helper\n"
           "from fastv2c import __version__\n"
           "def f():\n    importlib.import_module('fastv2c.voxel._core')\n")
    tree = ast.parse(src)
    targets = sorted(_import_targets("fastv2c.runtime.x", False, tree))
    assert targets == [(1, "fastv2c.voxel.warp._bad_flag"), (2, "fastv2c.voxel._core"), (2, "fastv2c.voxel.warp"),
                       (3, "fastv2c.voxel._warp_kernels"), (4, "fastv2c.voxel._core"),
                       (5, "fastv2c.runtime._helper"), (6, "fastv2c.__version__"), (8, "fastv2c.voxel._core")]


def test_cycle_finder():
    """The cycle helpers on a small graph: a -> b -> c -> a, c -> d, d -> d, e alone."""
    edges = {"a": {"b"}, "b": {"c"}, "c": {"a", "d"}, "d": {"d"}, "e": set()}
    comps = sorted(_strongly_connected(edges, edges.__getitem__))
    assert comps == [["a", "b", "c"], ["d"], ["e"]]
    assert _cycle_through("a", {"a", "b", "c"}, edges.__getitem__) == ["a", "b", "c", "a"]


def test_no_private_imports_across_subpackages():
    """No module imports an underscore module or attribute from another subpackage."""
    problems = _private_imports()
    if problems:
        pytest.fail("private names imported across subpackages (make them public or move the code):\n  "
                    + "\n  ".join(problems), pytrace=False)


#: Rooms whose public names are their package's ``__all__``: other rooms import only those.
ROOMS = ("datasets", "synth", "store")


def _literal_all(package_init: Path) -> list[str]:
    """The literal ``__all__ = [...]`` of a package's ``__init__.py``."""
    for node in ast.parse(package_init.read_text(encoding="utf-8")).body:
        if isinstance(node, ast.Assign) and any(getattr(t, "id", None) == "__all__" for t in node.targets):
            return list(ast.literal_eval(node.value))
    raise AssertionError(f"{package_init} has no literal __all__")


def _internal_room_imports():
    """Imports, from outside a room, of anything its ``__init__`` does not export, as readable lines."""
    public = {room: set(_literal_all(SOURCE / room / "__init__.py")) for room in ROOMS}
    problems = []
    for module, path, is_package in _modules():
        tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
        for line, target in _import_targets(module, is_package, tree):
            parts = target.split(".")
            if len(parts) < 3 or parts[1] not in ROOMS or _unit(target) == _unit(module):
                continue
            if parts[2] not in public[parts[1]]:
                problems.append(f"{path.relative_to(ROOT)}:{line}: {module} imports {target}; "
                                f"{parts[2]!r} is not in {_unit(target)}.__all__")
    return problems


def test_rooms_are_entered_through_their_public_names():
    """Outside a room, only the names (or public modules) its ``__init__.__all__`` lists are imported."""
    problems = _internal_room_imports()
    if problems:
        pytest.fail("imports of a room's internals (import from the room, or export the name):\n  "
                    + "\n  ".join(problems), pytrace=False)


def test_room_walker_flags_internal_modules(tmp_path):
    """The walker's rule on two imports: the room's public name passes, its internal module does not."""
    tree = ast.parse("from fastv2c.store import FrameStore\nfrom fastv2c.store.frame_store import FrameStore\n")
    targets = [t for _, t in _import_targets("fastv2c.eval.x", False, tree)]
    public = set(_literal_all(SOURCE / "store" / "__init__.py"))
    assert [t.split(".")[2] in public for t in targets] == [True, False]


def test_nothing_imports_the_deprecated_data_paths():
    """No module of the package (the root and __main__ included) imports fastv2c.data, and the
    import-linter contract that says so lists every top-level module but fastv2c.data."""
    import tomllib
    users = [f"{path.relative_to(ROOT)}:{line}" for module, path, is_package in _modules()
             if _unit(module) != "fastv2c.data"
             for line, target in _import_targets(module, is_package, ast.parse(path.read_text(encoding="utf-8")))
             if _unit(target) == "fastv2c.data"]
    assert not users, users
    contracts = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["importlinter"]["contracts"]
    sources = set(next(c for c in contracts if c["id"] == "no-deprecated-data")["source_modules"])
    top_level = {_unit(m) for m, _, _ in _modules()} - {"fastv2c", "fastv2c.data"}
    assert top_level <= sources, sorted(top_level - sources)


def test_no_import_cycles():
    """No cycle among fastv2c modules, imports inside functions included."""
    grimp = pytest.importorskip("grimp", reason="grimp comes with import-linter (test extra)")
    _require_this_checkout()
    graph = grimp.build_graph(PACKAGE, cache_dir=None)
    lazy = _function_level_lines()

    def successors(m):
        return graph.find_modules_directly_imported_by(m)

    def edge(a, b):
        details = graph.get_import_details(importer=a, imported=b)
        where = ", ".join(f"l.{d['line_number']}{' in a function' if (a, d['line_number']) in lazy else ''}"
                          for d in details) or "?"
        return f"{a} -> {b} ({where})"

    cycles = []
    for comp in _strongly_connected(graph.modules, successors):
        if len(comp) < 2:
            continue
        cycle = _cycle_through(comp[0], set(comp), successors)
        steps = "\n      ".join(edge(a, b) for a, b in zip(cycle, cycle[1:]))
        cycles.append(f"{len(comp)} modules in a cycle: {', '.join(comp)}\n    e.g.\n      {steps}")
    if cycles:
        pytest.fail("import cycles among fastv2c modules:\n  " + "\n  ".join(cycles), pytrace=False)
