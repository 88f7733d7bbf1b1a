"""Figure 3: extrapolation scatter, true (x) vs predicted (y) return, both scaled into [1, 2].

One figure per task, one panel per reward method (BC learns no reward and
has no panel). Points are the demos and the unseen checkpoint rollouts of
every seed (each seed scaled on its own demos ∪ unseen, see
:func:`genil.core.metrics.normalise_returns`); the shaded band is the demo range
(true returns between the bad and the good demo; one band per distinct
demo pair); the legend gives the mean over seeds of the unseen-trajectory
Spearman, Kendall and length-controlled partial Spearman correlations, and
the beyond-demo metrics (:func:`genil.core.metrics.beyond_demo_metrics`): how
the trajectories above the good demo and below the bad demo are ranked.
The dashed line is y = x. Reward probes (:mod:`genil.rl.probes`, where the
points table has them) are drawn as black markers on the same scale, which
they may leave: a probe above the good demo's height is a rollout the learned
reward prefers to the good demo.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np
import pandas as pd
from matplotlib.axes import Axes
from matplotlib.lines import Line2D
from matplotlib.patches import Patch

from genil.infra.results import load_points, load_runs
from genil.views.reports import CORRELATIONS, fmt, mean_extrapolation, order_methods, order_tasks, select
from paper_figures import style

LEGEND_NAMES = {"spearman": "Spearman", "kendall": "Kendall", "partial_spearman_length": "partial (length)"}
BEYOND = (
    ("above good demo", "spearman_above_good", "frac_above_good_ranked_above", "n_above_good", "ranked above"),
    ("below bad demo", "spearman_below_bad", "frac_below_bad_ranked_below", "n_below_bad", "ranked below"),
)
"""Legend lines of the beyond-demo metrics: (label, Spearman, fraction, count, what the fraction counts)."""
METRICS = (*CORRELATIONS, *(m for _, *names, _ in BEYOND for m in names))


def demo_ranges(data: pd.DataFrame) -> list[tuple[float, float]]:
    """Distinct (low, high) scaled true returns spanned by each run's bad and good demo in ``data``."""
    spans = set()
    for _, run in data.groupby(["seed", "config_hash"]):
        x = run.loc[run["role"].isin(["bad", "good"]), "true_norm"].to_numpy(np.float64)
        if x.size == 2 and np.isfinite(x).all():
            spans.add((round(float(x.min()), 6), round(float(x.max()), 6)))
    return sorted(spans)


def legend_lines(means: pd.Series | None, n_seeds: int) -> list[str]:
    """The legend's text lines from one (task, method)'s metric means over seeds (None: no metrics)."""
    def value(name: str) -> float:
        return float(means[name]) if means is not None else np.nan

    lines = [f"on unseen, mean of {n_seeds} seed(s):", *(f"{LEGEND_NAMES[c]} {fmt(value(c))}" for c in CORRELATIONS)]
    for label, spearman, fraction, count, counted in BEYOND:
        lines += [f"{label} (n {fmt(value(count), 1)}):",
                  f"    Spearman {fmt(value(spearman))}, {counted} {fmt(value(fraction))}"]
    return lines


def panel(ax: Axes, data: pd.DataFrame, means: pd.Series | None, method: str) -> None:
    """One method's scatter, demo range and legend on ``ax``."""
    for low, high in demo_ranges(data):
        ax.axvspan(low, high, zorder=0, **style.DEMO_RANGE_STYLE)
    unseen, demos = data[data["role"] == "unseen"], data[data["role"].isin(["bad", "good"])]
    for subset, marker in ((unseen, style.UNSEEN_STYLE), (demos, style.DEMO_STYLE)):
        ax.scatter(subset["true_norm"], subset["predicted_norm"], s=28, alpha=0.8, edgecolor="white",
                   linewidth=0.5, **marker)
    probes = {role: s for role, s in style.PROBE_STYLES.items() if (data["role"] == role).any()}
    for role, marker in probes.items():
        probe = data[data["role"] == role]
        ax.scatter(probe["true_norm"], probe["predicted_norm"], s=40, linewidth=1.2, **marker)
    ax.plot([1, 2], [1, 2], "--", color="0.4", linewidth=1)
    handles = [Line2D([], [], linestyle="none", **s) for s in (style.DEMO_STYLE, style.UNSEEN_STYLE, *probes.values())]
    handles.append(Patch(**style.DEMO_RANGE_STYLE))
    handles += [Line2D([], [], linestyle="none", label=t) for t in legend_lines(means, data["seed"].nunique())]
    ax.legend(handles=handles, loc="upper center", bbox_to_anchor=(0.5, -0.2), fontsize=7, frameon=False)
    ax.set_title(style.method_label(method))
    ax.set_xlabel("true return (scaled)")


def draw(results_dir: Path, preset: str, out_dir: Path, *, tasks: Sequence[str] | None = None,
         methods: Sequence[str] | None = None) -> list[Path]:
    """Write ``figure3_<task>_<preset>.png`` and ``.pdf`` per task into ``out_dir``; returns the paths."""
    points = select(load_points(results_dir, preset), what=f"extrapolation points of preset {preset!r}",
                    tasks=tasks, methods=methods)
    means = mean_extrapolation(load_runs(results_dir, preset), METRICS)
    style.apply()
    paths: list[Path] = []
    for task in order_tasks(points["task"]):
        mine = points[points["task"] == task]
        panels = order_methods(mine["method"])
        fig, axes = plt.subplots(1, len(panels), figsize=(3.6 * len(panels), 3.8), sharex=True, sharey=True,
                                 squeeze=False)
        for ax, method in zip(axes[0], panels, strict=True):
            found = (task, method) in means.index
            panel(ax, mine[mine["method"] == method], means.loc[(task, method)] if found else None, method)
        axes[0][0].set_ylabel("predicted return (scaled)")
        seeds = ", ".join(str(s) for s in sorted(mine["seed"].unique()))
        fig.suptitle(f"Figure 3: {style.task_label(task)} extrapolation (preset {preset}, seeds {seeds})")
        paths += style.save(fig, Path(out_dir) / f"figure3_{task}_{preset}")
    return paths
