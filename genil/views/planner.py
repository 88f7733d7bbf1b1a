"""How many demonstrators a paired comparison needs: power of the paired t-test, read from pilot rows.

The primary test (:mod:`genil.estimators.paired`) is a two-sided paired t-test over
demonstrators, Holm-corrected across the ``m`` tasks of its family. Its power
at ``n`` demonstrators and standardised effect ``d_z`` (mean / SD of the
per-demonstrator differences) is exact under normal differences: the
statistic is noncentral t with ``n - 1`` degrees of freedom and noncentrality
``d_z sqrt(n)``. The planner uses Holm's most stringent level, ``alpha / m``
(what the smallest p must clear), so its counts are enough whichever task
turns out strongest. Pilot effects are optimistic (a pilot that had looked
weaker would not prompt a study), so it also gives the count for half the
pilot's effect.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import pandas as pd
from numpy.typing import ArrayLike
from scipy import optimize
from scipy import stats as sps

from genil.estimators.paired import demonstrator_means, seeds_text
from genil.views.reports import ci_text, fmt, markdown_table

MAX_DEMONSTRATORS = 10_000


def paired_power(dz: ArrayLike, n: ArrayLike, alpha: float) -> np.ndarray:
    """Power of the two-sided paired t-test at level ``alpha``; ``dz`` and ``n`` broadcast to the result's shape."""
    dz, n = np.broadcast_arrays(np.asarray(dz, dtype=np.float64), np.asarray(n, dtype=np.float64))
    df = n - 1.0
    critical = sps.t.ppf(1.0 - alpha / 2.0, df)
    shift = dz * np.sqrt(n)
    return sps.nct.sf(critical, df, shift) + sps.nct.cdf(-critical, df, shift)


def demonstrators_needed(dz: float, power: float, alpha: float) -> int | None:
    """The smallest number of demonstrators (>= 2) at which :func:`paired_power` reaches ``power``.

    None if ``dz`` is 0 / undefined or more than :data:`MAX_DEMONSTRATORS` would be needed.
    """
    if not np.isfinite(dz) or dz == 0.0:
        return None
    n = np.arange(2, MAX_DEMONSTRATORS + 1)
    enough = np.flatnonzero(paired_power(abs(dz), n, alpha) >= power)
    return int(n[enough[0]]) if enough.size else None


def dz_interval(dz: float, n: int, confidence: float = 0.95) -> tuple[float, float]:
    """Confidence interval of the paired effect ``d_z`` from ``n`` demonstrators (noncentral t inverted)."""
    if not np.isfinite(dz) or n < 2:
        return (float("nan"), float("nan"))
    t, df, tail = dz * np.sqrt(n), n - 1, (1.0 - confidence) / 2.0

    def tail_gap(nc: float, side: int) -> float:
        """P(T >= t | nc) (side +1, rises with nc) or P(T <= t | nc) (side -1, falls), minus ``tail``.

        Far from ``t`` scipy's noncentral t can return NaN where the probability is ~0: the limit is used."""
        p = sps.nct.sf(t, df, nc) if side > 0 else sps.nct.cdf(t, df, nc)
        return float(p) - tail if np.isfinite(p) else -tail

    bounds = []
    for side in (1, -1):
        reach = 1.0
        while tail_gap(t - side * reach, side) > 0.0:  # walk away from t until the tail probability drops below
            reach *= 2.0
        ends = sorted((t, t - side * reach))
        bounds.append(optimize.brentq(tail_gap, *ends, args=(side,)))
    return (float(bounds[0] / np.sqrt(n)), float(bounds[1] / np.sqrt(n)))


def _within_variance(units: pd.DataFrame) -> float:
    """Pooled within-demonstrator variance of one method's units (NaN with one seed per demonstrator)."""
    deviations = units["value"] - units.groupby("demonstrator")["value"].transform("mean")
    dof = len(units) - units["demonstrator"].nunique()
    return float((deviations**2).sum() / dof) if dof > 0 else float("nan")


def planned_sd(units: pd.DataFrame, a: str, b: str, sd_diff: float, seeds: int | None) -> float:
    """SD of the per-demonstrator difference with ``seeds`` seeds per demonstrator (None: the pilot's).

    ``Var = Var_pilot - s2_a / k_a - s2_b / k_b + (s2_a + s2_b) / seeds``, with
    ``s2`` each method's within-demonstrator variance and ``k`` its mean seeds
    per demonstrator in the pilot; the demonstrator x method part is kept, at
    least 0. NaN if the pilot has one seed per demonstrator and ``seeds`` differs.
    """
    if seeds is None:
        return sd_diff
    parts = []
    for method in (a, b):
        mine = units[units["method"] == method]
        parts.append((_within_variance(mine), len(mine) / mine["demonstrator"].nunique()))
    if all(k == seeds for _, k in parts):
        return sd_diff
    between = max(sd_diff**2 - sum(s2 / k for s2, k in parts), 0.0)
    return float(np.sqrt(between + sum(s2 for s2, _ in parts) / seeds))


