"""Comparing two methods: tests, Holm correction, plain-language verdicts, per-task and aggregate rows.

Follows the conventions of :mod:`genil.estimators.stats` (samples of shape ``(n,)``,
explicit ``seed``, NaN for what the data cannot tell).
"""

from __future__ import annotations

import zlib
from collections.abc import Mapping
from typing import Any

import numpy as np
import pandas as pd
from numpy.typing import ArrayLike, NDArray
from scipy import stats as sps
from statsmodels.stats.multitest import multipletests

from genil.estimators.stats import (
    BootstrapMethod,
    SeedLike,
    as_sample,
    check_bootstrap_args,
    cliffs_delta,
    cohens_d,
    percentile_interval,
    probability_of_improvement,
    stratified_resamples,
)
from genil.infra.errors import DataError, require

AGGREGATE = "aggregate"
"""Name of the across-task row in :func:`compare_by_task`."""


def _mean_difference(x: Any, y: Any, axis: int = -1) -> Any:
    """``mean(x) - mean(y)`` along ``axis``: the two-sample bootstrap statistic."""
    return np.mean(x, axis=axis) - np.mean(y, axis=axis)


def _interval_and_welch(xa: NDArray[np.float64], xb: NDArray[np.float64], seed: SeedLike, confidence: float,
                        n_resamples: int, method: BootstrapMethod) -> tuple[float, float, float, float]:
    """``(diff_ci_low, diff_ci_high, welch_t, welch_p)`` of :func:`compare_samples`; ``xa`` ``(n_a,)``, ``xb`` ``(n_b,)``."""
    nan = float("nan")
    if xa.size < 2 or xb.size < 2:
        return nan, nan, nan, nan
    if bool(np.all(xa == xa[0])) and bool(np.all(xb == xb[0])):
        difference = float(xa.mean()) - float(xb.mean())
        return difference, difference, nan, nan
    boot = sps.bootstrap((xa, xb), _mean_difference, n_resamples=n_resamples, confidence_level=confidence,
                         method=method, paired=False, vectorized=True, rng=np.random.default_rng(seed))
    welch = sps.ttest_ind(xa, xb, equal_var=False)
    return (float(boot.confidence_interval.low), float(boot.confidence_interval.high), float(welch.statistic),
            float(welch.pvalue))


def compare_samples(
    a: ArrayLike,
    b: ArrayLike,
    *,
    seed: SeedLike,
    confidence: float = 0.95,
    n_resamples: int = 2000,
    method: BootstrapMethod = "percentile",
) -> dict[str, float]:
    """Compare two independent samples ``a`` (shape ``(n_a,)``) and ``b`` (``(n_b,)``).

    Returns a flat dict of floats (``n_a``, ``n_b`` are ints):

    * ``n_a, n_b, mean_a, mean_b, mean_diff`` (``mean_a - mean_b``);
    * ``diff_ci_low, diff_ci_high``: bootstrap CI of ``mean_diff`` resampling
      the two samples independently (``scipy.stats.bootstrap``, ``paired=False``);
      NaN if ``n_a < 2`` or ``n_b < 2``, a point if both samples are constant;
    * ``welch_t, welch_p``: Welch's unequal-variance t-test, two-sided; NaN if
      a sample has fewer than 2 runs or both have zero variance;
    * ``mannwhitney_u, mannwhitney_p``: Mann-Whitney U of ``a``, two-sided;
    * ``cohens_d``, ``cliffs_delta``, ``prob_improvement`` (see those functions).

    Positive ``mean_diff`` / ``cohens_d`` / ``cliffs_delta`` and
    ``prob_improvement > 0.5`` all mean ``a`` scores higher.
    """
    xa, xb = as_sample(a, "a"), as_sample(b, "b")
    check_bootstrap_args(confidence, n_resamples)
    nan = float("nan")
    na, nb = int(xa.size), int(xb.size)
    mean_a = float(xa.mean()) if na else nan
    mean_b = float(xb.mean()) if nb else nan

    ci_low, ci_high, welch_t, welch_p = _interval_and_welch(xa, xb, seed, confidence, n_resamples, method)

    mw_u = mw_p = nan
    if na and nb:
        mw = sps.mannwhitneyu(xa, xb, alternative="two-sided")
        mw_u, mw_p = float(mw.statistic), float(mw.pvalue)

    return {
        "n_a": na,
        "n_b": nb,
        "mean_a": mean_a,
        "mean_b": mean_b,
        "mean_diff": mean_a - mean_b,
        "diff_ci_low": ci_low,
        "diff_ci_high": ci_high,
        "welch_t": welch_t,
        "welch_p": welch_p,
        "mannwhitney_u": mw_u,
        "mannwhitney_p": mw_p,
        "cohens_d": cohens_d(xa, xb),
        "cliffs_delta": cliffs_delta(xa, xb),
        "prob_improvement": probability_of_improvement(xa, xb),
    }


