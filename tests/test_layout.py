"""The layout of the package, read with ``ast``: few top-level modules, no oversized module outside the model's
layers, and each run setting declared in few places (the run specification and the user-facing signatures that
keep keywords), so that a new option is added once."""

from __future__ import annotations

import ast
from pathlib import Path

PACKAGE = Path(__file__).resolve().parent.parent / "ttsa3r_jax"
#: the settings that say how a sequence is reconstructed (fields of core/spec.RunSpec)
RUN_SETTINGS = ("pose_chaining", "read_only", "reset_pose", "revisit", "resets", "fusion")
#: the most places where one run setting may be declared as a parameter or a class field
MAX_DECLARATIONS = 4
MAX_TOP_LEVEL_MODULES = 12
MAX_LINES = 620  # ~600: a module a reader takes in whole
LARGE_BY_NATURE = ("model/",)  # the network's layers mirror the official modules


def _modules():
    return sorted(p for p in PACKAGE.rglob("*.py"))


def declarations(name: str) -> list[str]:
    """``["path:line", ...]`` where ``name`` is a function parameter or a class field (an annotated or assigned
    name in a class body)."""
    found = []
    for path in _modules():
        tree = ast.parse(path.read_text(), str(path))
        rel = path.relative_to(PACKAGE)
        for node in ast.walk(tree):
            if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef | ast.Lambda):
                a = node.args
                for arg in (*a.posonlyargs, *a.args, *a.kwonlyargs):
                    if arg.arg == name:
                        found.append(f"{rel}:{node.lineno}")
            elif isinstance(node, ast.ClassDef):
                for item in node.body:
                    target = item.target if isinstance(item, ast.AnnAssign) else None
                    if isinstance(target, ast.Name) and target.id == name:
                        found.append(f"{rel}:{item.lineno}")
    return found


def test_each_run_setting_is_declared_in_few_places():
    report = {name: declarations(name) for name in RUN_SETTINGS}
    assert all(report.values()), report  # the check reads the tree: every setting is declared somewhere
    assert any("core/spec.py" in where for where in report["revisit"])
    too_many = {name: places for name, places in report.items() if len(places) > MAX_DECLARATIONS}
    assert not too_many, f"run settings declared in more than {MAX_DECLARATIONS} places: {too_many}"


def test_declarations_are_found():
    assert declarations("spec")  # the entry points take a RunSpec
    assert declarations("no_such_setting_anywhere") == []


def test_few_top_level_modules():
    top = sorted(p.name for p in PACKAGE.glob("*.py") if p.name != "__init__.py")
    assert len(top) <= MAX_TOP_LEVEL_MODULES, top


def test_no_oversized_module():
    big = {}
    for path in _modules():
        rel = path.relative_to(PACKAGE).as_posix()
        n = len(path.read_text().splitlines())
        if n > MAX_LINES and not rel.startswith(LARGE_BY_NATURE):
            big[rel] = n
    assert not big, f"modules over {MAX_LINES} lines (split them by what they do): {big}"


def test_the_compatibility_run_installs_the_test_extra_but_torch():
    """``make test-compat`` installs the test extra of pyproject.toml without torch (and ruff, which only lints):
    a test dependency added to the extra and not there would make its tests skip or fail in that run only."""
    import re
    import tomllib

    root = Path(__file__).resolve().parents[1]
    extra = tomllib.loads((root / "pyproject.toml").read_text())["project"]["optional-dependencies"]["test"]
    found = re.search(r"^COMPAT_TEST_PKGS := (.*?)(?<!\\)$", (root / "Makefile").read_text(), re.S | re.M)
    assert found, "COMPAT_TEST_PKGS not found in the Makefile"

    def names(reqs):
        return {re.split(r"[<>=!~\[ ;]", r.strip("'\""), maxsplit=1)[0].lower() for r in reqs}

    compat = names(found.group(1).replace("\\\n", " ").split())
    assert compat == names(extra) - {"torch", "ruff"}, (sorted(compat), sorted(names(extra)))