def plan_rows(units: pd.DataFrame, *, a: str, b: str, power: float = 0.8, alpha: float = 0.05,
              seeds: int | None = None, tasks: Sequence[str] | None = None) -> tuple[pd.DataFrame, int]:
    """Per task: the pilot's paired effect and the demonstrators needed; returns the rows and ``m``.

    ``units``: one row per (task, method, demonstrator, seed) run, as for
    :func:`genil.estimators.paired.compare_paired`; ``tasks`` orders the rows (default:
    first seen). ``m`` counts the tasks with a pilot
    effect (at least 2 common demonstrators); the level is ``alpha / m``.
    """
    rows = []
    for task in tasks if tasks is not None else dict.fromkeys(units["task"]):
        mine = units[(units["task"] == task) & units["method"].isin([a, b])]
        means = demonstrator_means(mine).pivot(index="demonstrator", columns="method", values="value").dropna()
        mine = mine[mine["demonstrator"].isin(means.index)]
        diffs = (means[a] - means[b]).to_numpy(np.float64) if len(means.columns) == 2 else np.array([])
        n = len(diffs)
        mean = float(diffs.mean()) if n else float("nan")
        sd = float(diffs.std(ddof=1)) if n > 1 else float("nan")
        half = float(sps.t.ppf(0.975, n - 1) * sd / np.sqrt(n)) if n > 1 else float("nan")
        dz = mean / sd if n > 1 and sd > 0 else float("nan")
        planned = planned_sd(mine, a, b, sd, seeds) if n > 1 else float("nan")
        rows.append({"task": str(task), "demonstrators": n,
                     "seeds": seeds_text(mine.groupby(["method", "demonstrator"]).size()), "mean_diff": mean,
                     "diff_low": mean - half, "diff_high": mean + half, "dz": dz,
                     "dz_low": dz_interval(dz, n)[0], "dz_high": dz_interval(dz, n)[1],
                     "dz_planned": mean / planned if planned > 0 else float("nan")})
    m = max(1, sum(np.isfinite(r["dz"]) for r in rows))
    for r in rows:
        level = alpha / m
        r["power_now"] = float(paired_power(r["dz"], max(r["demonstrators"], 2), level)) if np.isfinite(r["dz"]) else np.nan
        r["needed"] = demonstrators_needed(r["dz_planned"], power, level)
        r["needed_half"] = demonstrators_needed(r["dz_planned"] / 2.0, power, level)
    return pd.DataFrame(rows), m


def _with_ci(estimate: float, low: float, high: float, digits: int) -> str:
    return f"{fmt(estimate, digits)} {ci_text(low, high, digits)}" if np.isfinite(low) else fmt(estimate, digits)


def _count(n: object, dz: float) -> str:
    if n is not None and np.isfinite(n):
        return str(int(n))
    return "—" if not np.isfinite(dz) else f"> {MAX_DEMONSTRATORS}"


def plan_text(rows: pd.DataFrame, m: int, *, a: str, b: str, metric: str, power: float, alpha: float,
              seeds: int | None, command: Sequence[str]) -> str:
    """The planner's Markdown: a header naming the level, then one row per task."""
    per = "the pilot's seeds per demonstrator" if seeds is None else f"{seeds} seed(s) per demonstrator"
    header = ["task", "pilot demonstrators × seeds", f"diff ({a} − {b}) [95% CI]", "d_z [95% CI]",
              "d_z planned", "power now", f"demonstrators for {power:.0%}", "at half the effect"]
    body = [[f"`{r['task']}`", f"{r['demonstrators']} × {r['seeds']}",
             _with_ci(r["mean_diff"], r["diff_low"], r["diff_high"], 3),
             _with_ci(r["dz"], r["dz_low"], r["dz_high"], 2), fmt(r["dz_planned"]),
             fmt(r["power_now"]), _count(r["needed"], r["dz_planned"]), _count(r["needed_half"], r["dz_planned"])]
            for r in rows.to_dict("records")]
    lines = [
        f"Planner: `{a}` vs `{b}` on `{metric}`, paired t over demonstrators (`{' '.join(command)}`)",
        "",
        f"- level: Holm's most stringent, alpha / m = {alpha:g} / {m} = {alpha / m:.4g} (m = {m} tasks with a "
        f"pilot effect); power {power:.0%}, two-sided, noncentral t; counts for {per}",
        "- d_z = mean / SD of the per-demonstrator differences (its CI inverts the noncentral t); d_z planned "
        "rescales the SD to the planned seeds per demonstrator; power now: at the pilot's demonstrators",
        "",
        markdown_table(header, body),
    ]
    return "\n".join(lines)
