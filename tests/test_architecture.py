"""The project's code standard, checked on the source (ast, nothing imported):

* size: no module of the ``jaxrace`` package over ``MAX_MODULE_LINES`` lines, no function or
  method (nested ones included) over ``MAX_FUNCTION_LINES`` lines (the standard is ~400 and
  ~60; the limits leave some slack). ``KNOWN_LONG`` lists the modules that are still being
  split; trim it as they are.
* layering: the core never imports the baselines, the web app, the CLI, the GUI or the sweep
  driver (at module level or inside a function). The core is every module of ``jaxrace``
  except ``baselines/``, ``app/``, ``sweep/``, ``cli*.py``, ``gui*.py`` (``gui.py`` and the
  modules split from it) and ``evaluate*.py``.
"""
from __future__ import annotations

import ast
import warnings
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "jaxrace"
ROOT = PACKAGE.parent

MAX_MODULE_LINES = 450
MAX_FUNCTION_LINES = 65

#: Modules exempt from the size limits for now: {path relative to the repository: reason}.
#: Every entry is a module being split by its owner; delete the entry once it is split.
KNOWN_LONG: dict[str, str] = {}

#: Packages and modules the core must not import (a prefix matches the module and, for
#: ``cli`` and ``gui``, the modules split from it: ``jaxrace.cli_export``, ``jaxrace.gui_worker``).
FORBIDDEN_PACKAGES = ("jaxrace.baselines", "jaxrace.app", "jaxrace.sweep")
FORBIDDEN_MODULE_STEMS = ("jaxrace.cli", "jaxrace.gui")


def _modules() -> list[Path]:
    return sorted(p for p in PACKAGE.rglob("*.py") if "__pycache__" not in p.parts)


def _rel(path: Path) -> str:
    return path.relative_to(ROOT).as_posix()


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def _is_core(path: Path) -> bool:
    rel = path.relative_to(PACKAGE)
    if rel.parts[0] in ("baselines", "app", "sweep"):
        return False
    stem = rel.stem
    if len(rel.parts) == 1 and any(stem == s or stem.startswith(s + "_")
                                   for s in ("cli", "gui", "evaluate")):
        return False
    return True


def _functions(tree: ast.AST, prefix: str = ""):
    """(qualified name, first line, length in lines) of every function, nested ones included."""
    for node in ast.iter_child_nodes(tree):
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
            name = prefix + node.name
            if not isinstance(node, ast.ClassDef):
                yield name, node.lineno, node.end_lineno - node.lineno + 1
            yield from _functions(node, name + ".")
        else:
            yield from _functions(node, prefix)


def _size_offences(path: Path) -> list[str]:
    src = path.read_text(encoding="utf-8")
    found = []
    n_lines = len(src.splitlines())
    if n_lines > MAX_MODULE_LINES:
        found.append(f"{_rel(path)}: {n_lines} lines (limit {MAX_MODULE_LINES})")
    for name, line, length in _functions(ast.parse(src, filename=str(path))):
        if length > MAX_FUNCTION_LINES:
            found.append(f"{_rel(path)}:{line}: {name} is {length} lines (limit {MAX_FUNCTION_LINES})")
    return found


def _resolve(module: str | None, level: int, importer: str, is_package: bool) -> str:
    """Absolute name of ``from <level dots><module> import ...`` in module ``importer``."""
    if level == 0:
        return module or ""
    base = importer.split(".")
    if not is_package:
        base = base[:-1]
    base = base[:len(base) - (level - 1)]
    return ".".join(base + ([module] if module else []))


def _imported_names(tree: ast.AST, importer: str, is_package: bool):
    """(line, module name) of every import anywhere in the module: ``import a.b``, ``from a
    import b`` (yields ``a`` and ``a.b``: b may be a submodule), relative imports, and
    ``importlib.import_module("...")`` / ``__import__("...")`` with a literal name."""
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                yield node.lineno, alias.name
        elif isinstance(node, ast.ImportFrom):
            base = _resolve(node.module, node.level, importer, is_package)
            yield node.lineno, base
            for alias in node.names:
                if alias.name != "*":
                    yield node.lineno, f"{base}.{alias.name}" if base else alias.name
        elif isinstance(node, ast.Call) and node.args:
            func = node.func
            fname = func.attr if isinstance(func, ast.Attribute) else getattr(func, "id", None)
            arg = node.args[0]
            if (fname in ("import_module", "__import__") and isinstance(arg, ast.Constant)
                    and isinstance(arg.value, str)):
                yield node.lineno, arg.value


def _forbidden(name: str) -> bool:
    if any(name == p or name.startswith(p + ".") for p in FORBIDDEN_PACKAGES):
        return True
    for stem in FORBIDDEN_MODULE_STEMS:
        if name == stem or name.startswith((stem + ".", stem + "_")):
            return True
    return False


# ----------------------------------------------------------------------------- size

