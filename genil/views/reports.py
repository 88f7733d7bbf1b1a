"""Views of the tidy tables: selection, units, formatting and the two arms' rows shared by every view.

Nothing here is typed in by hand: every number comes from
``results/<preset>/runs.parquet`` (see :mod:`genil.infra.results`), and every file
is regenerated whole, atomically. Only the ``"default"`` variant (the
preset's own config) is ranked; ablation variants are listed, not mixed in.

Statistical units:

* A *run* is one (demonstrator, seed) run: one reward-learning run on one
  demonstrator's demos; its score is the mean over its PPO models, because
  models trained on one learned reward are not independent. Seeds on one
  demonstrator share its demos, so the *unit* of every view is the
  demonstrator (``unit="demonstrator"``, the default): its runs are averaged
  first. ``unit="run"`` treats every run as independent (the seed-level
  analysis), and the views say so. Every report names its unit in its header.
* **Calibration.** The ``oracle`` and ``random_reward`` rows
  (:data:`genil.methods.registry.CALIBRATION`) give each run a second normalisation
  ``(R - R_random) / (R_oracle - R_random)`` (:func:`calibrated_scores`).
* **Comparison**: :func:`comparison_rows` gives two arms' rows; the exploratory
  report is :mod:`genil.views.comparison`, the leaderboard
  :mod:`genil.views.leaderboard`, the pre-specified analysis
  :mod:`genil.views.analysis_plan`.
"""

from __future__ import annotations

import re
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path

import numpy as np
import pandas as pd

from genil.core.tasks import TASKS
from genil.infra.errors import DataError
from genil.infra.provenance import mixed_hardware
from genil.infra.results import UNIT, describe_available, load_runs, table_path
from genil.methods.registry import CALIBRATION, REGISTRY

SCORE = "normalized_score"
CORRELATIONS = ("spearman", "kendall", "partial_spearman_length")
"""Extrapolation correlations on all unseen trajectories."""
BEYOND_DEMO = ("spearman_above_good", "frac_above_good_ranked_above")
"""Beyond-demo metrics (see :func:`genil.core.metrics.beyond_demo_metrics`)."""
LENGTH_ONLY = "spearman_length_only"
"""What ranking the unseen trajectories by episode length alone scores (:func:`genil.core.metrics.length_confound_baseline`)."""
BOARD_METRICS = (CORRELATIONS[0], LENGTH_ONLY, *CORRELATIONS[1:], *BEYOND_DEMO)
"""Extrapolation metrics shown beside the policy scores (mean over runs), counting steps beside the Spearman."""
N_RESAMPLES = 2000
CONFIDENCE = 0.95
MISSING = "—"


# ----------------------------------------------------------------------------
# Shared by every view (reports here, paper_figures/*): order, select, describe.


def _ordered(names: Iterable[str], order: Sequence[str]) -> list[str]:
    """``names`` in ``order`` first, then the rest alphabetically."""
    unique = set(names)
    return [n for n in order if n in unique] + sorted(unique - set(order))


def order_tasks(names: Iterable[str]) -> list[str]:
    """Tasks in the registry's order (MuJoCo first, as in the paper's Table 1)."""
    return _ordered(names, list(TASKS))


def order_methods(names: Iterable[str]) -> list[str]:
    """Methods in the registry's order: genil, trex, drex, bc, then any others."""
    return _ordered(names, list(REGISTRY))


def select(table: pd.DataFrame, *, what: str, tasks: Sequence[str] | None = None,
           methods: Sequence[str] | None = None) -> pd.DataFrame:
    """Rows of ``table`` for the requested tasks and methods (``None``: all present).

    Raises :class:`DataError` listing what exists (``task: methods; ...``) when
    nothing is left, a requested task or method has no rows, or (both given)
    a requested (task, method) pair has none. ``what`` names the rows in the
    message, e.g. ``"policy results ('return_mean') of preset 'smoke'"``.
    """
    rows = table
    if tasks:
        rows = rows[rows["task"].isin(tasks)]
    if methods:
        rows = rows[rows["method"].isin(methods)]
    present = set(zip(rows["task"], rows["method"], strict=True))
    if tasks and methods:
        missing = [f"{t}/{m}" for t in tasks for m in methods if (t, m) not in present]
    else:
        missing = [t for t in tasks or () if t not in set(rows["task"])]
        missing += [m for m in methods or () if m not in set(rows["method"])]
    if missing or rows.empty:
        lacking = f" for {', '.join(missing)}" if missing else ""
        raise DataError(f"no {what}{lacking}; available: {describe_available(table)}")
    return rows.reset_index(drop=True)


