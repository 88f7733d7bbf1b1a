"""Markdown for the paired comparison over demonstrators (:func:`genil.estimators.paired.compare_paired`).

Shared by ``python -m genil compare`` (one metric, exploratory) and the
pre-specified plan's report (:mod:`genil.views.plan_report`), with the lines
(:func:`reading_notes`) that say what their numbers are read against: each
task's scale, and beside a rank correlation what ranking the same trajectories
by episode length alone scores.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
import pandas as pd

from genil.infra.errors import DataError
from genil.views.reports import LENGTH_ONLY, MISSING, ci_text, fmt, load_metric, markdown_table
from genil.views.task_scale import CALIBRATED, task_scales

METHOD_NOTE = (
    "diff = mean(a) − mean(b) over the demonstrators both ran on, each demonstrator's value the mean over its "
    "seeds; 95% CI: Student's t over the per-demonstrator differences; paired t and Wilcoxon signed-rank two-sided; "
    "Holm across the tasks with a verdict; d_z = diff / SD of the per-demonstrator differences. ICC: the share of "
    "a unit's variance its demonstrator carries (one-way ANOVA); effective n = units / (1 + (seeds − 1) ICC). "
    "Fewer than {min_demonstrators} demonstrators: estimates only, no verdict."
)
MIXED_NOTE = (
    "Secondary: mixed-effects fit (statsmodels `MixedLM`, REML) `value ~ method` with a random intercept per "
    "demonstrator, on the units; it has no method × demonstrator term, so where methods disagree between "
    "demonstrators its interval is narrower than the paired test's and it is not used for the verdict."
)


def pair(left: object, right: object) -> str:
    """``"left / right"`` for a cell that shows both methods."""
    return f"{left} / {right}"


def p_text(p: float) -> str:
    """A p-value for a table: three decimals, ``< 0.001`` below that."""
    return "< 0.001" if np.isfinite(p) and p < 0.001 else fmt(p, 3)


def primary_table(result: pd.DataFrame, a: str, b: str, *, first: Sequence[str] = ()) -> str:
    """The per-task (and aggregate) table; ``first`` are leading column names whose values are in ``result``."""
    header = [*first, "task", "demonstrators", f"seeds per demonstrator ({a} / {b})", "ICC", "effective n",
              f"mean {a}", f"mean {b}", "diff", "95% CI (t, demonstrators)", "paired t p", "Wilcoxon p",
              "Holm p", "d_z", "verdict"]
    rows = []
    for r in result.to_dict("records"):
        rows.append([*(f"`{r[c]}`" for c in first), f"`{r['task']}`", str(int(r["n_demonstrators"])),
                     pair(r["seeds_a"], r["seeds_b"]), pair(fmt(r["icc_a"]), fmt(r["icc_b"])),
                     pair(fmt(r["n_eff_a"], 1), fmt(r["n_eff_b"], 1)), fmt(r["mean_a"], 3), fmt(r["mean_b"], 3),
                     fmt(r["mean_diff"], 3), ci_text(r["diff_ci_low"], r["diff_ci_high"], unit="demonstrators"),
                     p_text(r["p"]), p_text(r["wilcoxon_p"]), p_text(r["p_holm"]), fmt(r["dz"]), r["verdict"]])
    return markdown_table(header, rows, "l" * (len(first) + 1) + "r" * 12 + "l")


def mixed_table(result: pd.DataFrame, *, first: Sequence[str] = ()) -> str:
    """The secondary mixed-effects rows (tasks only), with each fit's status."""
    header = [*first, "task", "diff (mixed model)", "95% CI", "p", "fit"]
    rows = [[*(f"`{r[c]}`" for c in first), f"`{r['task']}`", fmt(r["mixed_diff"], 3),
             ci_text(r["mixed_ci_low"], r["mixed_ci_high"]) if np.isfinite(r["mixed_ci_low"]) else MISSING,
             p_text(r["mixed_p"]), r["mixed_note"]]
            for r in result.to_dict("records") if r["task"] != "aggregate"]
    return markdown_table(header, rows, "l" * (len(first) + 1) + "rrrl")


def reading_notes(results_dir: Path, preset: str, method: str, rows: pd.DataFrame,
                  demonstrators: Mapping[str, Sequence[int]]) -> list[str]:
    """A report's lines on what its scores are read against, for the tasks and metrics of ``rows`` (tidy, the
    compared rows): each task's scale where ``rows`` hold :data:`CALIBRATED`, and where they hold a Spearman the
    mean ``spearman_length_only`` of ``method``'s runs on ``demonstrators`` (task -> seeds)."""
    lines = []
    scaled = {t: demonstrators[t] for t in demonstrators if t in set(rows.loc[rows["metric"] == CALIBRATED, "task"])}
    if scaled:
        lines.append(f"`{CALIBRATED}` = (R − R_random) / (R_oracle − R_random), one scale per task from its calibration "
                     "runs on the planned demonstrators: "
                     + "; ".join(s.describe() for s in task_scales(results_dir, preset, scaled).values()))
    ranked = [t for t in demonstrators if t in set(rows.loc[rows["metric"].str.contains("spearman"), "task"])]
    if ranked:
        try:
            length = load_metric(results_dir, preset, LENGTH_ONLY, methods=[method], tasks=ranked)
        except DataError:  # runs made before the metric existed
            return lines
        means = {t: length.loc[(length["task"] == t) & length["demonstrator"].isin(list(demonstrators[t])),
                               "value"].mean() for t in ranked}
        lines.append(f"what ranking the same unseen trajectories by episode length alone scores (`{LENGTH_ONLY}`, mean "
                     f"over `{method}`'s runs; read each Spearman against it): " + "; ".join(
                         f"{t} {v:.3f}" if np.isfinite(v) else f"{t} — (every episode lasts as long)"
                         for t, v in means.items()))
    return lines
