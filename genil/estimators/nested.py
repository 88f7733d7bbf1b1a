"""Estimators for nested data: seeds within demonstrators, the demonstrator the independent unit.

Two seeds on one demonstrator learn from the same two demos, so their scores
are correlated; a question about a new pair of demos samples demonstrators,
not seeds. Pure functions in the conventions of :mod:`genil.estimators.stats`:

* ``diffs`` / ``means`` have shape ``(..., n)``: one value per demonstrator
  along the last axis (a paired difference of two methods' demonstrator
  means, or one method's demonstrator means); every leading axis is another
  data set, so a simulation of thousands of data sets is one call;
* ``values`` with ``groups``: one score per unit (a (demonstrator, seed) run)
  and its demonstrator, both of shape ``(n_units,)``;
* what the data cannot tell (fewer than 2 demonstrators, zero variance) is NaN.

The interval over demonstrator means is Student's t (``t_interval``): in the
simulations of ``tests/test_nested_validity.py`` it covers 95 % from 5
demonstrators up, where a percentile bootstrap over demonstrators (one or two
stages) under-covers with so few clusters.
"""

from __future__ import annotations

import warnings
from typing import Any

import numpy as np
import pandas as pd
from numpy.typing import ArrayLike, NDArray
from scipy import stats as sps

Array = NDArray[np.float64]


def _moments(x: ArrayLike) -> tuple[Array, Array, Array]:
    """``(n, mean, sd)`` over the last axis (``sd`` with ddof=1; NaN below 2 values)."""
    values = np.asarray(x, dtype=np.float64)
    n = np.full(values.shape[:-1], values.shape[-1], dtype=np.float64)
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = values.mean(axis=-1) if values.shape[-1] else np.full(values.shape[:-1], np.nan)
        sd = values.std(axis=-1, ddof=1) if values.shape[-1] > 1 else np.full(values.shape[:-1], np.nan)
    return n, mean, sd


def t_interval(means: ArrayLike, confidence: float = 0.95) -> tuple[Array, Array, Array]:
    """Student-t interval of the mean over the last axis: ``(estimate, low, high)``, each of shape ``(...)``.

    ``means`` ``(..., n)`` holds one value per demonstrator; NaN bounds below 2 demonstrators.
    """
    n, mean, sd = _moments(means)
    with np.errstate(invalid="ignore"):
        half = sps.t.ppf(0.5 + confidence / 2.0, n - 1) * sd / np.sqrt(n)
    return mean, mean - half, mean + half


def paired_t(diffs: ArrayLike, confidence: float = 0.95) -> dict[str, Array]:
    """Paired t-test over demonstrators (two-sided, H0: mean difference 0) and its t-interval.

    ``diffs`` ``(..., n)``: per demonstrator, method A's mean over its seeds
    minus method B's. Returns arrays of shape ``(...)``: ``n, mean, sd, t, p,
    low, high`` and ``dz = mean / sd`` (the standardised paired effect). Equal
    to :func:`scipy.stats.ttest_rel` on the two methods' demonstrator means.
    """
    n, mean, sd = _moments(diffs)
    with np.errstate(invalid="ignore", divide="ignore"):
        t = mean / (sd / np.sqrt(n))
        p = 2.0 * sps.t.sf(np.abs(t), n - 1)
        dz = mean / sd
    _, low, high = t_interval(diffs, confidence)
    return {"n": n, "mean": mean, "sd": sd, "t": t, "p": p, "low": low, "high": high, "dz": dz}


def tost_p(diffs: ArrayLike, margin: float) -> Array:
    """Two one-sided paired t-tests of equivalence within ``±margin``: the larger one-sided p, shape ``(...)``.

    H0: the mean difference is ``<= -margin`` or ``>= margin``; a p below
    alpha says the difference lies inside ``(-margin, margin)`` (the
    ``1 - 2 alpha`` t-interval lies inside it). ``diffs`` as in :func:`paired_t`.
    """
    n, mean, sd = _moments(diffs)
    with np.errstate(invalid="ignore", divide="ignore"):
        se = sd / np.sqrt(n)
        above_lower = sps.t.sf((mean + margin) / se, n - 1)
        below_upper = sps.t.cdf((mean - margin) / se, n - 1)
    return np.maximum(above_lower, below_upper)


def wilcoxon_p(diffs: ArrayLike) -> float:
    """Wilcoxon signed-rank p (two-sided) of one sample of per-demonstrator differences, shape ``(n,)``.

    NaN with fewer than 2 differences or none non-zero (scipy's exact method for small n).
    """
    d = np.asarray(diffs, dtype=np.float64)
    if d.size < 2 or not np.any(d != 0.0):
        return float("nan")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # "sample size too small for normal approximation": exact is used
        return float(sps.wilcoxon(d).pvalue)


