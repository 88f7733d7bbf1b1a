"""The package layout a reader relies on: which package and which genil layer may import which, and modules and
functions small enough to read."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = ("genil", "baselines", "ablations", "paper_figures", "tools")
MAX_LINES = 400
MAX_FUNCTION_LINES = 70
FORBIDDEN = {  # package -> the packages its modules must not import (they build on it, not it on them)
    "genil": {"baselines", "ablations", "paper_figures", "tools"},
    "baselines": {"ablations", "paper_figures", "tools"},
    "ablations": {"paper_figures", "tools"},
    "paper_figures": {"tools"},
}
_BELOW_METHODS = {"infra", "estimators", "core", "configuration", "rl"}
LAYERS = {  # genil subpackage -> the genil subpackages it may import besides itself, bottom to top
    "infra": set(),
    "estimators": {"infra"},
    "core": {"infra", "estimators"},
    "configuration": {"infra", "estimators", "core"},
    "rl": {"infra", "estimators", "core", "configuration"},
    "methods": _BELOW_METHODS,
    "demos": _BELOW_METHODS,
    "runs": _BELOW_METHODS | {"methods", "demos"},
    "views": {"infra", "estimators", "core", "configuration", "methods"},  # methods: the registry's names only
    "cli": {"infra", "estimators", "core", "configuration", "rl", "methods", "demos", "runs", "views"},
}
METHOD_PACKAGES = {"baselines": _BELOW_METHODS | {"methods"}}
"""Packages of methods outside genil, held to the rule of genil/methods/ (they may import it, and nothing above)."""


def _modules(package: str) -> list[Path]:
    return sorted((ROOT / package).rglob("*.py"))


def _imported_modules(path: Path) -> set[str]:
    """Dotted names of the modules ``path`` imports statically, at any depth (the registry's by-name loading aside)."""
    names = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            names |= {alias.name for alias in node.names}
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            names |= {node.module} | ({f"{node.module}.{alias.name}" for alias in node.names}
                                      if node.module == "genil" else set())
    return names


def _imported_packages(path: Path) -> set[str]:
    """Top-level names of the packages ``path`` imports."""
    return {name.split(".")[0] for name in _imported_modules(path)}


def _imported_layers(path: Path) -> set[str]:
    """The genil subpackages ``path`` imports (``genil.core.data`` -> ``core``)."""
    return {name.split(".")[1] for name in _imported_modules(path) if name.startswith("genil.")}


@pytest.mark.parametrize("package", sorted(FORBIDDEN))
def test_packages_import_only_downwards(package):
    wrong = {str(path.relative_to(ROOT)): sorted(_imported_packages(path) & FORBIDDEN[package])
             for path in _modules(package)}
    assert not {path: names for path, names in wrong.items() if names}


def test_genil_is_its_layers():
    top = {path.name for path in (ROOT / "genil").iterdir() if path.suffix == ".py"}
    folders = {path.name for path in (ROOT / "genil").iterdir() if path.is_dir() and path.name != "__pycache__"}
    assert top == {"__init__.py", "__main__.py"}
    assert folders == set(LAYERS)


@pytest.mark.parametrize("layer", sorted(LAYERS))
def test_layers_import_only_the_layers_below(layer):
    wrong = {str(path.relative_to(ROOT)): sorted(_imported_layers(path) - LAYERS[layer] - {layer})
             for path in _modules(f"genil/{layer}")}
    assert not {path: names for path, names in wrong.items() if names}


@pytest.mark.parametrize("package", sorted(METHOD_PACKAGES))
def test_method_packages_import_what_genil_methods_may(package):
    wrong = {str(path.relative_to(ROOT)): sorted(_imported_layers(path) - METHOD_PACKAGES[package])
             for path in _modules(package)}
    assert not {path: names for path, names in wrong.items() if names}


def test_views_take_only_names_from_the_methods_layer():
    """Views order method names by the registry; nothing else of the methods layer (torch, fits) is theirs."""
    wrong = {str(path.relative_to(ROOT)): sorted(name for name in _imported_modules(path)
                                                 if name.startswith("genil.methods") and name != "genil.methods.registry")
             for path in _modules("genil/views")}
    assert not {path: names for path, names in wrong.items() if names}


def _module_graph() -> dict[str, set[str]]:
    """Dotted module name -> the project modules it imports (statically, at any depth, type-hint-only ones too)."""
    modules = {".".join(path.relative_to(ROOT).with_suffix("").parts).removesuffix(".__init__"): path
               for package in PACKAGES for path in _modules(package)}
    return {name: {m for m in _imported_modules(path) if m in modules and m != name} for name, path in modules.items()}


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The import circles of ``graph``: its strongly connected components of more than one module."""
    order, low, stack, found = {}, {}, [], []

    def visit(node: str) -> None:
        order[node] = low[node] = len(order)
        stack.append(node)
        for nxt in sorted(graph[node]):
            if nxt not in order:
                visit(nxt)
                low[node] = min(low[node], low[nxt])
            elif nxt in stack:
                low[node] = min(low[node], order[nxt])
        if low[node] == order[node]:
            component = stack[stack.index(node):]
            del stack[stack.index(node):]
            if len(component) > 1:
                found.append(sorted(component))

    for node in sorted(graph):
        if node not in order:
            visit(node)
    return found


def test_no_import_circle():
    assert not _cycles(_module_graph())


def test_the_circle_check_sees_circles():
    assert _cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    assert not _cycles({"a": {"b"}, "b": set()})


def test_no_module_is_over_400_lines():
    long = {str(path.relative_to(ROOT)): n for package in PACKAGES for path in _modules(package)
            if (n := len(path.read_text().splitlines())) > MAX_LINES}
    assert not long, f"split these modules (one job each): {long}"


MAX_TRACKED_BYTES = 5 * 2**20


def test_no_tracked_file_is_over_5_mb():
    """A clone stays light: big tables are stored once (curves by content key), demo sets in parts."""
    listed = subprocess.run(["git", "ls-files", "-z"], cwd=ROOT, capture_output=True, check=False)
    if listed.returncode != 0:
        pytest.skip(f"not a git checkout ({listed.stderr.decode().strip()}); the tracked files are unknown")
    sizes = {name: (ROOT / name).stat().st_size for name in listed.stdout.decode().split("\0")
             if name and (ROOT / name).is_file()}
    assert sizes, "git lists no file"
    big = {name: size for name, size in sizes.items() if size > MAX_TRACKED_BYTES}
    assert not big, f"tracked files over 5 MB: {big}"


def _long_functions(path: Path) -> dict[str, int]:
    """Function name -> its length in lines (decorators to last line), for each function of ``path`` over the limit."""
    return {node.name: length
            for node in ast.walk(ast.parse(path.read_text(), str(path)))
            if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef)
            and (length := node.end_lineno - min([node.lineno, *(d.lineno for d in node.decorator_list)]) + 1)
            > MAX_FUNCTION_LINES}


def test_no_function_is_over_70_lines():
    long = {f"{path.relative_to(ROOT)}:{name}": n for package in PACKAGES for path in _modules(package)
            for name, n in _long_functions(path).items()}
    assert not long, f"split these functions: {long}"


def test_the_layout_check_sees_imports(tmp_path):
    module = tmp_path / "m.py"
    module.write_text("import os.path\nfrom baselines.trex import TREX\nfrom . import sibling\n"
                      "def f():\n    from genil.core.data import DemoSet\n    from genil import views\n")
    assert _imported_packages(module) == {"os", "baselines", "genil"}
    assert _imported_layers(module) == {"core", "views"}


def test_the_length_check_sees_long_functions(tmp_path):
    module = tmp_path / "m.py"
    module.write_text("def short():\n    pass\n\n\ndef long():\n" + "    x = 1\n" * MAX_FUNCTION_LINES)
    assert _long_functions(module) == {"long": MAX_FUNCTION_LINES + 1}


def test_configuration_loads_no_method():
    """Every configuration module imported and the core's presets of every preset x task resolved, no method module
    (genil.methods.*, baselines.*) is loaded: the registry, above, adds the methods' sections."""
    probe = ("import pkgutil, importlib, sys\n"
             "import genil.configuration as c\n"
             "for m in pkgutil.iter_modules(c.__path__):\n"
             "    importlib.import_module(f'genil.configuration.{m.name}')\n"
             "from genil.configuration.config import build_config\n"
             "from genil.configuration.presets import PRESETS, core_preset_values, defines\n"
             "from genil.core.tasks import TASKS\n"
             "for p in PRESETS:\n"
             "    for t in TASKS:\n"
             "        if defines(p, t):\n"
             "            build_config(core_preset_values(p, t), {})\n"
             "print(sorted(m for m in sys.modules if m.startswith(('genil.methods', 'baselines'))))")
    out = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, check=True, cwd=ROOT)
    assert out.stdout.strip() == "[]"
