"""Comparing two methods with the demonstrator as the unit: paired tests over demonstrators, Holm, verdicts.

For each task, both methods' units (one (demonstrator, seed) run each, its
value the mean over the run's PPO models) are averaged per demonstrator; the
demonstrators both methods ran on are paired, and the primary test is the
paired t-test of ``mean_a - mean_b`` over them, with the Wilcoxon signed-rank
test beside it, Holm-corrected across the tasks. An imported demo set is one
demonstrator. A task with fewer than ``min_demonstrators`` gets estimates and
no verdict. Where an equivalence ``margin`` is given, two one-sided tests
(TOST, Holm-corrected likewise) can decide a tie. A mixed-effects fit (method
fixed, demonstrator random intercept) is a secondary estimate.

The seed-level analysis (every run an independent sample) is
:func:`genil.estimators.significance.compare_by_task`.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
import pandas as pd

from genil.estimators.nested import effective_n, icc_oneway, mixed_effects_difference, paired_t, tost_p, wilcoxon_p
from genil.estimators.significance import AGGREGATE, holm_correct
from genil.infra.errors import DataError, require

MIN_DEMONSTRATORS = 5
"""Below this many paired demonstrators a task gets estimates only."""


def demonstrator_means(units: pd.DataFrame) -> pd.DataFrame:
    """Per (task, method, demonstrator): ``value`` (mean over its units) and ``seeds`` (how many units)."""
    grouped = units.groupby(["task", "method", "demonstrator"], as_index=False)
    return grouped.agg(value=("value", "mean"), seeds=("value", "size"))


def seeds_text(counts: Any) -> str:
    """Seeds per demonstrator: ``"2"``, or ``"1–3"`` when they differ."""
    values = sorted(set(int(c) for c in counts))
    if not values:
        return "—"
    return str(values[0]) if len(values) == 1 else f"{values[0]}–{values[-1]}"


def nesting(units: pd.DataFrame) -> dict[str, Any]:
    """``demonstrators``, ``seeds`` (per demonstrator, as text), ``icc`` and ``n_eff`` of one cell's units.

    ``units``: one row per (demonstrator, seed) run of one method on one task, columns ``demonstrator, value``.
    """
    sizes = units.groupby("demonstrator").size()
    icc = icc_oneway(units["value"], units["demonstrator"])
    return {"demonstrators": len(sizes), "seeds": seeds_text(sizes), "icc": icc,
            "n_eff": effective_n(len(units), len(sizes), icc)}


def _task_row(units: pd.DataFrame, a: str, b: str, margin: float | None) -> dict[str, Any]:
    """The paired comparison of one task; ``units`` holds both methods' runs on the common demonstrators."""
    means = demonstrator_means(units).pivot(index="demonstrator", columns="method", values="value")
    diffs = (means[a] - means[b]).to_numpy(np.float64)
    test = {k: float(v) for k, v in paired_t(diffs).items()}
    mixed = mixed_effects_difference(units["value"], units["method"] == a, units["demonstrator"])
    cells = {m: nesting(units[units["method"] == m]) for m in (a, b)}
    return {
        "n_demonstrators": int(test["n"]),
        **{f"{key}_{side}": cells[m][key] for side, m in (("a", a), ("b", b)) for key in ("seeds", "icc", "n_eff")},
        "mean_a": float(means[a].mean()), "mean_b": float(means[b].mean()), "mean_diff": test["mean"],
        "diff_ci_low": test["low"], "diff_ci_high": test["high"], "sd_diff": test["sd"], "dz": test["dz"],
        "t": test["t"], "p": test["p"], "wilcoxon_p": wilcoxon_p(diffs),
        "tost_margin": np.nan if margin is None else float(margin),
        "tost_p": np.nan if margin is None else float(tost_p(diffs, margin)),
        "mixed_diff": mixed["estimate"], "mixed_ci_low": mixed["low"], "mixed_ci_high": mixed["high"],
        "mixed_p": mixed["p"], "mixed_note": mixed["note"],
    }


def _standardised_diffs(units: pd.DataFrame, a: str, b: str) -> np.ndarray:
    """One task's per-demonstrator differences divided by the SD of all its units (both methods pooled)."""
    means = demonstrator_means(units).pivot(index="demonstrator", columns="method", values="value")
    scale = float(units["value"].std(ddof=1)) if len(units) > 1 else 0.0
    diffs = (means[a] - means[b]).to_numpy(np.float64)
    return diffs / scale if scale > 0.0 else np.zeros_like(diffs)


