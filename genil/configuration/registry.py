"""The method registry: names to ``module:Class`` strings, resolved on first use.

Names only (no torch): views (reports, figures) order method names from here.
A new method is one file plus one line here: its class declares its config
sections (``config_sections``) and their preset values (``preset_values``),
which :func:`genil.configuration.config.method_sections` and
:func:`genil.configuration.presets.preset_values` collect by loading the
registered classes by name. Method modules import the config for type
annotations only, so that loading never imports the config back
(tests/test_layout.py checks it). The CLI's default ``--methods`` are
:func:`method_names`.
"""

from __future__ import annotations

import functools
import importlib
from typing import Any

from genil.infra.errors import GenilError, unknown_name

PRESETS: tuple[str, ...] = ("smoke", "small", "paper")
"""The preset sizes, smallest first (their values: :mod:`genil.configuration.presets`)."""

REGISTRY: dict[str, str] = {
    "genil": "genil.methods.genil:GenIL",
    "trex": "baselines.trex:TREX",
    "drex": "baselines.drex:DREX",
    "bc": "baselines.bc:BC",
    "oracle": "baselines.oracle:Oracle",
    "random_reward": "baselines.random_reward:RandomReward",
}
CALIBRATION: tuple[str, ...] = ("oracle", "random_reward")
"""Reference "methods" for reading policy scores; shown apart from the methods, never ranked."""


def method_names() -> list[str]:
    """The registered methods that are ranked (not :data:`CALIBRATION`), in registry order."""
    return [name for name in REGISTRY if name not in CALIBRATION]


@functools.cache
def method_class(name: str) -> type:
    """The class a registered name points to; unknown names get the list (and a close match)."""
    if name not in REGISTRY:
        raise GenilError(unknown_name("method", name, list(REGISTRY)))
    module_name, class_name = REGISTRY[name].split(":")
    return getattr(importlib.import_module(module_name), class_name)


def get_method(name: str) -> Any:
    """Instantiate a registered method (a :class:`genil.methods.base.Method`)."""
    return method_class(name)()


def register(name: str, target: str) -> None:
    """Add (or repoint) ``name -> "module:Class"`` at run time, e.g. a method kept outside this repository."""
    if ":" not in target:
        raise GenilError(f"method {name!r}: target {target!r} must look like 'package.module:Class'")
    REGISTRY[name] = target
    method_class.cache_clear()