def load_metric(results_dir: Path, preset: str, metric: str, *, tasks: Sequence[str] | None = None,
                methods: Sequence[str] | None = None, variant: str | None = "default") -> pd.DataFrame:
    """The tidy rows of one ``metric`` of a preset, filtered with :func:`select`."""
    runs = load_runs(results_dir, preset, variant=variant)
    rows = runs[runs["metric"] == metric]
    if rows.empty:
        metrics = sorted(runs["metric"].unique())
        raise DataError(
            f"no {metric!r} rows for preset {preset!r} in {table_path(results_dir, preset)} "
            f"(metrics present: {metrics or 'none'}); policy metrics need `--stage policy` or `--stage all`"
        )
    return select(rows, what=f"{metric!r} results of preset {preset!r}", tasks=tasks, methods=methods)


UNITS = ("run", "demonstrator")
"""``run``: one (demonstrator, seed) run is a unit; ``demonstrator``: its runs are averaged first."""


def unit_means(rows: pd.DataFrame, unit: str = "run") -> pd.DataFrame:
    """One row per unit: mean ``value`` over trials (PPO models) per (task, method, demonstrator, seed);
    with ``unit="demonstrator"`` then the mean over seeds per (task, method, demonstrator)."""
    if unit not in UNITS:
        raise DataError(f"unknown unit {unit!r}; choose one of: {', '.join(UNITS)}")
    units = rows.groupby(["task", "method", *UNIT], as_index=False)["value"].mean()
    if unit == "demonstrator":
        units = units.groupby(["task", "method", "demonstrator"], as_index=False)["value"].mean()
    return units


def unit_columns(rows: pd.DataFrame) -> list[str]:
    """The columns of ``rows`` that name one run: its demonstrator and seed."""
    return [c for c in UNIT if c in rows.columns]


def describe_unit(unit: str) -> str:
    return ("one (demonstrator, seed) run" if unit == "run"
            else "one demonstrator (the mean of its (demonstrator, seed) runs)")


def calibrated_scores(runs: pd.DataFrame, unit: str = "run") -> pd.DataFrame:
    """Per (task, method, unit): ``return`` (mean ``return_mean`` over its PPO models) and ``calibrated``.

    ``calibrated = (R - R_random) / (R_oracle - R_random)``, where ``R_oracle`` /
    ``R_random`` are the mean returns over the ``oracle`` / ``random_reward``
    runs of the same task and demonstrator: 0 is what PPO makes of an
    untrained reward net, 1 what it makes of the true reward. NaN where a
    calibration row is missing or the two are equal. ``unit`` as in :func:`unit_means`.
    """
    rows = runs[(runs["stage"] == "policy") & (runs["metric"] == "return_mean")]
    per_run = unit_means(rows).rename(columns={"value": "return"})
    reference = ["task", "demonstrator"]
    calibration = per_run[per_run["method"].isin(CALIBRATION)]
    means = calibration.pivot_table(index=reference, columns="method", values="return", aggfunc="mean")
    means = means.reindex(columns=list(CALIBRATION)).reset_index()
    merged = per_run.merge(means, on=reference, how="left")
    span = merged["oracle"] - merged["random_reward"]
    per_run["calibrated"] = ((merged["return"] - merged["random_reward"]) / span.where(span != 0)).to_numpy()
    if unit == "demonstrator":
        per_run = per_run.groupby(["task", "method", "demonstrator"], as_index=False)[["return", "calibrated"]].mean()
    return per_run


