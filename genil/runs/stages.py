"""A run's stage files read back (``fit.json``, ``extrapolation.json``, ``policy_<k>.json``), checked before use.

A stage file is trusted only when it is readable JSON of the shape its writer
(the stage modules of :mod:`genil.runs.runner`) gives it, with values of the right types and in range
(a correlation outside [-1, 1] cannot have been computed, so the file was
edited or damaged). Each reader returns None for an absent file and a
:class:`CorruptStage` naming the file and its first fault for a bad one; the
runner logs that and runs the stage again, so a bad value never reaches the
tidy tables.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from numbers import Real
from pathlib import Path
from typing import Any

from genil.core.metrics import BEYOND_DEMO_KEYS
from genil.infra.progress import Log
from genil.infra.provenance import HARDWARE_COLUMNS

BOUNDED_PREFIXES = {("pearson", "spearman", "kendall", "partial_spearman"): (-1.0, 1.0), ("frac_",): (0.0, 1.0),
                    ("n_",): (0.0, math.inf)}
"""Metric-name prefixes and the closed range their finite values must lie in (NaN: undefined, allowed)."""
REQUIRED_METRICS = ("spearman", "kendall", "partial_spearman_length", *BEYOND_DEMO_KEYS)
POINT_FIELDS = {"role": str, "checkpoint": int, "episode": int, "length": int, "true_return": Real,
                "predicted_return": Real, "true_norm": Real, "predicted_norm": Real}


@dataclass(frozen=True)
class CorruptStage:
    """A stage file that exists but cannot be trusted: ``path`` and what is wrong with it."""

    path: Path
    fault: str

    def __str__(self) -> str:
        return f"{self.path} is corrupt ({self.fault})"


Read = Any | CorruptStage | None


def _number(value: Any) -> bool:
    return isinstance(value, Real) and not isinstance(value, bool)


def _integer(value: Any) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def _load(path: Path) -> Read:
    if not path.exists():
        return None
    try:
        return json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as error:
        return CorruptStage(path, f"unreadable: {type(error).__name__}")


def _metric_fault(name: str, value: Any) -> str | None:
    if not _number(value):
        return f"metric {name} is {value!r}, not a number"
    for prefixes, (low, high) in BOUNDED_PREFIXES.items():
        if name.startswith(prefixes) and math.isfinite(value) and not low <= value <= high:
            return f"metric {name} is {value}, outside [{low:g}, {high:g}]"
    return None


def _point_fault(k: int, point: Any) -> str | None:
    if not isinstance(point, dict) or set(point) != set(POINT_FIELDS):
        return f"point {k} must have exactly the fields {sorted(POINT_FIELDS)}"
    for name, kind in POINT_FIELDS.items():
        if not (_integer(point[name]) if kind is int else _number(point[name]) if kind is Real
                else isinstance(point[name], kind)):
            return f"point {k}'s {name} is {point[name]!r}"
    return None


def _extrapolation_fault(data: Any) -> str | None:
    if not isinstance(data, dict) or not isinstance(data.get("metrics"), dict) or not isinstance(data.get("points"), list):
        return "it must be an object with \"metrics\" and \"points\""
    if missing := [m for m in REQUIRED_METRICS if m not in data["metrics"]]:
        return f"metric(s) {missing} missing"
    if not _integer(data.get("common_length")) or data["common_length"] < 1:
        return f"common_length is {data.get('common_length')!r}, not a positive integer"
    faults = [_metric_fault(name, value) for name, value in data["metrics"].items()]
    faults += [_point_fault(k, point) for k, point in enumerate(data["points"])]
    return next((f for f in faults if f), None) or _hardware_fault(data)


def _hardware_fault(data: dict) -> str | None:
    """A stage's ``hardware`` record, where present: one string per hardware column."""
    made_on = data.get("hardware")
    if made_on is None or (isinstance(made_on, dict) and set(made_on) == set(HARDWARE_COLUMNS)
                           and all(isinstance(v, str) for v in made_on.values())):
        return None
    return f"hardware is {made_on!r}, not one string for each of {list(HARDWARE_COLUMNS)}"


def _policy_fault(data: Any, trial: int) -> str | None:
    if not isinstance(data, dict) or data.get("trial") != trial:
        return f"it must be an object with \"trial\": {trial}"
    returns, lengths = data.get("returns"), data.get("lengths")
    if not isinstance(returns, list) or not returns or not all(_number(r) and math.isfinite(r) for r in returns):
        return f"returns is {returns!r}, not a non-empty list of finite numbers"
    if not isinstance(lengths, list) or len(lengths) != len(returns) or not all(_integer(n) and n >= 1 for n in lengths):
        return f"lengths is {lengths!r}, not one positive integer per return"
    level = data.get("ppo_reward_per_step", 0.0)
    if not (_number(level) and math.isfinite(level)):
        return f"ppo_reward_per_step is {level!r}, not a finite number"
    return _hardware_fault(data)


def _checked(path: Path, fault) -> Read:
    data = _load(path)
    if data is None or isinstance(data, CorruptStage):
        return data
    problem = fault(data)
    return CorruptStage(path, problem) if problem else data


def read_fit_report(path: Path) -> dict | CorruptStage | None:
    """``fit.json``: the fit's report, an object (what it describes is checked by :func:`genil.methods.base.load_learned`)."""
    return _checked(Path(path), lambda data: None if isinstance(data, dict) else "it must be an object")


def read_extrapolation(path: Path) -> dict | CorruptStage | None:
    """``extrapolation.json``: metrics (numbers; correlations in [-1, 1], fractions in [0, 1]) and scored points."""
    return _checked(Path(path), _extrapolation_fault)


def read_policy_record(path: Path, trial: int) -> dict | CorruptStage | None:
    """``policy_<trial>.json``: the trial's true-return evaluation (finite returns, one positive length each)."""
    return _checked(Path(path), lambda data: _policy_fault(data, trial))


def usable(read: Read, log: Log, label: str) -> Any | None:
    """A stage file's checked content, or None (logged when corrupt): then the stage runs again."""
    if isinstance(read, CorruptStage):
        log(f"{label}: {read}; running that stage again")
        return None
    return read
