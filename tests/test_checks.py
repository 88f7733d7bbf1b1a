"""One config style: bounds declared beside the field, one checker, one wording."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np
import pytest

from genil.infra.checks import bounded, check_fields
from genil.infra.errors import ConfigError


@dataclass(frozen=True)
class Example:
    count: int = bounded(3, ge=1)
    rate: float = bounded(0.5, gt=0, le=1)
    fraction: float = bounded(0.1, ge=0, lt=1)
    cap: int | None = bounded(None, ge=2, why="(None: no cap)")
    levels: tuple[float, ...] = bounded((0.0, 1.0), ge=0, le=1)
    mode: Literal["a", "b"] = "a"
    scaling: str = bounded("x", choices=("x", "y"))
    free: float = 0.0
    flag: bool = False

    def __post_init__(self) -> None:
        check_fields(self, "example")


@pytest.mark.parametrize(("changes", "message"), [
    ({"count": 0}, "example.count must be an integer >= 1, got 0"),
    ({"count": True}, "example.count must be an integer >= 1, got True"),
    ({"count": 2.5}, "example.count must be an integer >= 1, got 2.5"),
    ({"rate": 0.0}, "example.rate must be a finite number in (0, 1], got 0.0"),
    ({"fraction": 1.0}, "example.fraction must be a finite number in [0, 1), got 1.0"),
    ({"cap": 1}, "example.cap must be an integer >= 2 or None (None: no cap), got 1"),
    ({"levels": (0.5, 1.5)}, "example.levels[1] must be a finite number in [0, 1], got 1.5"),
    ({"mode": "c"}, "example.mode must be one of a, b, got 'c'"),
    ({"scaling": "z"}, "example.scaling must be one of x, y, got 'z'"),
    ({"free": float("nan")}, "example.free must be a finite number, got nan"),
    ({"flag": 1}, "example.flag must be true or false, got 1"),
])
def test_a_field_off_its_kind_or_bounds_is_named_with_one_wording(changes, message):
    with pytest.raises(ConfigError) as raised:
        Example(**changes)
    assert str(raised.value) == message


def test_values_within_bounds_pass_including_numpy_scalars_and_none():
    """Values at the inclusive bounds, numpy scalars and None are accepted and kept as given."""
    given = dict(count=np.int64(5), rate=1.0, fraction=0.0, cap=None, levels=(0.0,), mode="b", scaling="y", free=-3)
    example = Example(**given)
    assert {name: getattr(example, name) for name in given} == given
    assert type(example.count) is np.int64 and Example(cap=2).cap == 2
