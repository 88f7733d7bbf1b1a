"""Demonstrator curves: true return per checkpoint, one line per demonstrator, its two demos marked.

Drawn from ``results/<preset>/demonstrators.parquet`` (written by
``python -m genil demos``): per task, the mean true return over each
checkpoint's recorded episodes against the fraction of training, with the bad
demo (circle) and the good demo (star) of each demonstrator, and in the
legend its room above the good demo (best unseen / good).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import matplotlib.pyplot as plt

from genil.demos import demonstrator_table
from genil.infra.errors import DataError
from genil.views.reports import order_tasks
from paper_figures import style


def draw(results_dir: Path, preset: str, out_dir: Path, *, tasks: Sequence[str] | None = None) -> list[Path]:
    """Write ``demonstrators_<task>.png`` and ``.pdf`` per task into ``out_dir``; returns the paths."""
    table = demonstrator_table.load(results_dir, preset)
    if tasks:
        table = table[table["task"].isin(tasks)]
    if table.empty:
        raise DataError(f"no demonstrator rows for preset {preset!r} under {results_dir}; "
                        f"run `python -m genil demos --task T --preset {preset}` first")
    rooms = demonstrator_table.summary(table).set_index(["task", "demos_key", "demonstrator"])["room_above_good"]
    style.apply()
    paths: list[Path] = []
    for task in order_tasks(table["task"]):
        mine = table[table["task"] == task]
        fig, ax = plt.subplots(figsize=(6.4, 4.0))
        for i, ((demonstrator, key), rows) in enumerate(mine.groupby(["demonstrator", "demos_key"], sort=True)):
            color = style.PALETTE[i % len(style.PALETTE)]
            curve = rows.groupby("fraction")["true_return"].mean()
            room = rooms.loc[(task, key, demonstrator)]
            ax.plot(curve.index, curve.to_numpy(), color=color, linewidth=1.3,
                    label=f"demonstrator {demonstrator} (best unseen / good {room:.2f})")
            for role, marker in (("bad", "o"), ("good", "*")):
                demo = rows[rows["role"] == role]
                ax.scatter(demo["fraction"], demo["true_return"], color=color, marker=marker, s=90, zorder=3,
                           edgecolor="black", linewidth=0.6)
        ax.scatter([], [], marker="o", color="0.6", edgecolor="black", label="bad demo")
        ax.scatter([], [], marker="*", s=90, color="0.6", edgecolor="black", label="good demo")
        ax.set_xlabel("fraction of demonstrator training")
        ax.set_ylabel("true return")
        ax.legend(fontsize=7, loc="best")
        ax.set_title(f"Demonstrators: {style.task_label(task)} (preset {preset})")
        paths += style.save(fig, Path(out_dir) / f"demonstrators_{task}")
    return paths
