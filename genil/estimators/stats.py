"""Estimators for method scores: aggregates, bootstrap intervals, effect sizes.

Pure functions in the style of ``rliable`` (which is not used: it fails to
import beside pandas 3). Conventions shared by every function here:

* A *sample* is a 1-D array of shape ``(n,)``: one score per independent unit
  of one method on one task (a demonstrator's mean over its seeds, or one
  (demonstrator, seed) run at ``--unit run``; trials are averaged first). NaN or infinite scores raise
  :class:`~genil.infra.errors.DataError`: a failed run must be dropped (or re-run)
  explicitly, never averaged in silently.
* A quantity that is undefined for the data at hand (too few runs, zero
  variance) is returned as NaN, never raised.
* Every bootstrap takes ``seed`` explicitly (an ``int``, or a
  :class:`numpy.random.Generator` whose state it advances); the same int seed
  gives the same interval. Nothing touches global random state.
* A *statistic* is a vectorised callable ``statistic(x, axis=-1)`` mapping an
  array of shape ``(..., n)`` to shape ``(...)``, like :func:`numpy.mean`,
  :func:`numpy.median` or :func:`iqm`.

Hypothesis tests and the per-task comparison built on these are in
:mod:`genil.estimators.significance`.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import Any, Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy import stats as sps

from genil.infra.errors import DataError, require

Statistic = Callable[..., Any]
"""``statistic(x, axis=-1)``: shape ``(..., n)`` -> shape ``(...)``."""

SeedLike = int | np.random.Generator
BootstrapMethod = Literal["percentile", "basic", "BCa"]


def as_sample(values: ArrayLike, name: str) -> NDArray[np.float64]:
    """Validate ``values`` as one sample: a finite 1-D float array, shape ``(n,)``.

    Raises :class:`DataError` naming ``name`` if the array is not 1-D or holds
    NaN / infinite values. An empty sample is allowed (statistics of it are NaN).
    """
    x = np.asarray(values, dtype=np.float64)
    if x.ndim != 1:
        raise DataError(f"{name} must be a 1-D array of per-run scores, got shape {x.shape}")
    if not np.all(np.isfinite(x)):
        bad = int(np.count_nonzero(~np.isfinite(x)))
        raise DataError(f"{name} holds {bad} NaN/infinite value(s); drop or re-run the failed runs first")
    return x


def check_bootstrap_args(confidence: float, n_resamples: int) -> None:
    require(0.0 < confidence < 1.0, "confidence", f"must lie in (0, 1), got {confidence}")
    require(n_resamples >= 1, "n_resamples", f"must be >= 1, got {n_resamples}")


def iqm(x: ArrayLike, axis: int | None = None) -> Any:
    """Interquartile mean: the mean of the middle 50 % of ``x``.

    ``x`` has shape ``(..., n)``; with ``axis=None`` (default) it is flattened
    and a float is returned, otherwise the reduction is along ``axis``.
    Uses ``scipy.stats.trim_mean(x, 0.25)``, which trims ``int(0.25 * n)``
    values from each end (so for ``n < 4`` it is the plain mean).
    """
    return sps.trim_mean(x, 0.25, axis=axis)


def bootstrap_ci(
    x: ArrayLike,
    statistic: Statistic = np.mean,
    *,
    confidence: float = 0.95,
    n_resamples: int = 2000,
    method: BootstrapMethod = "percentile",
    seed: SeedLike,
) -> tuple[float, float]:
    """Bootstrap confidence interval ``(low, high)`` of ``statistic`` over sample ``x``.

    ``x`` has shape ``(n,)``. Uses :func:`scipy.stats.bootstrap`; ``method`` is
    ``"percentile"`` (default, as in rliable and :func:`stratified_bootstrap_ci`),
    ``"basic"`` or ``"BCa"`` (better small-sample coverage, but NaN when the
    bootstrap distribution is degenerate).

    Degenerate data, documented rather than raised:

    * ``n < 2``: ``(nan, nan)``. One run says nothing about run-to-run
      variability; ``(x, x)`` would claim a zero-width interval.
    * all values equal (``n >= 2``): ``(s, s)`` with ``s = statistic(x)``;
      every resample equals the data, so the bootstrap distribution is a point.
    """
    sample = as_sample(x, "x")
    check_bootstrap_args(confidence, n_resamples)
    if sample.size < 2:
        return (float("nan"), float("nan"))
    if np.all(sample == sample[0]):
        point = float(statistic(sample, axis=-1))
        return (point, point)
    result = sps.bootstrap(
        (sample,),
        statistic,
        n_resamples=n_resamples,
        confidence_level=confidence,
        method=method,
        rng=np.random.default_rng(seed),
    )
    ci = result.confidence_interval
    return (float(ci.low), float(ci.high))


def stratified_resamples(
    groups: list[NDArray[np.float64]], n_resamples: int, rng: np.random.Generator
) -> NDArray[np.float64]:
    """Resample each group with replacement, keeping its size; concatenate.

    ``groups`` are arrays of shapes ``(n_1,), ..., (n_k,)``; returns shape
    ``(n_resamples, n_1 + ... + n_k)`` whose row ``r`` is one stratified
    bootstrap replicate (group ``g`` occupies the same columns in every row).
    """
    parts = [g[rng.integers(0, g.size, size=(n_resamples, g.size))] for g in groups]
    return np.concatenate(parts, axis=1)


def percentile_interval(replicates: NDArray[np.float64], confidence: float) -> tuple[float, float]:
    """Percentile interval of bootstrap ``replicates`` (shape ``(n_resamples,)``)."""
    tail = (1.0 - confidence) / 2.0
    low, high = np.quantile(replicates, [tail, 1.0 - tail])
    return (float(low), float(high))


def _task_samples(scores_by_task: Mapping[str, ArrayLike], name: str) -> dict[str, NDArray[np.float64]]:
    """Validate a ``{task: scores (n_task,)}`` mapping; tasks sorted by name, none empty."""
    if not scores_by_task:
        raise DataError(f"{name} holds no tasks; give at least one task with scores")
    samples = {task: as_sample(scores_by_task[task], f"{name}[{task!r}]") for task in sorted(scores_by_task)}
    empty = [task for task, s in samples.items() if s.size == 0]
    if empty:
        raise DataError(f"{name} has no runs for task(s) {empty}; drop those tasks or add runs")
    return samples


def stratified_bootstrap_ci(
    scores_by_task: Mapping[str, ArrayLike],
    statistic: Statistic = iqm,
    *,
    confidence: float = 0.95,
    n_resamples: int = 2000,
    seed: SeedLike,
) -> tuple[float, float, float]:
    """Across-task aggregate with a stratified bootstrap CI: ``(estimate, low, high)``.

    ``scores_by_task`` maps each task to that task's per-run scores, shape
    ``(n_task,)`` (sizes may differ). The estimate is ``statistic`` of all
    scores concatenated; each bootstrap replicate resamples runs *within* each
    task independently (so every task keeps its run count), concatenates and
    applies ``statistic``; the interval is the percentile interval of
    ``n_resamples`` replicates. Tasks are visited in sorted-name order, so the
    result does not depend on the mapping's order.

    Scores of different tasks are pooled as they are: normalise them to a
    common scale first (e.g. per-task min-max or demo-normalised returns).
    """
    samples = _task_samples(scores_by_task, "scores_by_task")
    check_bootstrap_args(confidence, n_resamples)
    groups = list(samples.values())
    estimate = float(statistic(np.concatenate(groups), axis=-1))
    replicates = statistic(stratified_resamples(groups, n_resamples, np.random.default_rng(seed)), axis=-1)
    low, high = percentile_interval(np.asarray(replicates, dtype=np.float64), confidence)
    return (estimate, low, high)


def _pairwise_improvement(a: NDArray[np.float64], b: NDArray[np.float64]) -> Any:
    """P(X_a > X_b) + 0.5 P(X_a = X_b) over the last axis: ``(..., n_a), (..., n_b) -> (...)``."""
    diff = a[..., :, None] - b[..., None, :]
    return np.mean((diff > 0) + 0.5 * (diff == 0), axis=(-2, -1))


def probability_of_improvement(a: ArrayLike, b: ArrayLike) -> float:
    """P(X_a > X_b) + 0.5 P(X_a = X_b) for one run of each, samples of shapes ``(n_a,), (n_b,)``.

    Equals the Mann-Whitney ``U`` statistic of ``a`` divided by ``n_a * n_b``
    (0.5 means no tendency either way). NaN if either sample is empty. For an
    across-task version with a CI see :func:`stratified_probability_of_improvement`.
    """
    xa, xb = as_sample(a, "a"), as_sample(b, "b")
    if xa.size == 0 or xb.size == 0:
        return float("nan")
    return float(_pairwise_improvement(xa, xb))


def stratified_probability_of_improvement(
    a_by_task: Mapping[str, ArrayLike],
    b_by_task: Mapping[str, ArrayLike],
    *,
    confidence: float = 0.95,
    n_resamples: int = 2000,
    seed: SeedLike,
) -> tuple[float, float, float]:
    """Average over tasks of :func:`probability_of_improvement`, with a CI: ``(estimate, low, high)``.

    Both mappings send each task to per-run scores of shape ``(n_task,)`` and
    must hold the same tasks. Each bootstrap replicate resamples A's and B's
    runs within each task independently (stratified, as in rliable) and
    averages the per-task probabilities; percentile interval. Scale-free, so
    tasks need no normalisation.
    """
    sa, sb = _task_samples(a_by_task, "a_by_task"), _task_samples(b_by_task, "b_by_task")
    if sa.keys() != sb.keys():
        raise DataError(f"a_by_task and b_by_task must hold the same tasks, got {sorted(sa)} and {sorted(sb)}")
    check_bootstrap_args(confidence, n_resamples)
    rng = np.random.default_rng(seed)
    estimate = float(np.mean([_pairwise_improvement(sa[t], sb[t]) for t in sa]))
    per_task = [
        _pairwise_improvement(
            stratified_resamples([sa[t]], n_resamples, rng), stratified_resamples([sb[t]], n_resamples, rng)
        )
        for t in sa
    ]
    low, high = percentile_interval(np.mean(per_task, axis=0), confidence)
    return (estimate, low, high)


def cliffs_delta(a: ArrayLike, b: ArrayLike) -> float:
    """Cliff's delta ``P(X_a > X_b) - P(X_a < X_b)`` in ``[-1, 1]``; samples ``(n_a,), (n_b,)``.

    Equals ``2 * probability_of_improvement(a, b) - 1``; 1 when every run of
    ``a`` beats every run of ``b``. NaN if either sample is empty.
    """
    return 2.0 * probability_of_improvement(a, b) - 1.0


def cohens_d(a: ArrayLike, b: ArrayLike) -> float:
    """Cohen's d ``(mean_a - mean_b) / s_pooled``; samples of shapes ``(n_a,), (n_b,)``.

    ``s_pooled = sqrt((SS_a + SS_b) / (n_a + n_b - 2))`` with ``SS`` the sum of
    squared deviations from each sample's mean. NaN when undefined: an empty
    sample, ``n_a + n_b < 3``, or zero pooled variance (even if the means differ).
    """
    xa, xb = as_sample(a, "a"), as_sample(b, "b")
    dof = xa.size + xb.size - 2
    if xa.size == 0 or xb.size == 0 or dof < 1:
        return float("nan")
    ss = np.sum((xa - xa.mean()) ** 2) + np.sum((xb - xb.mean()) ** 2)
    if ss == 0.0:
        return float("nan")
    return float((xa.mean() - xb.mean()) / np.sqrt(ss / dof))
