"""A variant label names one configuration, always.

The tidy tables' ``variant`` column labels rows of a changed configuration
(``default``: the preset's own). A label's configuration is its *changes*:
the config fields whose value differs from the preset's, flattened to
``section.field`` (per task, since presets differ by domain). ``default``
must have none; any other label's changes are recorded in
``<results>/<preset>/variants.json`` on its first run, and a later run that
gives the same label another configuration is refused before any compute.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from genil.configuration.config import ExperimentConfig, preset, to_dict
from genil.infra.errors import ConfigError, DataError
from genil.infra.store import locked, write_json

VARIANTS_FILE = "variants.json"


def variant_label(overrides: Sequence[str], given: str | None = None, demos: str | None = None) -> str:
    """The label of a run's rows: ``given`` if any, else its overrides (sorted, comma-joined, plus
    ``demos=NAME`` for an imported demo set), else ``default``."""
    labels = sorted(overrides) + ([f"demos={demos}"] if demos else [])
    return given or (",".join(labels) if labels else "default")


def _flat(data: Any, prefix: str = "") -> dict[str, Any]:
    if not isinstance(data, dict):
        return {prefix: data}
    out: dict[str, Any] = {}
    for name, value in data.items():
        out.update(_flat(value, f"{prefix}.{name}" if prefix else name))
    return out


def changes(config: ExperimentConfig) -> dict[str, Any]:
    """``section.field -> value`` of every field that differs from the preset's own config (JSON values)."""
    mine, base = _flat(to_dict(config)), _flat(to_dict(preset(config.preset, config.task)))
    return {name: value for name, value in sorted(mine.items()) if base.get(name) != value}


def _describe(change: dict[str, Any]) -> str:
    return ", ".join(f"{k}={v}" for k, v in change.items()) or "no change from the preset"


def registry_path(results_dir: Path, preset_name: str) -> Path:
    return Path(results_dir) / preset_name / VARIANTS_FILE


def _read(path: Path) -> dict:
    if not path.exists():
        return {}
    try:
        data = json.loads(path.read_text())
        if not isinstance(data, dict):
            raise ValueError("not a mapping")
        return data
    except (OSError, ValueError) as error:
        raise DataError(f"variant registry {path} cannot be read ({error}); restore it from version control") from None


def check_variant(results_dir: Path, variant: str, config: ExperimentConfig) -> dict[str, Any]:
    """Raise :class:`ConfigError` unless ``variant`` may label ``config``; returns its changes."""
    change = changes(config)
    if variant == "default":
        if change:
            raise ConfigError(
                f"variant 'default' names the preset's own configuration, but this run changes {_describe(change)}; "
                "leave out --variant (the rows are then labelled by their overrides) or pass another --variant"
            )
        return change
    path = registry_path(results_dir, config.preset)
    known = _read(path).get(config.task, {}).get(variant)
    if known is not None and known != change:
        raise ConfigError(
            f"variant {variant!r} of {config.task} already names another configuration in {path} "
            f"({_describe(known)}); this run has {_describe(change)}. Pass another --variant"
        )
    return change


def register_variant(results_dir: Path, variant: str, config: ExperimentConfig) -> None:
    """Record ``variant``'s configuration (checked again under the registry's lock)."""
    if variant == "default":
        check_variant(results_dir, variant, config)
        return
    path = registry_path(results_dir, config.preset)
    with locked(path):
        change = check_variant(results_dir, variant, config)
        data = _read(path)
        if data.get(config.task, {}).get(variant) != change:
            data.setdefault(config.task, {})[variant] = change
            write_json(path, data)
