"""Frozen dataclasses from plain (JSON) data and from ``--set`` strings, typed by their annotations.

Nothing is ``eval``-ed: a value is accepted only if it already has the
annotated type (int, float, bool, str, Literal, optional, tuple, nested
dataclass); an override string is parsed by the same annotation.
"""

from __future__ import annotations

import dataclasses
import types
import typing
from typing import Any

from genil.infra.errors import ConfigError


def to_plain(obj: Any) -> Any:
    """``obj`` as JSON-able data: a dataclass as a dict of its fields, tuples as lists."""
    if dataclasses.is_dataclass(obj):
        return {f.name: to_plain(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, (tuple, list)):
        return [to_plain(v) for v in obj]
    return obj


def from_dict(cls: type, data: Any, where: str, *, defaults: bool = False) -> Any:
    """Build dataclass ``cls`` from ``data``; unknown or mistyped keys raise ConfigError.

    With ``defaults=True`` missing keys take the dataclass defaults (presets);
    otherwise every field must be present (stored configs are complete).
    """
    kwargs = field_values(field_hints(cls), data, where, defaults=defaults)
    try:
        return cls(**kwargs)
    except ConfigError as error:
        # A nested section names its fields by its own name ("ppo.batch_size"): say which one ("policy.ppo.batch_size").
        section = where.removeprefix("config.")
        short = section.rsplit(".", 1)[-1] + "."
        if "." in section and str(error).startswith(short):
            raise ConfigError(section + str(error)[len(short) - 1:]) from None
        raise


def field_hints(cls: type) -> dict[str, Any]:
    """``field name -> resolved annotation`` of dataclass ``cls``, in field order."""
    hints = typing.get_type_hints(cls)
    return {f.name: hints[f.name] for f in dataclasses.fields(cls)}


def field_values(hints: dict[str, Any], data: Any, where: str, *, defaults: bool) -> dict[str, Any]:
    """The values of ``data`` (a mapping) coerced to ``hints``; ``where`` names it in errors.

    Unknown keys raise :class:`ConfigError`; a missing key too, unless
    ``defaults`` (then a missing section is built from its own defaults and a
    missing value is left out, for the dataclass default to fill).
    """
    if not isinstance(data, dict):
        raise ConfigError(f"{where} must be a mapping, got {type(data).__name__}")
    unknown = set(data) - set(hints)
    if unknown:
        raise ConfigError(f"{where} has unknown field(s) {sorted(unknown)}; known: {sorted(hints)}")
    kwargs = {}
    for name, hint in hints.items():
        if name not in data:
            if defaults:
                if dataclasses.is_dataclass(hint):
                    kwargs[name] = from_dict(hint, {}, f"{where}.{name}", defaults=True)
                continue
            raise ConfigError(f"{where} is missing field {name!r}")
        kwargs[name] = _coerce(data[name], hint, f"{where}.{name}", defaults)
    return kwargs


def _coerce(value: Any, hint: Any, where: str, defaults: bool) -> Any:
    if dataclasses.is_dataclass(hint):
        return from_dict(hint, value, where, defaults=defaults)
    origin = typing.get_origin(hint)
    args = typing.get_args(hint)
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        inner = [a for a in args if a is not type(None)]
        return _coerce(value, inner[0], where, defaults)
    if origin is tuple:
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{where} must be a list, got {value!r}")
        return tuple(_coerce(v, args[0], where, defaults) for v in value)
    if origin is typing.Literal:
        if value not in args:
            raise ConfigError(f"{where} must be one of {list(args)}, got {value!r}")
        return value
    if hint is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{where} must be true or false, got {value!r}")
        return value
    if hint is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{where} must be an integer, got {value!r}")
        return value
    if hint is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{where} must be a number, got {value!r}")
        return float(value)
    if hint is str:
        if not isinstance(value, str):
            raise ConfigError(f"{where} must be a string, got {value!r}")
        return value
    return value


def parse_value(raw: str, hint: Any, key: str) -> Any:
    """Parse an override string into a JSON-like value of the annotated type."""
    origin = typing.get_origin(hint)
    args = typing.get_args(hint)
    if origin in (typing.Union, types.UnionType):
        if raw.lower() in ("none", "null") and type(None) in args:
            return None
        hint = next(a for a in args if a is not type(None))
        origin, args = typing.get_origin(hint), typing.get_args(hint)
    try:
        if origin is tuple:
            return [parse_value(part.strip(), args[0], key) for part in raw.split(",") if part.strip()]
        if hint is bool:
            lowered = raw.lower()
            if lowered not in ("true", "false", "1", "0"):
                raise ValueError(raw)
            return lowered in ("true", "1")
        if hint is int:
            return int(raw)
        if hint is float:
            return float(raw)
    except ValueError:
        raise ConfigError(f"override {key}={raw!r}: expected a value of type {getattr(hint, '__name__', hint)}") from None
    return raw