def _aggregate_row(per_task: dict[str, pd.DataFrame], a: str, b: str) -> dict[str, Any]:
    """Across tasks: every (task, demonstrator) difference in its task's SD units, pooled; paired t over them."""
    diffs = np.concatenate([_standardised_diffs(u, a, b) for u in per_task.values()])
    test = {k: float(v) for k, v in paired_t(diffs).items()}
    nan = float("nan")
    return {"n_demonstrators": int(test["n"]), "seeds_a": "—", "icc_a": nan, "n_eff_a": nan, "seeds_b": "—",
            "icc_b": nan, "n_eff_b": nan, "mean_a": nan, "mean_b": nan, "mean_diff": test["mean"],
            "diff_ci_low": test["low"], "diff_ci_high": test["high"], "sd_diff": test["sd"], "dz": test["dz"],
            "t": test["t"], "p": test["p"], "wilcoxon_p": wilcoxon_p(diffs), "tost_margin": nan, "tost_p": nan,
            "mixed_diff": nan, "mixed_ci_low": nan, "mixed_ci_high": nan, "mixed_p": nan,
            "mixed_note": "not fitted across tasks"}


def paired_verdict(row: dict[str, Any], *, alpha: float, min_demonstrators: int, name_a: str, name_b: str) -> str:
    """Plain-language reading of one row of :func:`compare_paired` (its ``p_holm`` and ``tost_p_holm``)."""
    n = int(row["n_demonstrators"])
    if n < min_demonstrators:
        return f"estimates only ({n} demonstrator{'' if n == 1 else 's'}; a verdict needs ≥ {min_demonstrators})"
    p, shown = float(row["p_holm"]), f"(p_holm={float(row['p_holm']):.3g})"
    if p < alpha:
        better, worse = (name_a, name_b) if row["mean_diff"] > 0 else (name_b, name_a)
        return f"{better} better than {worse} {shown}"
    if np.isfinite(row["tost_margin"]):
        tost = f"TOST p_holm={float(row['tost_p_holm']):.3g}"
        if float(row["tost_p_holm"]) < alpha:
            return f"equivalent within ±{row['tost_margin']:g} ({tost}; difference p_holm={p:.3g})"
        return f"no significant difference {shown}; equivalence within ±{row['tost_margin']:g} not shown ({tost})"
    return f"no significant difference {shown}"


def compare_paired(units: pd.DataFrame, *, a: str, b: str, alpha: float = 0.05, margin: float | None = None,
                   min_demonstrators: int = MIN_DEMONSTRATORS, tasks: Sequence[str] | None = None) -> pd.DataFrame:
    """Compare ``a`` with ``b`` per task (and across tasks), the demonstrator as the unit.

    ``units``: one row per (task, method, demonstrator, seed) run, columns
    ``task, method, demonstrator, seed, value`` (one metric). Per task only the
    demonstrators both methods ran on count. Returns one row per task (in the
    order of ``tasks``, default: first seen) and a last ``"aggregate"`` row: ``task, method_a,
    method_b``, the keys of the per-task computation (``n_demonstrators``;
    ``seeds_*``, ``icc_*``, ``n_eff_*`` per method; means, ``mean_diff`` with
    its t-interval ``diff_ci_*``, ``sd_diff``, ``dz``, ``t``, ``p``,
    ``wilcoxon_p``; ``tost_margin``, ``tost_p``; ``mixed_*``), ``p_holm``,
    ``tost_p_holm`` and ``verdict``. Holm runs over the tasks that get a
    verdict; the aggregate (standardised differences pooled) is its own
    hypothesis, its ``p_holm`` its own p.
    """
    require(a != b, "b", f"must differ from a, both are {a!r}")
    per_task: dict[str, pd.DataFrame] = {}
    for task in tasks if tasks is not None else dict.fromkeys(units["task"]):
        mine = units[units["task"] == task]
        common = set(mine.loc[mine["method"] == a, "demonstrator"]) & set(mine.loc[mine["method"] == b, "demonstrator"])
        if common:
            per_task[str(task)] = mine[mine["method"].isin([a, b]) & mine["demonstrator"].isin(common)]
    if not per_task:
        raise DataError(f"{a!r} and {b!r} ran on no common demonstrator of any task; nothing to pair")
    if AGGREGATE in per_task:
        raise DataError(f"task name {AGGREGATE!r} is reserved for the across-task row; rename that task")
    rows = [{"task": t, "method_a": a, "method_b": b, **_task_row(u, a, b, margin)} for t, u in per_task.items()]
    tested = [r["n_demonstrators"] >= min_demonstrators for r in rows]
    for key in ("p", "tost_p"):
        adjusted = holm_correct([r[key] if ok else np.nan for r, ok in zip(rows, tested, strict=True)])
        for r, value in zip(rows, adjusted, strict=True):
            r[f"{key}_holm"] = float(value)
    aggregate = {"task": AGGREGATE, "method_a": a, "method_b": b, **_aggregate_row(per_task, a, b)}
    aggregate["p_holm"], aggregate["tost_p_holm"] = aggregate["p"], np.nan
    rows.append(aggregate)
    for r in rows:
        r["verdict"] = paired_verdict(r, alpha=alpha, min_demonstrators=min_demonstrators, name_a=a, name_b=b)
    return pd.DataFrame(rows)