def holm_correct(pvalues: ArrayLike) -> NDArray[np.float64]:
    """Holm-Bonferroni adjusted p-values, shape ``(m,)`` -> ``(m,)``, NaN-safe.

    NaN entries (tests that could not be run) stay NaN and do not count
    towards the family size; the others are corrected among themselves with
    ``statsmodels.stats.multitest.multipletests(method="holm")``.
    """
    p = np.asarray(pvalues, dtype=np.float64)
    if p.ndim != 1:
        raise DataError(f"pvalues must be a 1-D array, got shape {p.shape}")
    tested = ~np.isnan(p)
    if np.any((p[tested] < 0.0) | (p[tested] > 1.0)):
        raise DataError(f"pvalues must lie in [0, 1] (or be NaN), got {p.tolist()}")
    adjusted = np.full_like(p, np.nan)
    if np.any(tested):
        adjusted[tested] = multipletests(p[tested], method="holm")[1]
    return adjusted


def verdict(
    result: Mapping[str, float],
    *,
    alpha: float = 0.05,
    min_seeds: int = 5,
    name_a: str = "A",
    name_b: str = "B",
) -> str:
    """Plain-language reading of a :func:`compare_samples` / :func:`compare_by_task` row.

    * ``"not enough units (n_a=3, n_b=3; need ≥ 5 per method)"`` if either
      sample has fewer than ``min_seeds`` runs (checked first: with few runs a
      p-value is not worth reading);
    * otherwise, with ``p`` the Holm-corrected ``p_holm`` if the row has it,
      else ``welch_p``: ``"A better than B (p_holm=0.0031)"`` or
      ``"B better than A (...)"`` when ``p < alpha``, the direction being the
      sign of ``mean_diff`` (Welch tests the mean, so they agree), and
      ``"no significant difference (...)"`` otherwise, NaN ``p`` included.

    ``name_a`` / ``name_b`` replace "A" / "B" in the text.
    """
    require(0.0 < alpha < 1.0, "alpha", f"must lie in (0, 1), got {alpha}")
    require(min_seeds >= 2, "min_seeds", f"must be >= 2, got {min_seeds}")
    n_a, n_b = int(result["n_a"]), int(result["n_b"])
    if n_a < min_seeds or n_b < min_seeds:
        return f"not enough units (n_a={n_a}, n_b={n_b}; need ≥ {min_seeds} per method)"
    key = "p_holm" if "p_holm" in result else "welch_p"
    p = float(result[key])
    shown = f"({key}={p:.3g})"
    if not p < alpha:
        return f"no significant difference {shown}"
    if result["mean_diff"] > 0:
        return f"{name_a} better than {name_b} {shown}"
    return f"{name_b} better than {name_a} {shown}"


