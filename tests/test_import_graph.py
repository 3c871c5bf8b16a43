"""The import graph of ``ttsa3r_jax/`` and ``convert/`` (installed as ``ttsa3r_convert``), read with ``ast``: every
import counts, at the top of a module and inside functions alike. No import circles; no private name
(``from X import _name``) taken from another module; the protocols (``eval/``) and the trainer (``training/``)
never reach up into the application shell (``app/``); ``import ttsa3r_jax`` loads no ``app/`` module; the packages of
the test extra only (chex, torch, pytest) are never imported by the runtime."""

from __future__ import annotations

import ast
import warnings
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = {"ttsa3r_jax": ROOT / "ttsa3r_jax", "ttsa3r_convert": ROOT / "convert"}

# Known exceptions, each to be removed with the code that needs it (a stale entry is reported as a warning).
# importer -> imported private names (module.name) (none known)
ALLOWED_PRIVATE: dict = {}
# import circles, as sorted module lists (none known)
ALLOWED_CYCLES: list = []
# in pyproject's test extra, not in the runtime's dependencies
TEST_ONLY = ("chex", "torch", "pytest")


def _modules() -> dict:
    """``{module name: (path, is package)}`` of both packages."""
    out = {}
    for pkg, folder in PACKAGES.items():
        for path in sorted(folder.rglob("*.py")):
            parts = [pkg, *path.relative_to(folder).with_suffix("").parts]
            is_pkg = parts[-1] == "__init__"
            out[".".join(parts[:-1] if is_pkg else parts)] = (path, is_pkg)
    return out


MODULES = _modules()


def _owner(name: str):
    """The module of ours that ``name`` (a dotted import target) loads, or None (a third-party module)."""
    if name.startswith("convert.") or name == "convert":  # the repository folder's name is not importable installed
        raise AssertionError(f"import of {name!r}: the converter installs as ttsa3r_convert")
    while name and name not in MODULES:
        name = name.rpartition(".")[0]
    return name or None


def _imports(module: str):
    """``[(line, target module, imported name or None, top level?)]`` of every import statement in ``module``."""
    path, is_pkg = MODULES[module]
    tree = ast.parse(path.read_text(), str(path))
    top = {id(node) for node in tree.body}
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                target = _owner(alias.name)
                if target:
                    found.append((node.lineno, target, None, id(node) in top))
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = module.split(".") if is_pkg else module.split(".")[:-1]
                base = base[: len(base) - node.level + 1]
                source = ".".join(base + ([node.module] if node.module else []))
            else:
                source = node.module
            for alias in node.names:
                submodule = f"{source}.{alias.name}"
                if submodule in MODULES:
                    found.append((node.lineno, submodule, None, id(node) in top))
                else:
                    target = _owner(source)
                    if target:
                        found.append((node.lineno, target, alias.name, id(node) in top))
    return found


def _graph(top_level_only: bool = False) -> dict:
    return {m: {t for _, t, _, top in _imports(m) if t != m and (top or not top_level_only)} for m in MODULES}


def _cycles(graph: dict) -> list:
    """The strongly connected components with more than one module (Tarjan), each sorted."""
    index, low, stack, on_stack, out = {}, {}, [], set(), []

    def visit(v):
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(graph[v]):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return sorted(out)


def _a_circle(graph: dict, component: list) -> list:
    """One closed path through ``component``, e.g. ``[a, b, a]``, to print."""
    members, start = set(component), component[0]
    paths, seen = [[start]], {start}
    while paths:
        path = paths.pop(0)
        for w in sorted(graph[path[-1]] & members):
            if w == start:
                return path + [start]
            if w not in seen:
                seen.add(w)
                paths.append(path + [w])
    return component


def _where(graph_from: str, graph_to: str) -> str:
    lines = sorted({line for line, t, _, _ in _imports(graph_from) if t == graph_to})
    return f"{graph_from} -> {graph_to} (line {', '.join(map(str, lines))})"


def test_the_graph_sees_both_packages_and_function_local_imports():
    assert {"ttsa3r_jax.api", "ttsa3r_jax.app.cli", "ttsa3r_convert.converter"} <= set(MODULES)
    assert "ttsa3r_convert.converter" in _graph()["ttsa3r_jax.loading"]  # a lazy import inside load_model
    assert "ttsa3r_convert.converter" not in _graph(top_level_only=True)["ttsa3r_jax.loading"]
    assert _cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    assert _a_circle({"a": {"b"}, "b": {"c", "a"}, "c": {"a"}}, ["a", "b", "c"]) == ["a", "b", "a"]


