"""The task-scaled policy score an analysis plan may compare on: ``calibrated_score``.

``calibrated_score = (R - R_random) / (R_oracle - R_random)``, where ``R`` is a
run's true return (``return_mean``, the mean over its PPO models) and
``R_oracle`` / ``R_random`` are one pair of numbers per task: the mean true
return of every ``oracle`` / ``random_reward`` calibration run of the task (all
their seeds) among the plan's demonstrators. 0 is what this policy stage makes
of an untrained reward net, 1 what it makes of the true reward.

Why a plan would choose it over ``normalized_score``: the demonstrator-normalised
score divides by each demonstrator's own ``R_good - R_bad``, so a few
demonstrators with small demo gaps carry most of its variance; one scale per
task cannot. It is an affine map of ``return_mean`` per task, so a paired test
of two methods on it gives the p-value of the same test on ``return_mean``
(size a plan on ``return_mean`` with ``python -m genil plan``); what the scale
adds is units in which one equivalence margin means the same on every task.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from genil.infra.errors import DataError
from genil.methods.registry import CALIBRATION
from genil.views.reports import load_metric, unit_means

CALIBRATED = "calibrated_score"
SOURCE = "return_mean"
"""The metric a calibrated score is computed from."""


@dataclass(frozen=True)
class TaskScale:
    """One task's calibration: mean true return of its ``oracle`` and ``random_reward`` runs, and their counts."""

    task: str
    oracle_return: float
    random_return: float
    oracle_runs: int
    random_runs: int

    def apply(self, returns: np.ndarray | pd.Series) -> np.ndarray:
        """``returns`` (any shape, true return) as calibrated scores, same shape."""
        return (np.asarray(returns, np.float64) - self.random_return) / (self.oracle_return - self.random_return)

    def describe(self) -> str:
        return (f"{self.task}: R_oracle {self.oracle_return:.1f} (mean of {self.oracle_runs} runs), R_random "
                f"{self.random_return:.1f} (mean of {self.random_runs} runs)")


def task_scales(results_dir: Path, preset: str, demonstrators: Mapping[str, Sequence[int]]) -> dict[str, TaskScale]:
    """Each task's :class:`TaskScale` from its calibration runs on ``demonstrators`` (task -> seeds).

    A task with no ``oracle`` or no ``random_reward`` run on those demonstrators,
    or whose oracle does not score above its random reward, is a :class:`DataError`
    saying which rows to run.
    """
    rows = load_metric(results_dir, preset, SOURCE, tasks=list(demonstrators))
    runs = unit_means(rows[(rows["stage"] == "policy") & rows["method"].isin(CALIBRATION)])
    scales = {}
    for task, seeds in demonstrators.items():
        mine = runs[(runs["task"] == task) & runs["demonstrator"].isin(list(seeds))]
        per_method = {m: mine.loc[mine["method"] == m, "value"].to_numpy(np.float64) for m in CALIBRATION}
        lacking = [m for m, values in per_method.items() if not values.size]
        if lacking:
            raise DataError(f"{CALIBRATED} on {task} needs calibration runs of {' and '.join(lacking)} on its planned "
                            f"demonstrators; run `python -m genil grid --tasks {task} --methods {' '.join(CALIBRATION)} "
                            "...` into this results folder first")
        scale = TaskScale(task, float(per_method["oracle"].mean()), float(per_method["random_reward"].mean()),
                          int(per_method["oracle"].size), int(per_method["random_reward"].size))
        if not scale.oracle_return > scale.random_return:
            raise DataError(f"{CALIBRATED} on {task}: the oracle's mean return {scale.oracle_return:.1f} is not above the "
                            f"random reward's {scale.random_return:.1f}, so the scale has no direction; compare on "
                            f"{SOURCE} instead")
        scales[task] = scale
    return scales


def calibrate(rows: pd.DataFrame, scales: Mapping[str, TaskScale]) -> pd.DataFrame:
    """``rows`` (tidy, ``value`` a true return) with ``value`` as the calibrated score of its task's scale."""
    values = np.empty(len(rows), np.float64)
    for task, index in rows.groupby("task").indices.items():
        values[index] = scales[str(task)].apply(rows["value"].to_numpy(np.float64)[index])
    return rows.assign(value=values, metric=CALIBRATED)