def _standardise(a: NDArray[np.float64], b: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Standardise one task's scores of both methods by their pooled mean and SD.

    Shapes ``(n_a,), (n_b,)`` in and out. The SD (``ddof=1``) is over both
    methods' runs together, so it does not favour either; if all runs are
    equal the scores become 0.
    """
    pooled = np.concatenate([a, b])
    centre = pooled.mean()
    scale = pooled.std(ddof=1) if pooled.size > 1 else 0.0
    if scale == 0.0:
        return np.zeros_like(a), np.zeros_like(b)
    return (a - centre) / scale, (b - centre) / scale


def _task_rng(seed: int, task: str) -> np.random.Generator:
    """Generator derived from ``(seed, task)``: a task's CI ignores which other tasks exist."""
    return np.random.default_rng([seed, zlib.crc32(task.encode("utf-8"))])


def _samples_by_task(df: pd.DataFrame, a: str, b: str, metric_column: str, method_column: str,
                     task_column: str) -> tuple[dict[str, dict[str, NDArray[np.float64]]], list[str]]:
    """Method -> task -> its scores (shape ``(n,)``) for ``a`` and ``b``, and the sorted tasks; checks of
    :func:`compare_by_task`."""
    missing = [c for c in (metric_column, method_column, task_column) if c not in df.columns]
    if missing:
        raise DataError(f"results table lacks column(s) {missing}; it has {list(df.columns)}")
    require(a != b, "b", f"must differ from a, both are {a!r}")
    methods = sorted(df[method_column].astype(str).unique())
    tasks_present = sorted(df[task_column].astype(str).unique())
    absent = [m for m in (a, b) if m not in methods]
    if absent:
        raise DataError(
            f"no rows for method(s) {absent} in column {method_column!r}; "
            f"methods present: {methods}; tasks present: {tasks_present}"
        )
    chosen = df[df[method_column].astype(str).isin([a, b])]
    samples: dict[str, dict[str, NDArray[np.float64]]] = {a: {}, b: {}}
    for (method, task), group in chosen.groupby([method_column, task_column], sort=True):
        samples[str(method)][str(task)] = as_sample(
            group[metric_column].to_numpy(dtype=np.float64), f"{metric_column} of {method}/{task}"
        )
    tasks = sorted(samples[a].keys() | samples[b].keys())
    lacking = {m: sorted(set(tasks) - samples[m].keys()) for m in (a, b)}
    if lacking[a] or lacking[b]:
        raise DataError(
            f"both methods need runs on every compared task: {a!r} lacks {lacking[a]}, "
            f"{b!r} lacks {lacking[b]}; filter the table to the common tasks"
        )
    if AGGREGATE in tasks:
        raise DataError(f"task name {AGGREGATE!r} is reserved for the across-task row; rename that task")
    return samples, tasks


def compare_by_task(
    df: pd.DataFrame,
    *,
    a: str,
    b: str,
    metric_column: str = "value",
    method_column: str = "method",
    task_column: str = "task",
    seed: int,
    confidence: float = 0.95,
    n_resamples: int = 2000,
    alpha: float = 0.05,
    min_seeds: int = 5,
) -> pd.DataFrame:
    """Compare method ``a`` against ``b`` on every task and across tasks.

    ``df`` is tidy: one row per run, holding at least ``task_column``,
    ``method_column`` and ``metric_column`` (filter it to one metric and one
    preset first). Both methods must have runs on the same tasks.

    Returns one row per task (sorted by name) and a last row whose task is
    ``"aggregate"``; columns ``task, method_a, method_b``, every key of
    :func:`compare_samples`, ``p_holm`` and ``verdict``.

    * Task rows: :func:`compare_samples` on that task's raw scores; ``p_holm``
      is the Welch p Holm-corrected across the task rows (the per-task family).
    * Aggregate row: each task's scores of both methods are standardised by the
      pooled mean and SD of that task's runs (so a 3000-return task does not
      outweigh a 300-return one, and the task main effect is removed), then
      pooled across tasks and compared with :func:`compare_samples`: means,
      ``mean_diff`` and effect sizes are in pooled-SD units, Welch and
      Mann-Whitney run on the pooled standardised scores. Its diff CI is a
      stratified bootstrap of the same ``mean_diff``: runs of each method are
      resampled within each task (percentile interval). The aggregate is one
      pre-specified primary hypothesis, outside the per-task family, so its
      ``p_holm`` is its own Welch p. ``n_a``/``n_b`` count all runs.

    Each row's bootstrap is seeded from ``(seed, task)``, so adding a task
    leaves the other rows unchanged. Raises :class:`DataError` if a column is
    missing, a method has no rows (the message lists the methods and tasks that
    exist), a task lacks one of the methods, a task is named ``"aggregate"``,
    or a score is NaN.
    """
    samples, tasks = _samples_by_task(df, a, b, metric_column, method_column, task_column)

    def row(task: str, xa: NDArray[np.float64], xb: NDArray[np.float64]) -> dict[str, Any]:
        result = compare_samples(xa, xb, seed=_task_rng(seed, task), confidence=confidence, n_resamples=n_resamples)
        return {"task": task, "method_a": a, "method_b": b, **result}

    rows = [row(task, samples[a][task], samples[b][task]) for task in tasks]
    for r, p in zip(rows, holm_correct([r["welch_p"] for r in rows]), strict=True):
        r["p_holm"] = float(p)

    standardised = [_standardise(samples[a][t], samples[b][t]) for t in tasks]
    za, zb = [z[0] for z in standardised], [z[1] for z in standardised]
    aggregate = row(AGGREGATE, np.concatenate(za), np.concatenate(zb))
    # Same estimand (difference of pooled standardised means), but resampled
    # within tasks: replaces compare_samples' CI, which pools the runs first.
    rng = _task_rng(seed, AGGREGATE)
    diffs = np.mean(stratified_resamples(za, n_resamples, rng), axis=1) - np.mean(
        stratified_resamples(zb, n_resamples, rng), axis=1
    )
    aggregate["diff_ci_low"], aggregate["diff_ci_high"] = percentile_interval(diffs, confidence)
    aggregate["p_holm"] = aggregate["welch_p"]
    rows.append(aggregate)

    for r in rows:
        r["verdict"] = verdict(r, alpha=alpha, min_seeds=min_seeds, name_a=a, name_b=b)
    return pd.DataFrame(rows)