def test_no_import_circles():
    graph = _graph()
    found = _cycles(graph)
    new = [c for c in found if c not in ALLOWED_CYCLES]
    report = []
    for comp in new:
        circle = _a_circle(graph, comp)
        report.append(" -> ".join(circle) + "\n    " + "\n    ".join(_where(a, b) for a, b in zip(circle, circle[1:])))
    assert not new, "import circles:\n" + "\n".join(report)
    stale = [c for c in ALLOWED_CYCLES if c not in found]
    if stale:
        warnings.warn(f"no longer circles, remove them from ALLOWED_CYCLES: {stale}", stacklevel=2)


def test_no_private_names_across_modules():
    found = {}
    for module in MODULES:
        for line, target, name, _ in _imports(module):
            if name and name.startswith("_") and not name.startswith("__") and target != module:
                found.setdefault(module, {})[f"{target}.{name}"] = line
    new = [
        f"{m}:{line} imports {n}"
        for m, names in sorted(found.items())
        for n, line in sorted(names.items())
        if n not in ALLOWED_PRIVATE.get(m, set())
    ]
    assert not new, "private names imported from other modules (make them public or move them):\n" + "\n".join(new)
    stale = [f"{m}: {n}" for m, names in ALLOWED_PRIVATE.items() for n in sorted(names) if n not in found.get(m, {})]
    if stale:
        warnings.warn(f"no longer imported, remove them from ALLOWED_PRIVATE: {stale}", stacklevel=2)


def _module_aliases(module: str) -> dict:
    """``{local name: our module}`` for the names a module binds to modules of ours by import."""
    path, is_pkg = MODULES[module]
    out = {}
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            for alias in node.names:
                if alias.asname and alias.name in MODULES:
                    out[alias.asname] = alias.name
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = module.split(".") if is_pkg else module.split(".")[:-1]
                base = base[: len(base) - node.level + 1]
                source = ".".join(base + ([node.module] if node.module else []))
            else:
                source = node.module
            for alias in node.names:
                if f"{source}.{alias.name}" in MODULES:
                    out[alias.asname or alias.name] = f"{source}.{alias.name}"
    return out


def private_attribute_uses(module: str) -> list:
    """``[(line, "module._name")]``: private names of another module of ours read as attributes
    (``geometry._matmul``)."""
    aliases = _module_aliases(module)
    path, _ = MODULES[module]
    found = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if (
            isinstance(node, ast.Attribute)
            and isinstance(node.value, ast.Name)
            and node.value.id in aliases
            and aliases[node.value.id] != module
            and node.attr.startswith("_")
            and not node.attr.startswith("__")
        ):
            found.append((node.lineno, f"{aliases[node.value.id]}.{node.attr}"))
    return found


def test_no_private_attributes_across_modules():
    bad = [f"{m}:{line} reads {name}" for m in MODULES for line, name in private_attribute_uses(m)]
    assert not bad, "private names of other modules read as attributes (make them public):\n" + "\n".join(bad)


def test_private_attribute_uses_are_found(tmp_path):
    # the check itself: a module reading another's private function is reported
    assert private_attribute_uses("ttsa3r_jax.core.sequence") == []
    probe = {"ttsa3r_jax.probe_a": (tmp_path / "a.py", False)}
    (tmp_path / "a.py").write_text("from . import geometry\n\n\ndef f(a, b):\n    return geometry._hidden(a, b)\n")
    MODULES.update(probe)
    try:
        assert private_attribute_uses("ttsa3r_jax.probe_a") == [(5, "ttsa3r_jax.geometry._hidden")]
    finally:
        del MODULES["ttsa3r_jax.probe_a"]


def test_protocols_and_training_never_import_the_application():
    bad = [
        _where(m, t)
        for m, targets in _graph().items()
        if m.startswith(("ttsa3r_jax.eval", "ttsa3r_jax.training"))
        for t in sorted(targets)
        if t.startswith("ttsa3r_jax.app")
    ]
    assert not bad, "eval/ and training/ must not import app/:\n" + "\n".join(bad)


def test_import_ttsa3r_jax_loads_no_application_module():
    graph, seen, todo = _graph(top_level_only=True), set(), ["ttsa3r_jax"]
    while todo:
        m = todo.pop()
        if m not in seen:
            seen.add(m)
            todo.extend(graph[m])
    assert not sorted(m for m in seen if m.startswith("ttsa3r_jax.app")), sorted(seen)


def test_the_runtime_never_imports_test_only_packages():
    bad = []
    for module, (path, _) in MODULES.items():
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            names = (
                [a.name for a in node.names]
                if isinstance(node, ast.Import)
                else [node.module]
                if isinstance(node, ast.ImportFrom) and not node.level
                else []
            )
            bad += [f"{module}:{node.lineno} imports {n}" for n in names if n.split(".")[0] in TEST_ONLY]
    assert not bad, "\n".join(bad)
