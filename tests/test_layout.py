"""The package layout a reader relies on: which package may import which, and modules small enough to read."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = ("genil", "baselines", "ablations", "paper_figures")
MAX_LINES = 400
FORBIDDEN = {  # package -> the packages its modules must not import (they build on it, not it on them)
    "genil": {"baselines", "ablations", "paper_figures"},
    "baselines": {"ablations", "paper_figures"},
    "ablations": {"paper_figures"},
}


def _modules(package: str) -> list[Path]:
    return sorted((ROOT / package).rglob("*.py"))


def _imported_packages(path: Path) -> set[str]:
    """Top-level names of the packages ``path`` imports statically (the method registry's by-name loading aside)."""
    names = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            names |= {alias.name.split(".")[0] for alias in node.names}
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            names.add(node.module.split(".")[0])
    return names


@pytest.mark.parametrize("package", sorted(FORBIDDEN))
def test_packages_import_only_downwards(package):
    wrong = {str(path.relative_to(ROOT)): sorted(_imported_packages(path) & FORBIDDEN[package])
             for path in _modules(package)}
    assert not {path: names for path, names in wrong.items() if names}


def test_no_module_is_over_400_lines():
    long = {str(path.relative_to(ROOT)): n for package in PACKAGES for path in _modules(package)
            if (n := len(path.read_text().splitlines())) > MAX_LINES}
    assert not long, f"split these modules (one job each): {long}"


def test_the_layout_check_sees_imports(tmp_path):
    module = tmp_path / "m.py"
    module.write_text("import os.path\nfrom baselines.trex import TREX\nfrom . import sibling\n")
    assert _imported_packages(module) == {"os", "baselines"}
