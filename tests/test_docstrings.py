"""Every public function, method and class of the package has a docstring (issue 13: "units and
shapes in every public docstring"); in the core math modules, every callable that takes or returns
numpy arrays, and every dataclass that holds them, names a shape.

What is checked, and how (a mention, not its truth):
  * modules: every module of lpvds, lpvds.cli, lpvds.coordinator, lpvds.subsystem_worker and
    lpvds.runtime whose name has no leading underscore (``lpvds.cli.__main__`` would run the CLI),
    imported for real; one that needs an optional dependency that is missing (pinocchio, rerun) is
    skipped with ``pytest.importorskip``;
  * "defined in that module": the ``def`` and ``class`` statements of its own source (top level, and
    the methods of its public classes), so that names it imports are not counted; "public": no
    leading underscore (dunder methods included in that);
  * shapes: in CORE only, a function or method (``__call__`` included) whose parameter or return
    annotation names ``ndarray``, or with a parameter of one of ARRAY_PARAMS (the names the
    unannotated metrics give their arrays), and a class with a field annotated ``ndarray``, must have
    in its docstring the word "shape" or a parenthesised tuple of dimensions such as ``(N, n)``,
    ``(n,)`` or ``(K, n + p)``.
"""

from __future__ import annotations

import ast
import importlib
import pkgutil
import re
from pathlib import Path

import pytest

PACKAGES = ("lpvds", "lpvds.cli", "lpvds.coordinator", "lpvds.subsystem_worker", "lpvds.runtime")
OPTIONAL = ("pinocchio", "rerun")
#: the core math modules whose array functions must state shapes
CORE = ("data", "mixture", "subsystem", "composition", "certificate", "exact", "metrics", "speed", "field",
        "negotiation", "chordal")
#: parameter names that are arrays wherever the core uses them (x is not: exact.rational takes a float)
ARRAY_PARAMS = ("x_dot", "f_x", "a", "b", "t", "target", "q")

_DIM = r"[A-Za-z0-9_]+(?:(?:\s*[-+*/×·]\s*|\s+)[A-Za-z0-9_]+)*"
SHAPE = re.compile(rf"\(\s*{_DIM}\s*,(?:\s*{_DIM}\s*,)*(?:\s*{_DIM}\s*)?\)|\bshape\b")


def _modules() -> list[str]:
    names = []
    for pkg_name in PACKAGES:
        pkg = importlib.import_module(pkg_name)
        names.append(pkg_name)
        names += [f"{pkg_name}.{m.name}" for m in pkgutil.iter_modules(pkg.__path__)
                  if not m.name.startswith("_") and f"{pkg_name}.{m.name}" not in PACKAGES]
    return sorted(set(names))


MODULES = _modules()


def _import(name: str):
    """The module, or a skip (pytest.importorskip) when an optional dependency it imports is missing."""
    try:
        return importlib.import_module(name)
    except ModuleNotFoundError as e:
        root = (e.name or "").split(".")[0]
        if root in OPTIONAL:
            pytest.importorskip(root)
        raise


def _definitions(module, also=()):
    """(qualified name, ast node) of every public def and class in the module's own source (and of
    the methods named in ``also``)."""
    tree = ast.parse(Path(module.__file__).read_text(encoding="utf-8"))
    out = []

    def walk(body, prefix):
        for node in body:
            if (isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef))
                    and (not node.name.startswith("_") or (prefix and node.name in also))):
                out.append((prefix + node.name, node))
                if isinstance(node, ast.ClassDef):
                    walk(node.body, f"{prefix}{node.name}.")

    walk(tree.body, "")
    return out


def _uses_arrays(node) -> bool:
    if isinstance(node, ast.ClassDef):
        notes = [s.annotation for s in node.body if isinstance(s, ast.AnnAssign)]
    else:
        a = node.args
        notes = [p.annotation for p in a.posonlyargs + a.args + a.kwonlyargs if p.annotation is not None]
        notes += [node.returns] if node.returns is not None else []
        if any(p.arg in ARRAY_PARAMS for p in a.posonlyargs + a.args + a.kwonlyargs):
            return True
    return any("ndarray" in ast.unparse(n) for n in notes)


def test_the_walk_finds_the_package():
    """The module list is not vacuous: it holds the core, the CLI and the three process packages."""
    for name in ("lpvds.subsystem", "lpvds.cli.learn", "lpvds.coordinator.backend", "lpvds.subsystem_worker.worker",
                 "lpvds.runtime.live"):
        assert name in MODULES
    assert all(f"lpvds.{m}" in MODULES for m in CORE)


@pytest.mark.parametrize("name", MODULES)
def test_every_public_definition_has_a_docstring(name):
    module = _import(name)
    missing = [qual for qual, node in _definitions(module) if not (ast.get_docstring(node) or "").strip()]
    assert not missing, f"{name}: public definitions without a docstring: {', '.join(missing)}"


@pytest.mark.parametrize("name", [f"lpvds.{m}" for m in CORE])
def test_core_array_docstrings_state_shapes(name):
    module = _import(name)
    defs = [(qual, node) for qual, node in _definitions(module, also=("__call__",)) if _uses_arrays(node)]
    assert defs, f"{name}: no array-typed definitions found; is the rule still looking at the right thing?"
    shapeless = [qual for qual, node in defs if not SHAPE.search(ast.get_docstring(node) or "")]
    assert not shapeless, f"{name}: array docstrings that state no shape: {', '.join(shapeless)}"


@pytest.mark.parametrize("text, found", [("x: (N, n) joint positions [rad]", True), ("(n,)", True),
                                         ("D (p + n, p + n) as (w, x)", True), ("of shape (M, K (n + p))", True),
                                         ("θ (K m,)", True), ("the rate [1/s]", False), ("(see below)", False),
                                         ("(μ, t)", False)])
def test_the_shape_pattern(text, found):
    assert bool(SHAPE.search(text)) is found
