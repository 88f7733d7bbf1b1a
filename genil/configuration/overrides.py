"""``--set section.field=value`` overrides, parsed by the fields' annotated types into a config dict. Nothing is
``eval``-ed."""

from __future__ import annotations

import copy
import dataclasses
import difflib
import typing
from collections.abc import Mapping
from typing import Any

from genil.configuration.dataclass_io import parse_value
from genil.infra.errors import ConfigError


def split_override(item: str) -> tuple[str, str]:
    """``"section.field=value"`` -> ``("section.field", "value")``, stripped."""
    key, sep, raw = item.partition("=")
    key, raw = key.strip(), raw.strip()
    if not sep or not key:
        raise ConfigError(f"override {item!r} must look like section.field=value, e.g. genetic.crossover_step=5")
    return key, raw


def _did_you_mean(name: str, known: typing.Iterable[str]) -> str:
    close = difflib.get_close_matches(name, list(known), n=1, cutoff=0.6)
    return f"; did you mean {close[0]!r}?" if close else ""


def apply_overrides(data: dict[str, Any], overrides: typing.Iterable[str], sections: Mapping[str, type]) -> dict[str, Any]:
    """Apply ``section.field=value`` (or ``section.sub.field=value``) strings to a config dict (a new one);
    ``sections`` maps each section name to its config dataclass.

    Values are parsed by the field's annotated type: int, float, bool
    (true/false/1/0), str, ``None``/``none`` for optional fields, and
    comma-separated tuples. Unknown names raise :class:`ConfigError`.
    """
    data = copy.deepcopy(data)
    given: dict[str, str] = {}
    for item in overrides:
        key, raw = split_override(item)
        if key in given:  # which one wins would depend on the order, and the variant label hides it
            raise ConfigError(f"override {key} is given twice ({given[key]!r} and {raw!r}); give it once")
        given[key] = raw
        path = key.split(".")
        if path[0] not in sections:
            raise ConfigError(f"override {key!r}: config has no section {path[0]!r}{_did_you_mean(path[0], sections)} "
                              f"(sections: {', '.join(sections)}; `python -m genil config` lists every field)")
        if len(path) == 1:
            raise ConfigError(f"override {key!r}: {path[0]!r} is a section; name a field, e.g. {path[0]}.<field>=value")
        cls: Any = sections[path[0]]
        node = data.setdefault(path[0], {})
        for depth, name in enumerate(path[1:], start=1):
            hints = typing.get_type_hints(cls)
            if name not in hints:
                known = [f.name for f in dataclasses.fields(cls)]
                raise ConfigError(f"override {key!r}: {'.'.join(path[:depth])} has no field {name!r}"
                                  f"{_did_you_mean(name, known)} (fields: {', '.join(known)}; `python -m genil config` "
                                  "lists every field)")
            if depth == len(path) - 1:
                node[name] = parse_value(raw, hints[name], key)
            else:
                cls = hints[name]
                if not dataclasses.is_dataclass(cls):
                    raise ConfigError(f"override {key!r}: {name!r} is a value, not a section")
                node = node.setdefault(name, {})
    return data
