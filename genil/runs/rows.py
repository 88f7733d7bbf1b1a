"""A run's tidy rows: per-metric run rows, per-trajectory extrapolation points and its parameter row (see
:mod:`genil.infra.results`)."""

from __future__ import annotations

from collections.abc import Iterable
from typing import Any

import numpy as np
import pandas as pd

from genil.configuration.config import ExperimentConfig
from genil.configuration.overrides import split_override
from genil.core.data import DemoSet
from genil.infra.provenance import HARDWARE_COLUMNS, UNRECORDED
from genil.infra.results import (
    POINT_COLUMNS,
    RUN_COLUMNS,
)
from genil.runs.run_spec import RunSpec


def parameters(config: ExperimentConfig, overrides: Iterable[str]) -> dict[str, Any]:
    """``section.field -> value`` of every field ``overrides`` set, read from ``config`` (the one they resolved
    into), so typed as the config holds it (int, float, bool, str or None; a tuple as its comma-joined text):
    the parameter columns of a run (:data:`genil.infra.results.PARAMETERS_FILE`)."""
    values: dict[str, Any] = {}
    for item in overrides:
        key, _ = split_override(item)
        value: Any = config
        for name in key.split("."):
            value = getattr(value, name)
        values[key] = ",".join(str(v) for v in value) if isinstance(value, tuple) else value
    return dict(sorted(values.items()))


def run_identity(spec: RunSpec, key: str) -> dict[str, Any]:
    """The :data:`~genil.infra.results.RUN_IDENTITY` columns of a resolved run's rows."""
    return {"preset": spec.preset, "task": spec.task, "method": spec.method, "variant": spec.variant,
            "demonstrator": spec.demonstrator, "seed": spec.seed, "config_hash": key}


def demo_returns(demo_set: DemoSet, horizon: int | None) -> tuple[float, float]:
    """True returns of the bad and good demos over their first ``horizon`` steps.

    The normalised score compares a policy evaluated over at most ``horizon``
    steps with the demos over the same horizon, never a capped evaluation
    with full-length demos.
    """
    bad, good = demo_set.trajectories[demo_set.bad], demo_set.trajectories[demo_set.good]
    return float(bad.rewards[:horizon].sum()), float(good.rewards[:horizon].sum())


def stage_hardware(record: dict) -> dict[str, str]:
    """The hardware a stage file's numbers were computed on (stage files older than the record: unrecorded)."""
    return record.get("hardware") or dict.fromkeys(HARDWARE_COLUMNS, UNRECORDED)


def tidy_rows(spec: RunSpec, key: str, code: str, demo_set: DemoSet, extrapolation: dict | None,
              policies: list[dict], horizon: int | None) -> pd.DataFrame:
    """Tidy rows of one run; each stage's rows name the hardware that computed that stage, even when cached."""
    rows = []
    base = {**run_identity(spec, key), "code_version": code}
    if extrapolation is not None:
        made_on = stage_hardware(extrapolation)
        for metric, value in sorted(extrapolation["metrics"].items()):
            rows.append({**base, **made_on, "trial": 0, "stage": "extrapolation", "metric": metric,
                         "value": float(value)})
    bad, good = demo_returns(demo_set, horizon)
    for record in policies:
        returns = np.asarray(record["returns"])
        values = {
            "return_mean": returns.mean(),
            "return_std": returns.std(),
            "normalized_score": (returns.mean() - bad) / (good - bad) if good != bad else np.nan,
            "episode_length_mean": float(np.mean(record["lengths"])),
        }
        if "ppo_reward_per_step" in record:  # PPO on a learned reward (genil.rl.policy_training.LATE_FRACTION)
            values["ppo_reward_per_step"] = record["ppo_reward_per_step"]
        for metric, value in values.items():
            rows.append({**base, **stage_hardware(record), "trial": record["trial"], "stage": "policy",
                         "metric": metric, "value": float(value)})
    return pd.DataFrame(rows, columns=list(RUN_COLUMNS))


def point_rows(spec: RunSpec, key: str, extrapolation: dict | None) -> pd.DataFrame:
    if extrapolation is None:
        return pd.DataFrame(columns=list(POINT_COLUMNS))
    base = run_identity(spec, key)
    return pd.DataFrame([{**base, **p} for p in extrapolation["points"]], columns=list(POINT_COLUMNS))


def parameter_rows(spec: RunSpec, key: str, config: ExperimentConfig) -> pd.DataFrame:
    """The run's row of the parameters table: its identity and its overridden fields' values from ``config``."""
    return pd.DataFrame([{**run_identity(spec, key), **parameters(config, spec.overrides)}])
