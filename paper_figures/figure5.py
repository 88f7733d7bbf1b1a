"""Figure 5: over-optimisation curves of PPO on each learned reward, from the curve tables (``ppo_curves.parquet``, joined to runs through ``ppo_curve_runs.parquet``).

One figure per task, two panels over env steps, one line per method:

* left: the true return of PPO's training episodes;
* right: their learned return, normalised per run by its demos' learned
  returns, ``(L - L_bad) / (L_good - L_bad)`` (0 = the bad demo, 1 = the good
  demo, in the reward's own eyes; from the run's extrapolation points, so runs
  without an extrapolation stage are left out of this panel). The ``oracle``
  trains on the true reward and has no learned return.

Each run (a seed, with its demonstrator where the table has one) is first
averaged over its PPO models and over the episodes that ended in each PPO
update (an update where none ended keeps the run's last value), then the runs
of each demonstrator are averaged; lines are the mean over demonstrators with
a 95% Student-t interval over them (the demonstrator is the independent unit;
:func:`genil.estimators.nested.t_interval`). The right panel's
axis is linear on [-1, 1] and logarithmic beyond, so an untrained reward's
far-off values do not flatten the others. Reward hacking shows as learned
return up while true return goes down.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import matplotlib.pyplot as plt
import pandas as pd
import seaborn as sns
from matplotlib.ticker import FuncFormatter

from genil.estimators.nested import t_interval
from genil.infra.errors import DataError
from genil.infra.results import POINT_COLUMNS, POINTS_FILE, RUN_IDENTITY, read_table, table_path
from genil.rl.curves import CURVES_FILE
from genil.rl.curves import load_curves as stored_curves
from genil.views.reports import order_methods, order_tasks, select, unit_columns
from paper_figures import style


def demonstrator_interval(values: pd.Series) -> tuple[float, float]:
    """seaborn ``errorbar``: the 95% t-interval over one update's demonstrator means, shape ``(n,)``."""
    _, low, high = t_interval(values.to_numpy(dtype="float64"))
    return float(low), float(high)


def per_demonstrator(data: pd.DataFrame) -> pd.DataFrame:
    """:func:`per_update` rows averaged over each demonstrator's runs (one row per task, method, demonstrator, update)."""
    keys = ["task", "method", *[c for c in ("demonstrator",) if c in data.columns], "update", "env_step"]
    return data.groupby(keys, as_index=False)[["true_return", "learned_norm"]].mean()


def load_curves(results_dir: Path, preset: str, *, tasks: Sequence[str] | None = None,
                methods: Sequence[str] | None = None) -> pd.DataFrame:
    """The default-variant curve rows of a preset, filtered; DataError when there are none."""
    curves = stored_curves(results_dir, preset)
    if curves.empty:
        path = table_path(results_dir, preset, CURVES_FILE)
        raise DataError(f"no PPO curves for preset {preset!r} (expected {path}); run the policy stage first")
    curves = curves[curves["variant"] == "default"]
    return select(curves, what=f"PPO curves of preset {preset!r}", tasks=tasks, methods=methods)


def per_update(curves: pd.DataFrame, points: pd.DataFrame | None) -> pd.DataFrame:
    """One row per (task, method, unit, update): mean ``true_return`` and ``learned_norm`` over models and episodes,
    and ``env_step``, the last env step of that update over all units of the method (a common x per update).

    A unit none of whose episodes ended in an update carries its last value forward, so every update of a
    method's line averages the same units."""
    curves = curves.copy()
    run = list(RUN_IDENTITY) + [c for c in unit_columns(curves) if c not in RUN_IDENTITY]
    curves["learned_norm"] = float("nan")
    if points is not None and not points.empty:
        demos = points[points["role"].isin(["bad", "good"])].pivot_table(
            index=[c for c in run if c in points.columns], columns="role", values="predicted_return")
        demos = demos.reindex(columns=["bad", "good"]).reset_index()
        merged = curves.merge(demos, on=[c for c in run if c in demos.columns], how="left")
        span = (merged["good"] - merged["bad"]).where(merged["good"] != merged["bad"])
        curves["learned_norm"] = ((merged["learned_return"] - merged["bad"]) / span).to_numpy()
    unit = ["task", "method", *unit_columns(curves)]
    values = ["true_return", "learned_norm"]
    means = curves.groupby([*unit, "update"], as_index=False)[values].mean()
    # An update in which none of a unit's episodes ended (a long Hopper episode spans several) keeps the unit's last
    # value; otherwise the mean over units would jump with which units happen to be present.
    grid = means[["task", "method", "update"]].drop_duplicates().merge(means[unit].drop_duplicates(), on=["task", "method"])
    filled = grid.merge(means, on=[*unit, "update"], how="left").sort_values([*unit, "update"])
    filled[values] = filled.groupby(unit)[values].ffill()
    filled = filled.dropna(subset=["true_return"])  # before the unit's first episode ended
    last = curves.groupby(["task", "method", "update"], as_index=False)["env_step"].max()
    return filled.merge(last, on=["task", "method", "update"]).reset_index(drop=True)


def draw(results_dir: Path, preset: str, out_dir: Path, *, tasks: Sequence[str] | None = None,
         methods: Sequence[str] | None = None) -> list[Path]:
    """Write ``figure5_<task>_<preset>.png`` and ``.pdf`` per task into ``out_dir``; returns the paths."""
    curves = load_curves(results_dir, preset, tasks=tasks, methods=methods)
    points_path = table_path(results_dir, preset, POINTS_FILE)
    points = read_table(points_path, POINT_COLUMNS) if points_path.is_file() else None
    data = per_demonstrator(per_update(curves, points))
    style.apply()
    paths: list[Path] = []
    for task in order_tasks(data["task"]):
        mine = data[data["task"] == task]
        order = order_methods(mine["method"])
        palette = dict(zip(order, style.PALETTE, strict=False))
        fig, (left, right) = plt.subplots(1, 2, figsize=(10, 4.2), sharex=True)
        line = dict(x="env_step", hue="method", hue_order=order, palette=palette, errorbar=demonstrator_interval)
        sns.lineplot(mine, y="true_return", ax=left, **line)
        learned = mine.dropna(subset=["learned_norm"])
        if not learned.empty:
            sns.lineplot(learned, y="learned_norm", ax=right, legend=False, **line)
        for y in (0.0, 1.0):
            right.axhline(y, linestyle="--", color="0.5", linewidth=0.8)
        right.set_yscale("symlog", linthresh=1.0)
        right.yaxis.set_major_formatter(FuncFormatter(lambda value, _: f"{value:g}"))
        left.set_ylabel("true return of training episodes")
        right.set_ylabel("learned return\n(L − L_bad) / (L_good − L_bad)")
        for ax in (left, right):
            ax.set_xlabel("env steps")
        if left.get_legend() is not None:
            handles, labels = left.get_legend_handles_labels()
            left.legend(handles, [style.method_label(m) for m in labels], fontsize=7)
        units = mine[unit_columns(mine)].drop_duplicates()
        fig.suptitle(f"Figure 5: {style.task_label(task)} PPO training curves (preset {preset}; mean ± 95% t-interval "
                     f"over {len(units)} demonstrator(s))", fontsize=10)
        paths += style.save(fig, Path(out_dir) / f"figure5_{task}_{preset}")
    return paths
