"""The method registry: names to ``module:Class`` strings, resolved on first use, and the configs they complete.

A new method is one file plus one line in :data:`REGISTRY`: its class declares
its config sections (``config_sections``: section name -> frozen dataclass) and
their preset values (``preset_values(preset, task)``), which
:func:`resolve_config` adds to the core's sections and presets (the
configuration layer never loads a method). Importing this module loads no
method and no torch: views order method names from :data:`REGISTRY`; the
loading starts at :func:`method_class`. The CLI's default ``--methods`` are
:func:`method_names`.
"""

from __future__ import annotations

import functools
import importlib
import typing
from typing import Any

from genil.configuration.config import RESERVED_SECTIONS, ExperimentConfig, build_config
from genil.configuration.presets import core_preset_values
from genil.core.tasks import get_task
from genil.infra.errors import ConfigError, GenilError, unknown_name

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


def section_types() -> dict[str, type]:
    """``section -> config dataclass`` declared by the registered methods (their ``config_sections``).

    Two methods may declare one section (D-REX reads BC's ``bc``) only with the same class.
    """
    sections: dict[str, type] = {}
    for name in REGISTRY:
        for section, cls in getattr(method_class(name), "config_sections", {}).items():
            if section in RESERVED_SECTIONS:
                raise ConfigError(f"method {name!r} declares config section {section!r}, which the core owns; rename it")
            if sections.setdefault(section, cls) is not cls:
                raise ConfigError(f"method {name!r} declares config section {section!r} as {cls.__name__}, "
                                  f"another method as {sections[section].__name__}; share one class or rename it")
    return sections


def preset_values(name: str, task_name: str) -> dict[str, Any]:
    """The preset's values as a (partial) config dict: the core's, then each method's ``preset_values``."""
    data = core_preset_values(name, task_name)
    task = get_task(task_name)
    for method in REGISTRY:
        values = getattr(method_class(method), "preset_values", None)
        for section, fields in (values(name, task) if values else {}).items():
            if section in data:
                raise ConfigError(f"method {method!r} sets preset values of section {section!r}, which are set "
                                  "elsewhere already; one owner sets a section's presets")
            data[section] = fields
    return data


def resolve_config(preset_name: str, task_name: str, overrides: typing.Iterable[str] = ()) -> ExperimentConfig:
    """The preset for a task, with ``section.field=value`` overrides applied to its values, built once."""
    return build_config(preset_values(preset_name, task_name), section_types(), overrides)


def preset(name: str, task_name: str) -> ExperimentConfig:
    """The named preset resolved for a task."""
    return resolve_config(name, task_name)


def config_from_dict(data: dict[str, Any]) -> ExperimentConfig:
    """A stored (complete) config, e.g. a run's ``config.json``; a missing or unknown field is a :class:`ConfigError`."""
    return build_config(data, section_types(), defaults=False)
