"""Config field bounds, declared once beside the field and checked by one function.

A config dataclass declares each checked field with :func:`bounded`::

    n_offspring: int = bounded(12, ge=1)
    p_mutation: float = bounded(0.05, ge=0, le=1)
    reward_scaling: str = bounded("return_std", choices=("return_std", "step_std_clip", "none"))

and its ``__post_init__`` calls ``check_fields(self, "genetic")`` first, then
states only the rules that tie fields together with
:func:`genil.infra.errors.require`. The field's annotation gives the kind (``int``:
an integer, not a bool; ``float``: a finite number; ``bool``; ``str``;
``X | None``: X or None; ``tuple[X, ...]``: each element checked), the
metadata the bounds. Every message has one wording, ``<section>.<field> must
be <kind> <bounds>, got <value>``, e.g. ``genetic.n_offspring must be an
integer >= 1, got 0``. Values coming from JSON or ``--set`` are already typed
by :mod:`genil.configuration.config`; this check also guards configs built in code.
"""

from __future__ import annotations

import dataclasses
import math
import numbers
import operator
import types
import typing
from typing import Any

from genil.infra.errors import ConfigError

_BOUNDS = ("gt", "ge", "lt", "le")
_SYMBOLS = {"gt": ">", "ge": ">=", "lt": "<", "le": "<="}
_COMPARE = {"gt": operator.gt, "ge": operator.ge, "lt": operator.lt, "le": operator.le}


def bounded(default: Any, *, gt: float | None = None, ge: float | None = None, lt: float | None = None,
            le: float | None = None, choices: tuple[str, ...] | None = None, why: str = "") -> Any:
    """A dataclass field with ``default`` and its bounds (``why``: a reason appended to the error)."""
    limits = {name: value for name, value in (("gt", gt), ("ge", ge), ("lt", lt), ("le", le)) if value is not None}
    return dataclasses.field(default=default, metadata={"bounds": limits, "choices": choices, "why": why})


def check_fields(obj: Any, section: str) -> None:
    """Raise :class:`ConfigError` for the first field of dataclass ``obj`` off its kind or bounds."""
    hints = typing.get_type_hints(type(obj))
    for item in dataclasses.fields(obj):
        if dataclasses.is_dataclass(hints[item.name]):
            continue  # a nested section checks itself
        _check(getattr(obj, item.name), hints[item.name], item.metadata, f"{section}.{item.name}")


def _without_none(hint: Any) -> tuple[Any, bool]:
    """``X | None`` -> ``(X, True)``; any other annotation -> ``(hint, False)``."""
    if typing.get_origin(hint) in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(hint) if a is not type(None)]
        return args[0], len(args) < len(typing.get_args(hint))
    return hint, False


def _literal_as_choices(hint: Any, metadata: typing.Mapping[str, Any]) -> tuple[Any, typing.Mapping[str, Any]]:
    """``Literal["a", "b"]`` -> a string with choices ``("a", "b")``; other annotations unchanged."""
    if typing.get_origin(hint) is typing.Literal:
        return str, {**metadata, "choices": typing.get_args(hint)}
    return hint, metadata


def _check(value: Any, hint: Any, metadata: typing.Mapping[str, Any], name: str) -> None:
    hint, optional = _without_none(hint)
    if value is None and optional:
        return
    if typing.get_origin(hint) is tuple:
        if not isinstance(value, tuple):
            raise ConfigError(f"{name} must be a tuple, got {value!r}")
        for index, element in enumerate(value):
            _check(element, typing.get_args(hint)[0], metadata, f"{name}[{index}]")
        return
    hint, metadata = _literal_as_choices(hint, metadata)
    if not _is_kind(value, hint) or not _in_bounds(value, metadata):
        raise ConfigError(f"{name} must be {_describe(hint, metadata, optional)}, got {value!r}")


def _is_kind(value: Any, hint: Any) -> bool:
    if hint is bool:
        return isinstance(value, bool)
    if hint is int:
        return isinstance(value, numbers.Integral) and not isinstance(value, bool)
    if hint is float:
        return isinstance(value, numbers.Real) and not isinstance(value, bool) and math.isfinite(value)
    if hint is str:
        return isinstance(value, str)
    return True


def _in_bounds(value: Any, metadata: typing.Mapping[str, Any]) -> bool:
    choices = metadata.get("choices")
    within = all(_COMPARE[bound](value, limit) for bound, limit in metadata.get("bounds", {}).items())
    return within and (choices is None or value in choices)


def describe_kind(hint: Any, metadata: typing.Mapping[str, Any]) -> str:
    """What a field annotated ``hint`` with :func:`bounded` ``metadata`` takes, worded as its error states it
    (``an integer >= 1``, ``one of cut, absorbing``, ``a tuple, each a finite number in [0, 1]``)."""
    hint, optional = _without_none(hint)
    if typing.get_origin(hint) is tuple:
        return "a tuple, each " + describe_kind(typing.get_args(hint)[0], metadata) + (" (or None)" if optional else "")
    hint, metadata = _literal_as_choices(hint, metadata)
    return _describe(hint, metadata, optional)


def _describe(hint: Any, metadata: typing.Mapping[str, Any], optional: bool) -> str:
    kind = {bool: "true or false", int: "an integer", float: "a finite number", str: "a string"}.get(hint, str(hint))
    choices = metadata.get("choices")
    if choices is not None:
        kind = f"one of {', '.join(map(str, choices))}"
    limits = metadata.get("bounds", {})
    low = next((b for b in ("ge", "gt") if b in limits), None)
    high = next((b for b in ("le", "lt") if b in limits), None)
    if low and high:
        kind += (f" in {'[' if low == 'ge' else '('}{_number(limits[low])}, "
                 f"{_number(limits[high])}{']' if high == 'le' else ')'}")
    else:
        kind += "".join(f" {_SYMBOLS[b]} {_number(limits[b])}" for b in _BOUNDS if b in limits)
    why = metadata.get("why")
    return kind + (" or None" if optional else "") + (f" {why}" if why else "")


def _number(value: float) -> str:
    return str(int(value)) if float(value).is_integer() else str(value)
