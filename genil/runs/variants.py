"""A variant label names one configuration, always.

The tidy tables' ``variant`` column labels rows of a changed configuration
(``default``: the preset's own). A label's configuration is its *changes*:
the fields of the sections the run reads (its method's, ``demos`` and
``policy``: what its cache key hashes) whose value differs from the preset's,
flattened to ``section.field`` (per task, since presets differ by domain).
Without ``--variant`` the label is made from those changes, as parsed
values, so every spelling of one configuration gets one label
(``genetic.n_offspring=12`` for `` genetic.n_offspring = 12 `` or ``=012``;
nothing for a change the method does not read, or a value equal to the
preset's). ``default`` must have no changes; any other label's changes are
recorded in ``<results>/<preset>/variants.json`` on its first run, and a
later run that gives the same label another configuration is refused before
any compute.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from genil.configuration.config import ExperimentConfig, to_dict
from genil.infra.errors import ConfigError, DataError
from genil.infra.store import locked, write_json
from genil.methods.registry import preset

VARIANTS_FILE = "variants.json"
RUN_SECTIONS = ("demos", "policy")
"""The sections every run reads besides its method's own."""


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


def changes(config: ExperimentConfig, sections: Sequence[str] | None = None) -> dict[str, Any]:
    """``section.field -> value`` (JSON values) of every field that differs from the preset's own config; with
    ``sections`` (a method's plus :data:`RUN_SECTIONS`) only theirs."""
    mine, base = _flat(to_dict(config)), _flat(to_dict(preset(config.preset, config.task)))
    return {name: value for name, value in sorted(mine.items())
            if (sections is None or name.split(".", 1)[0] in sections) and base.get(name) != value}


def _canonical(value: Any) -> str:
    if isinstance(value, bool):
        return str(value).lower()
    if isinstance(value, list):
        return ",".join(_canonical(v) for v in value)
    if isinstance(value, float):
        text = repr(value)
        return text.removesuffix(".0")
    return "none" if value is None else str(value)


def changes_label(config: ExperimentConfig, sections: Sequence[str], demos: str | None = None) -> str:
    """The label a run without ``--variant`` gets: its :func:`changes`, sorted and comma-joined as
    ``section.field=value`` (values as parsed), plus ``demos=NAME`` for an imported demo set, else ``default``."""
    labels = [f"{name}={_canonical(value)}" for name, value in changes(config, sections).items()]
    return ",".join(labels + ([f"demos={demos}"] if demos else [])) or "default"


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


def check_variant(results_dir: Path, variant: str, config: ExperimentConfig, sections: Sequence[str]) -> dict[str, Any]:
    """Raise :class:`ConfigError` unless ``variant`` may label ``config`` of a run reading ``sections``; returns
    its changes: for ``default`` those of ``sections`` (none allowed), for any other label all of them (what the
    registry records, so one label given to several methods names one configuration)."""
    change = changes(config, sections if variant == "default" else None)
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


def register_variant(results_dir: Path, variant: str, config: ExperimentConfig, sections: Sequence[str]) -> None:
    """Record ``variant``'s configuration (checked again under the registry's lock)."""
    if variant == "default":
        check_variant(results_dir, variant, config, sections)
        return
    path = registry_path(results_dir, config.preset)
    with locked(path):
        change = check_variant(results_dir, variant, config, sections)
        data = _read(path)
        if data.get(config.task, {}).get(variant) != change:
            data.setdefault(config.task, {})[variant] = change
            write_json(path, data)