def mean_extrapolation(runs: pd.DataFrame, metrics: Sequence[str] = BOARD_METRICS) -> pd.DataFrame:
    """Extrapolation ``metrics``, mean over runs (NaN runs skipped); index (task, method), one column each.

    A metric without rows (e.g. one added after the runs were made) is an all-NaN column.
    """
    rows = runs[(runs["stage"] == "extrapolation") & runs["metric"].isin(metrics)]
    means = rows.pivot_table(index=["task", "method"], columns="metric", values="value", aggfunc="mean")
    return means.reindex(columns=list(metrics))


def join_sorted(values: Iterable[object]) -> str:
    """The distinct ``values``, sorted, comma-separated (an em dash when there are none)."""
    return ", ".join(str(v) for v in sorted(set(values))) or MISSING


def provenance(rows: pd.DataFrame) -> str:
    """One line: demonstrators, seeds, number of runs and code version(s) of ``rows``."""
    n_runs = len(rows[["task", "method", *UNIT]].drop_duplicates())
    return (f"demonstrators {join_sorted(rows['demonstrator'].astype(int))}; seeds {join_sorted(rows['seed'].astype(int))}; "
            f"{n_runs} runs (task × method × demonstrator × seed); code {join_sorted(rows['code_version'])}")


def fmt(value: float, digits: int = 2) -> str:
    """A number for a table; NaN (nothing to show) becomes an em dash."""
    return MISSING if not np.isfinite(value) else f"{value:.{digits}f}"


def markdown_table(header: Sequence[str], rows: Iterable[Sequence[str]], align: str | None = None) -> str:
    """A GitHub Markdown table; ``align`` has one of ``l``/``r`` per column (default: first left, rest right)."""
    align = align or "l" + "r" * (len(header) - 1)
    rule = ["---" if a == "l" else "---:" for a in align]
    lines = [header, rule, *rows]
    return "\n".join("| " + " | ".join(cells) + " |" for cells in lines) + "\n"


def ci_text(low: float, high: float, digits: int = 3, unit: str = "runs") -> str:
    """``[low, high]`` for a table; an interval that could not be computed says why (fewer than 2 ``unit``)."""
    return f"[{fmt(low, digits)}, {fmt(high, digits)}]" if np.isfinite(low) else f"{MISSING} (< 2 {unit})"


def natural_key(text: str) -> list[str | int]:
    """Sort key that orders ``step=3`` before ``step=27``."""
    return [int(part) if part.isdigit() else part for part in re.split(r"(\d+)", text)]


# ----------------------------------------------------------------------------
# The two arms of a comparison.


def _from_demonstrators(rows: pd.DataFrame, demonstrators: Sequence[int] | Mapping[str, Sequence[int]],
                        what: str) -> tuple[pd.DataFrame, list[str]]:
    """The ``rows`` from ``demonstrators`` (one list for every task, or task -> list) and a note per task left empty.

    A task a mapping does not name keeps no rows. Nothing left at all is a
    :class:`DataError` naming the demonstrators asked for and those ``rows`` have.
    """
    def of(task: str) -> str:
        return join_sorted(rows.loc[rows["task"] == task, "demonstrator"].astype(int))

    if isinstance(demonstrators, Mapping):
        wanted = {task: list(seeds) for task, seeds in demonstrators.items()}
        asked = "; ".join(f"{task} {join_sorted(seeds)}" for task, seeds in wanted.items())
        present = "; ".join(f"{task} {of(task)}" for task in order_tasks(set(rows["task"])))
    else:
        wanted = dict.fromkeys(set(rows["task"]), list(demonstrators))
        asked, present = join_sorted(demonstrators), join_sorted(rows["demonstrator"].astype(int))
    keep = pd.Series(False, index=rows.index)
    for task, seeds in wanted.items():
        keep |= rows["task"].eq(task) & rows["demonstrator"].isin(seeds)
    kept = rows[keep]
    if kept.empty:
        raise DataError(f"no {what} come from demonstrators {asked}; the table has demonstrators {present}: "
                        "run those demonstrators first")
    emptied = order_tasks(set(rows["task"]) - set(kept["task"]))
    return kept, [f"left out (no rows from its demonstrators): {task} (demonstrators "
                  f"{join_sorted(wanted.get(task, []))} asked for, {of(task)} in the table)" for task in emptied]


