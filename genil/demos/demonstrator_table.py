"""The demonstrator report: each demonstrator's learning curve, its demo roles and the room above the good demo.

``results/<preset>/demonstrators.parquet`` has one row per recorded
trajectory of each demonstrator: (preset, task, demonstrator, demos_key,
role, checkpoint, episode) with ``fraction`` (checkpoint / training updates),
``length`` (steps), ``true_return`` and ``code_version``. The learning curve
is the true return per checkpoint; ``room_above_good`` = best unseen true
return / good demo's true return (NaN when the good demo's return is not
positive). ``results/<preset>/demonstrators.md`` is its view, regenerated
whole; the figure is ``python -m paper_figures demonstrators``.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import pandas as pd

from genil.core.data import DemoSet
from genil.infra.results import DEMONSTRATORS_FILE, read_table, table_path, upsert
from genil.infra.store import DEFAULT_RESULTS, write_text

if TYPE_CHECKING:  # the config module pulls in torch; the views that read this table must not
    from genil.configuration.config import DemoConfig

DEMONSTRATOR_COLUMNS = (
    "preset", "task", "demonstrator", "demos_key", "role", "checkpoint", "episode", "fraction", "length",
    "true_return", "min_room_above_good", "code_version",
)
DEMONSTRATOR_KEY = ("preset", "task", "demonstrator", "demos_key", "role", "checkpoint", "episode")


def room_ratio(best_unseen: float, good: float) -> float:
    """Best unseen true return / good demo's true return; NaN when the good demo's return is not positive."""
    return best_unseen / good if good > 0 else float("nan")


TRAJECTORY = ["role", "checkpoint", "episode"]
"""What names one trajectory of a demonstrator's rows."""


def _trajectories(demo_set: DemoSet) -> list[dict]:
    roles = [("bad", demo_set.bad), ("good", demo_set.good)] + [("unseen", i) for i in demo_set.unseen]
    return [{"role": role, "checkpoint": demo_set.trajectories[i].checkpoint, "episode": demo_set.trajectories[i].episode,
             "length": len(demo_set.trajectories[i]), "true_return": demo_set.trajectories[i].episode_return}
            for role, i in roles]


def demonstrator_rows(preset: str, demo_set: DemoSet, config: DemoConfig, demonstrator: int, key: str,
                      version: str) -> pd.DataFrame:
    """One row per trajectory of ``demo_set`` (its demos and unseen set), in the tidy schema above."""
    base = {"preset": preset, "task": demo_set.task, "demonstrator": demonstrator, "demos_key": key,
            "min_room_above_good": config.min_room_above_good, "code_version": version}
    rows = [{**base, **t, "fraction": t["checkpoint"] / config.updates} for t in _trajectories(demo_set)]
    return pd.DataFrame(rows, columns=list(DEMONSTRATOR_COLUMNS))


def rows_of(table: pd.DataFrame, task: str, key: str) -> pd.DataFrame:
    """The rows of ``table`` (a demonstrators table) recorded for ``task``'s demo set ``key``."""
    return table[(table["task"] == task) & (table["demos_key"] == key)]


def matches_rows(recorded: pd.DataFrame, demo_set: DemoSet) -> bool:
    """Whether ``demo_set`` holds exactly the trajectories of one demonstrator's ``recorded`` rows: the same
    (role, checkpoint, episode), each of the recorded length and true return (to 1e-9)."""
    now = pd.DataFrame(_trajectories(demo_set))
    both = recorded.merge(now, on=TRAJECTORY, how="outer", suffixes=("_recorded", "_now"))
    return (len(both) == len(now) == len(recorded) and (both["length_recorded"] == both["length_now"]).all()
            and np.allclose(both["true_return_recorded"], both["true_return_now"], rtol=1e-9, atol=1e-9))


def record(results_dir: Path, preset: str, rows: pd.DataFrame) -> pd.DataFrame:
    """Upsert demonstrator rows into ``results/<preset>/demonstrators.parquet``; returns the table."""
    return upsert(table_path(results_dir, preset, DEMONSTRATORS_FILE), rows, DEMONSTRATOR_KEY, DEMONSTRATOR_COLUMNS)


def load(results_dir: Path, preset: str) -> pd.DataFrame:
    return read_table(table_path(results_dir, preset, DEMONSTRATORS_FILE), DEMONSTRATOR_COLUMNS)


def summary(table: pd.DataFrame) -> pd.DataFrame:
    """One row per (task, demos_key, demonstrator): demo returns, best unseen, ``room_above_good``, ``room_ok``."""
    out = []
    for (task, key, demonstrator), rows in table.groupby(["task", "demos_key", "demonstrator"], sort=True):
        bad = rows[rows["role"] == "bad"].iloc[0]
        good = rows[rows["role"] == "good"].iloc[0]
        unseen = rows[rows["role"] == "unseen"]
        best = unseen.loc[unseen["true_return"].idxmax()]
        room = room_ratio(best["true_return"], good["true_return"])
        out.append({
            "task": task, "demos_key": key, "demonstrator": int(demonstrator),
            "bad_checkpoint": int(bad["checkpoint"]), "bad_return": bad["true_return"],
            "good_checkpoint": int(good["checkpoint"]), "good_return": good["true_return"],
            "best_unseen_checkpoint": int(best["checkpoint"]), "best_unseen_return": best["true_return"],
            "n_unseen": len(unseen), "n_above_good": int((unseen["true_return"] > good["true_return"]).sum()),
            "room_above_good": room, "min_room_above_good": float(good["min_room_above_good"]),
            "ordered": bool(bad["true_return"] < good["true_return"]),
            "room_ok": bool(room >= good["min_room_above_good"]),
        })
    return pd.DataFrame(out).sort_values(["task", "demonstrator", "demos_key"], kind="stable").reset_index(drop=True)


def write_report(results_dir: Path, preset: str) -> str:
    """Regenerate ``results/<preset>/demonstrators.md`` from the table; returns its text."""
    table = summary(load(results_dir, preset))
    elsewhere = "" if Path(results_dir) == DEFAULT_RESULTS else f" --results-dir {results_dir}"
    lines = [
        f"# Demonstrators (preset {preset})",
        "",
        f"Generated by `python -m genil demos --preset {preset}{elsewhere} --task ...` from "
        f"`{Path(results_dir) / preset / DEMONSTRATORS_FILE}`; do not edit by hand. True returns, one episode per demo; "
        "**room** = best unseen / good demo (NaN when the good demo's return is not positive), "
        "checked against the preset's minimum.",
        "",
        "| task | demonstrator | bad (checkpoint: return) | good (checkpoint: return) | best unseen (checkpoint: return) "
        "| unseen above good | room | minimum | verdict |",
        "| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | --- |",
    ]
    for r in table.itertuples():
        verdict = "ok" if r.ordered and r.room_ok else ("bad ≥ good" if not r.ordered else "too little room")
        lines.append(f"| {r.task} | {r.demonstrator} | {r.bad_checkpoint}: {r.bad_return:.1f} | "
                     f"{r.good_checkpoint}: {r.good_return:.1f} | {r.best_unseen_checkpoint}: {r.best_unseen_return:.1f} "
                     f"| {r.n_above_good} of {r.n_unseen} | {r.room_above_good:.2f} | {r.min_room_above_good:.2f} "
                     f"| {verdict} |")
    text = "\n".join(lines) + "\n"
    write_text(table_path(results_dir, preset, "demonstrators.md"), text)
    return text
