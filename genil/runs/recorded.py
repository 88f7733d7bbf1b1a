"""``grid --skip-recorded``: leave out the cells whose rows are already in the results tables.

A grid resumes from its run directories in the cache; when the cache is gone (a new machine, a lost
disk) the committed rows are what is left. A cell counts as recorded when the runs table holds its
whole policy record under its config hash (with ``--stage extrapolation``: its extrapolation record):
each of its PPO models' (BC: its policy's) :data:`POLICY_METRICS`, or the :data:`EXTRAPOLATION_METRICS`.
A run writes all its rows in one step, so a cell with fewer rows was cut from the table by hand and
runs again; a cell run with ``--stage all`` writes its extrapolation rows in that same step (a cell
whose policy rows came from a ``--stage policy`` run alone counts as recorded too).

Rows made in another session are only comparable with new ones when both came from the same demo
sets. So the demo set behind every cell is checked first against the demonstrator rows of the
results directory (what ``python -m genil demos`` recorded there): a demonstrator retrained on
another CPU has other trajectory returns, and the grid stops, naming ``demos restore``.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import pandas as pd

from genil.demos import demonstrator_table
from genil.demos.training import demos_key
from genil.infra.errors import DataError
from genil.infra.results import DEMONSTRATORS_FILE, RUN_COLUMNS, RUN_IDENTITY, read_table, table_path
from genil.runs.rows import run_identity
from genil.runs.run_spec import RunContext

POLICY_METRICS = ("return_mean", "return_std", "normalized_score", "episode_length_mean")
EXTRAPOLATION_METRICS = ("spearman", "kendall", "pearson", "partial_spearman_length")
"""Rows every run of a stage writes (a policy stage: per PPO model); a cell missing one of them is not recorded."""


def _expected(stage: str, models: int) -> set[tuple[int, str]]:
    """The (trial, metric) rows a complete record of a cell's ``stage`` holds; ``models``: its PPO models (BC: 1)."""
    if stage == "extrapolation":
        return {(0, metric) for metric in EXTRAPOLATION_METRICS}
    return {(trial, metric) for trial in range(models) for metric in POLICY_METRICS}


def recorded_runs(runs: Sequence[RunContext], stages: Sequence[str], results_dir: Path) -> list[bool]:
    """Per cell of ``runs`` (resolved): whether its whole record for its stage (``stages``, one per cell) is in
    ``results_dir``'s tables (see the module docstring). A cell's models are ``policy.n_models``, or as many as its
    method's other cells of that stage on that task have when fewer (BC evaluates its one policy)."""
    if not runs:
        return []
    table = read_table(table_path(results_dir, runs[0].spec.preset), RUN_COLUMNS)
    held: dict[tuple, set[tuple[int, str]]] = {}
    for row in table.itertuples(index=False):
        held.setdefault((row.stage, *(getattr(row, c) for c in RUN_IDENTITY)), set()).add((int(row.trial), row.metric))
    most = table.groupby(["stage", "task", "method"])["trial"].max().to_dict() if len(table) else {}
    complete = []
    for run, stage in zip(runs, stages, strict=True):
        wanted = "extrapolation" if stage == "extrapolation" else "policy"
        identity = run_identity(run.spec, run.key)
        models = min(run.config.policy.n_models, int(most.get((wanted, run.spec.task, run.spec.method), 0)) + 1)
        complete.append(_expected(wanted, models) <= held.get((wanted, *(identity[c] for c in RUN_IDENTITY)), set()))
    return complete


def check_demo_sets_match(runs: Sequence[RunContext], demo_sets: Sequence, results_dir: Path) -> None:
    """Raise :class:`DataError` unless each run's demo set (same order) has the trajectory returns that
    ``results_dir``'s demonstrator rows recorded for its demos key."""
    checked: set[tuple[str, str]] = set()
    tables: dict[str, pd.DataFrame] = {}  # per preset, read once
    for run, demo_set in zip(runs, demo_sets, strict=True):
        key = demos_key(run.task, run.config.demos, run.spec.demonstrator)
        if (run.spec.task, key) in checked:
            continue
        checked.add((run.spec.task, key))
        if run.spec.preset not in tables:
            tables[run.spec.preset] = demonstrator_table.load(results_dir, run.spec.preset)
        table = tables[run.spec.preset]
        recorded = demonstrator_table.rows_of(table, run.spec.task, key)
        where = table_path(results_dir, run.spec.preset, DEMONSTRATORS_FILE)
        if recorded.empty:
            raise DataError(
                f"--skip-recorded: {where} has no rows for {run.spec.task} demonstrator {run.spec.demonstrator} "
                f"(demos key {key}) to check its demo set against; record them with `python -m genil demos --task "
                f"{run.spec.task} --demo-seeds {run.spec.demonstrator} --preset {run.spec.preset} --results-dir {results_dir}`")
        if not demonstrator_table.matches_rows(recorded, demo_set):
            raise DataError(
                f"--skip-recorded: the cached demo set of {run.spec.task} demonstrator {run.spec.demonstrator} is not the "
                f"one recorded in {where} (a demonstrator trained again, perhaps on another CPU, is another "
                "demonstrator); put the recorded one back with `python -m genil demos restore --preset "
                f"{run.spec.preset} --results-dir {results_dir}` (after moving the cache entry aside), or rerun "
                "every cell without --skip-recorded")