def test_modules_and_functions_are_short():
    offences = [o for p in _modules() if _rel(p) not in KNOWN_LONG for o in _size_offences(p)]
    assert not offences, ("split these (or, while their owner splits them, list the module in "
                          "KNOWN_LONG with a reason):\n  " + "\n  ".join(offences))


def test_known_long_entries_are_still_needed():
    """Entries that no longer exist or are short now should be deleted (a warning, so that
    finishing a split never breaks the suite)."""
    by_path = {_rel(p): p for p in _modules()}
    stale = [k for k in KNOWN_LONG if k not in by_path or not _size_offences(by_path[k])]
    if stale:
        warnings.warn(f"KNOWN_LONG entries no longer needed, delete them: {stale}")
    assert all(isinstance(v, str) and v for v in KNOWN_LONG.values())


# ----------------------------------------------------------------------------- layering

def test_core_never_imports_baselines_app_cli_gui_or_sweep():
    offences = []
    core = [p for p in _modules() if _is_core(p)]
    assert any(p.name == "optimize.py" for p in core) and len(core) > 20
    for path in core:
        tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
        importer = _module_name(path)
        for line, name in _imported_names(tree, importer, path.name == "__init__.py"):
            if _forbidden(name):
                offences.append(f"{_rel(path)}:{line}: imports {name}")
    assert not offences, "the core imports a layer above it:\n  " + "\n  ".join(sorted(set(offences)))


@pytest.mark.parametrize("name, bad", [
    ("jaxrace.baselines", True), ("jaxrace.baselines.mincurv", True), ("jaxrace.app.server", True),
    ("jaxrace.sweep", True), ("jaxrace.cli", True), ("jaxrace.cli_export", True),
    ("jaxrace.gui", True), ("jaxrace.gui_worker", True), ("jaxrace.min_curvature", False),
    ("jaxrace.speed_profile", False), ("jaxrace.application", False), ("jaxrace.sweeps", False),
    ("jaxrace.client", False), ("jaxrace", False)])
def test_forbidden_names(name, bad):
    assert _forbidden(name) is bad


def test_import_scanner_sees_every_form():
    src = ("import jaxrace.baselines.mincurv\n"
           "from jaxrace import cli\n"
           "from . import sweep\n"
           "def f():\n"
           "    from .app.server import x\n"
           "    import importlib\n"
           "    importlib.import_module('jaxrace.gui')\n")
    names = {n for _, n in _imported_names(ast.parse(src), "jaxrace.optimize", False)}
    assert {"jaxrace.baselines.mincurv", "jaxrace.cli", "jaxrace.sweep", "jaxrace.app.server",
            "jaxrace.gui"} <= names
    assert _resolve("strategy", 1, "jaxrace.cmaes", True) == "jaxrace.cmaes.strategy"
    assert _resolve(None, 2, "jaxrace.cmaes.runner", False) == "jaxrace"


# ----------------------------------------------------------------------------- data flow

#: The compute modules in the order data flows through them (README: track -> raceline ->
#: lap time -> lap -> errors -> map -> raceline; ``problem`` gathers every parameter set, the
#: loop closes the circle). A module ``x_y`` split from ``x`` has ``x``'s place. The I/O edge
#: (formats, outputs, checkpoint, export) and the drivers (cli, app, gui, sweep) are outside.
DATA_FLOW = ("config", "grid", "path", "occupancy", "track", "nurbs", "constraint_map", "timing",
             "objective", "reference", "speed_profile", "qp_solvers", "min_curvature", "vehicle",
             "plant", "mpc", "sim", "feedback", "scenarios", "problem", "optimize", "loop")


def _flow_rank(module: str):
    """Place of ``jaxrace.<name>...`` in DATA_FLOW (the longest matching stem), else None."""
    parts = module.split(".")
    if len(parts) < 2 or parts[0] != "jaxrace":
        return None
    hits = [i for i, m in enumerate(DATA_FLOW) if parts[1] == m or parts[1].startswith(m + "_")]
    return max(hits, key=lambda i: len(DATA_FLOW[i])) if hits else None


def test_no_module_imports_one_later_in_the_data_flow():
    offences = []
    for path in _modules():
        name = _module_name(path)
        mine = _flow_rank(name)
        if mine is None:
            continue
        tree = ast.parse(path.read_text(encoding="utf-8"))
        for line, imported in _imported_names(tree, name, path.name == "__init__.py"):
            theirs = _flow_rank(imported)
            if theirs is not None and theirs > mine:
                offences.append(f"{_rel(path)}:{line} ({DATA_FLOW[mine]}) imports {imported} "
                                f"({DATA_FLOW[theirs]}, later in the flow)")
    assert not offences, "\n".join(offences)


def test_flow_rank_matches_split_modules_by_their_longest_stem():
    assert DATA_FLOW[_flow_rank("jaxrace.speed_profile_jax")] == "speed_profile"
    assert DATA_FLOW[_flow_rank("jaxrace.loop.host")] == "loop"
    assert DATA_FLOW[_flow_rank("jaxrace.mpc_riccati")] == "mpc"
    assert _flow_rank("jaxrace.formats") is None and _flow_rank("numpy") is None