def icc_oneway(values: ArrayLike, groups: ArrayLike) -> float:
    """Intraclass correlation ICC(1) of ``values`` ``(n_units,)`` grouped by ``groups`` ``(n_units,)``.

    One-way random-effects ANOVA estimator ``(MSB - MSW) / (MSB + (k0 - 1) MSW)``
    with ``k0`` the unbalanced-design group size, clipped at 0. The share of a
    unit's variance that its demonstrator carries. NaN with fewer than 2
    groups, no group of 2 or more units, or no variance at all.
    """
    frame = pd.DataFrame({"value": np.asarray(values, dtype=np.float64), "group": np.asarray(groups)})
    sizes = frame.groupby("group")["value"].size().to_numpy(np.float64)
    n, g = float(sizes.sum()), len(sizes)
    if g < 2 or n - g < 1:
        return float("nan")
    means = frame.groupby("group")["value"].transform("mean")
    grand = frame["value"].mean()
    msb = float(((means - grand) ** 2).sum()) / (g - 1)
    msw = float(((frame["value"] - means) ** 2).sum()) / (n - g)
    k0 = (n - float((sizes**2).sum()) / n) / (g - 1)
    denominator = msb + (k0 - 1.0) * msw
    if denominator <= 0.0:
        return float("nan")
    return max(0.0, (msb - msw) / denominator)


def effective_n(n_units: int, n_groups: int, icc: float) -> float:
    """Independent units worth as much as ``n_units`` in ``n_groups`` of correlation ``icc``.

    ``n_units / (1 + (m - 1) icc)`` with ``m = n_units / n_groups`` seeds per
    demonstrator (Kish's design effect); ``n_units`` when ``m == 1``.
    """
    size = n_units / n_groups if n_groups else float("nan")
    if size == 1.0:
        return float(n_units)
    return float(n_units / (1.0 + (size - 1.0) * icc))


def stratified_t_interval(samples: list[ArrayLike], confidence: float = 0.95) -> tuple[float, float, float]:
    """Mean over strata (tasks) of each stratum's mean, with a Welch-Satterthwaite t-interval.

    ``samples`` are per-task demonstrator means, shapes ``(n_1,), ..., (n_k,)``
    (demonstrators differ between tasks, so strata are independent); every
    task weighs the same. NaN bounds if a task has fewer than 2 demonstrators.
    """
    moments = [_moments(s) for s in samples]
    k = len(moments)
    estimate = float(np.mean([m for _, m, _ in moments]))
    parts = np.array([sd**2 / n for n, _, sd in moments]) / k**2
    dof_parts = np.array([(sd**2 / n) ** 2 / (n - 1) if n > 1 else np.nan for n, _, sd in moments]) / k**4
    se2 = float(parts.sum())
    if not np.isfinite(se2):
        return estimate, float("nan"), float("nan")
    if se2 == 0.0:
        return estimate, estimate, estimate
    half = float(sps.t.ppf(0.5 + confidence / 2.0, se2**2 / dof_parts.sum()) * np.sqrt(se2))
    return estimate, estimate - half, estimate + half


def mixed_effects_difference(values: ArrayLike, is_a: ArrayLike, groups: ArrayLike,
                             confidence: float = 0.95) -> dict[str, Any]:
    """Mixed-effects fit ``value ~ method`` with a random intercept per demonstrator (statsmodels ``MixedLM``, REML).

    All arrays ``(n_units,)``; ``is_a`` is 1 for method A's units, 0 for B's.
    Returns ``estimate`` (A - B), ``low``, ``high``, ``p`` (Wald) and ``note``:
    ``"converged"``, or why there is no estimate (then the numbers are NaN):
    not fitted, on the boundary of the parameter space, or not converged.
    """
    import statsmodels.formula.api as smf
    from statsmodels.tools.sm_exceptions import ConvergenceWarning

    nan = float("nan")
    failed = {"estimate": nan, "low": nan, "high": nan, "p": nan}
    frame = pd.DataFrame({"value": np.asarray(values, dtype=np.float64), "is_a": np.asarray(is_a, dtype=np.float64),
                          "group": np.asarray(groups)})
    if frame["group"].nunique() < 2:
        return {**failed, "note": "not fitted (fewer than 2 demonstrators)"}
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            fit = smf.mixedlm("value ~ is_a", frame, groups=frame["group"]).fit(reml=True)
        except (np.linalg.LinAlgError, ValueError) as error:
            return {**failed, "note": f"did not converge ({type(error).__name__})"}
    trouble = [str(w.message) for w in caught if issubclass(w.category, ConvergenceWarning)]
    if any("boundary" in message for message in trouble):
        return {**failed, "note": "no estimate: the fit is on the boundary (a demonstrator variance of 0)"}
    if not fit.converged or trouble or not np.isfinite(fit.bse["is_a"]):
        reason = trouble[0].split(";")[0].split(".")[0] if trouble else "no finite standard error"
        return {**failed, "note": f"did not converge ({reason})"}
    low, high = fit.conf_int(alpha=1.0 - confidence).loc["is_a"]
    return {"estimate": float(fit.params["is_a"]), "low": float(low), "high": float(high),
            "p": float(fit.pvalues["is_a"]), "note": "converged"}
