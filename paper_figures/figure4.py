"""Figure 4: GenIL policy performance against the GA's crossover step size.

Reads the ablation rows of variant ``genetic.crossover_step=K`` (written by
``python -m ablations.crossover_size``, whose :func:`~ablations.crossover_size.per_seed`
summarises them). Per task: the mean over runs (one per demonstrator and seed) of
each run's mean true return (over its PPO models), with a ± 1 sd band across
runs (the paper's "trials"); on the right axis the mean over runs of the
within-run sample std across PPO models (the paper's "five models of each
trial"); with one model per run it is undefined and the right axis is not drawn. The title names the
runs per step as demonstrators × seeds.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import matplotlib.pyplot as plt
import pandas as pd
import seaborn as sns
from matplotlib.ticker import FixedLocator, NullLocator

from ablations.crossover_size import METHOD, per_seed
from genil.infra.errors import DataError
from genil.views.reports import order_tasks
from paper_figures import style


def task_figure(mine: pd.DataFrame, task: str, preset: str) -> plt.Figure:
    """One task's figure from its :func:`per_seed` rows; the right (within-run std) axis only where defined."""
    fig, ax = plt.subplots(figsize=(5.2, 3.6))
    sns.lineplot(mine, x="step", y="mean_return", errorbar="sd", marker="o", color=style.RETURN_COLOR, ax=ax,
                 label="mean return (± sd across runs)", legend=False)
    ax.set_xscale("log")
    ax.xaxis.set_major_locator(FixedLocator(sorted(mine["step"].unique())))
    ax.xaxis.set_minor_locator(NullLocator())
    ax.xaxis.set_major_formatter("{x:.0f}")
    ax.set_xlabel("crossover step size (max block length)")
    ax.set_ylabel("true return", color=style.RETURN_COLOR)
    handles = ax.get_legend_handles_labels()[0]
    legend_ax = ax
    if mine["model_std"].notna().any():  # one PPO model per run has no within-run std: no empty axis
        right = ax.twinx()
        sns.lineplot(mine, x="step", y="model_std", errorbar=None, marker="s", color=style.SPREAD_COLOR, ax=right,
                     label="mean within-run std across models", legend=False)
        right.set_ylabel("std across PPO models", color=style.SPREAD_COLOR)
        right.grid(False)
        handles += right.get_legend_handles_labels()[0]
        legend_ax = right
    legend_ax.legend(handles=handles, loc="upper center", bbox_to_anchor=(0.5, -0.2), ncols=2, fontsize=7,
                     frameon=False)
    per_step = mine.groupby("step")
    demonstrators = "/".join(str(n) for n in sorted(per_step["demonstrator"].nunique().unique()))
    seeds = "/".join(str(n) for n in sorted(per_step["seed"].nunique().unique()))
    models = "/".join(str(n) for n in sorted(mine["n_models"].unique()))
    ax.set_title(f"Figure 4: {style.task_label(task)}, {style.method_label(METHOD)} (preset {preset})\n"
                 f"runs per step: {demonstrators} demonstrator(s) × {seeds} seed(s), {models} PPO model(s) each",
                 fontsize=9)
    return fig


def draw(results_dir: Path, preset: str, out_dir: Path, *, tasks: Sequence[str] | None = None,
         steps: Sequence[int] | None = None) -> list[Path]:
    """Write ``figure4_<task>_<preset>.png`` and ``.pdf`` per task into ``out_dir``; returns the paths."""
    data = per_seed(results_dir, preset, tasks=tasks, steps=steps)
    others = [c for c in data.columns if "." in c]  # fields some runs set beside the step (per_seed's columns)
    if others:
        alone = data[others].isna().all(axis=1)
        if not alone.any():
            raise DataError(f"every crossover-step run of preset {preset!r} also sets {', '.join(others)}; Figure 4 "
                            "draws the runs that set the step alone (python -m ablations.crossover_size without --set)")
        data = data[alone]
    style.apply()
    paths: list[Path] = []
    for task in order_tasks(data["task"]):
        fig = task_figure(data[data["task"] == task], task, preset)
        paths += style.save(fig, Path(out_dir) / f"figure4_{task}_{preset}")
    return paths