def arm_name(method: str, variant: str) -> str:
    """How a method's rows of one variant are named beside other arms: ``method``, or ``method[variant]``."""
    return method if variant == "default" else f"{method}[{variant}]"


def comparison_rows(results_dir: Path, preset: str, a: str, b: str, metric: str, *,
                    tasks: Sequence[str] | None = None,
                    demonstrators: Sequence[int] | Mapping[str, Sequence[int]] | None = None,
                    variant_b: str = "default") -> tuple[pd.DataFrame, list[str], list[str]]:
    """The rows of ``metric`` for ``a`` and ``b`` on their common tasks (registry order), and the notes on what was left out.

    Values that are undefined (NaN, e.g. ``spearman_above_good`` with fewer
    than 3 trajectories above the good demo) and tasks where only one of the
    two methods has runs are left out and named in the notes; ``tasks`` and
    ``demonstrators`` (None: all; a sequence: the same for every task; a
    mapping task -> sequence: each task its own) restrict the rows, and a task
    with no rows from its demonstrators is named in the notes. No task in common,
    or a method or demonstrators without any rows, is a :class:`DataError` listing what exists. ``a``'s rows are
    its default variant's; ``b``'s those of ``variant_b``, named :func:`arm_name` (``b`` itself when default).
    """
    rows = load_metric(results_dir, preset, metric, methods=[a, b], variant=None)
    if tasks is not None:  # a task where one arm has no rows is skipped below and named, like any other
        rows = select(rows, what=f"{metric!r} rows of {a!r} or {b!r} in preset {preset!r}", tasks=tasks)
    arm = rows["method"].eq(b) & rows["variant"].eq(variant_b)
    rows = rows[rows["method"].eq(a) & rows["variant"].eq("default") | arm].copy()
    rows.loc[arm[arm].index, "method"] = b = arm_name(b, variant_b)
    notes = []
    if demonstrators is not None:
        rows, notes = _from_demonstrators(rows, demonstrators, f"{metric!r} rows of {a!r} or {b!r} in preset {preset!r}")
    # An undefined value (e.g. a correlation over < 3 trajectories) is no score: leave it out, say so.
    undefined = rows[~np.isfinite(rows["value"].to_numpy(np.float64))]
    rows = rows.drop(undefined.index)
    left_out = sorted({f"{t}/{m} seed {s}" for t, m, s in zip(undefined["task"], undefined["method"],
                                                             undefined["seed"].astype(int), strict=True)}, key=natural_key)
    notes += [f"left out as undefined (NaN): {', '.join(left_out)}"] if left_out else []
    per_method = {m: set(rows.loc[rows["method"] == m, "task"]) for m in (a, b)}
    common = order_tasks(per_method[a] & per_method[b])
    if not common:
        raise DataError(f"{a!r} and {b!r} have no task in common for {metric!r} in preset {preset!r}; "
                        f"available: {describe_available(rows)}" + "".join(f"; {n}" for n in notes))
    skipped = order_tasks((per_method[a] | per_method[b]) - set(common))
    notes += [f"skipped (only one method has runs): {', '.join(skipped)}"] if skipped else []
    chosen = rows[rows["task"].isin(common)]
    notes += mixed_hardware(chosen)
    order = {t: i for i, t in enumerate(common)}
    return chosen.iloc[np.argsort([order[t] for t in chosen["task"]], kind="stable")], common, notes


def models_text(*frames: pd.DataFrame) -> str:
    """How many evaluated policies (rows) a run's value averages in each of ``frames`` (one metric each): ``"1"`` or ``"1–5"``."""
    sizes = sorted({n for rows in frames for n in rows.groupby(["task", "method", *UNIT]).size()})
    return str(sizes[0]) if len(sizes) == 1 else f"{sizes[0]}–{sizes[-1]}"
