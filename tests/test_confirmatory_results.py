"""The confirmatory run's committed rows (``results/confirmatory/small``) keep to its pre-specified plan.

The plan (``analysis.toml`` there) was committed before any of these rows
existed. A task's rows may be committed while its grid is in progress (the
plan's report leaves such a task out until its cells are complete): then every
recorded cell is a planned one with all its stages, and the task's demo sets
are archived beside the rows (``demo_sets/``), so the grid resumes on any
machine with ``demos restore`` and ``grid --skip-recorded``. A task not yet run
has no run rows, and its demonstrators may still be being trained.
"""

from pathlib import Path

import pandas as pd
import pytest

from genil.core.data import DemoSet
from genil.pipeline import demonstrators
from genil.pipeline.demo_archive import archive_dir
from genil.views.analysis_plan import load_plan

ROOT = Path(__file__).resolve().parent.parent
RESULTS = ROOT / "results" / "confirmatory"
PRESET = "small"
SIX_METHODS = ("genil", "trex", "drex", "bc", "oracle", "random_reward")
PILOT_DEMONSTRATORS = range(5)
CROSSOVER_VARIANTS = tuple(f"genetic.crossover_step={k}" for k in (1, 3, 9, 27))


@pytest.fixture(scope="module")
def plan():
    return load_plan(RESULTS / PRESET / "analysis.toml")


@pytest.fixture(scope="module")
def runs():
    return pd.read_parquet(RESULTS / PRESET / "runs.parquet")


def test_the_plan_has_twenty_new_demonstrators_per_task(plan):
    for task in plan.tasks:
        seeds = plan.demonstrators_of(task)
        assert len(seeds) == 20 and not set(seeds) & set(PILOT_DEMONSTRATORS), (task, seeds)


def test_planned_demonstrators_are_the_first_twenty_that_pass_their_checks(plan, runs):
    """A failed demonstrator is reported in the table and replaced by the next seed, never silently dropped."""
    table = demonstrators.summary(demonstrators.load(RESULTS, PRESET))
    checked = set(table["task"])
    assert set(runs["task"]) <= checked, "a task has run rows before its demonstrators were checked"
    for task in checked:
        mine = table[table["task"] == task]
        passing = sorted(mine.loc[mine["ordered"] & mine["room_ok"], "demonstrator"].astype(int))
        failed = sorted(mine.loc[~(mine["ordered"] & mine["room_ok"]), "demonstrator"].astype(int))
        seeds = plan.demonstrators_of(task)
        tried = sorted(mine["demonstrator"].astype(int))
        assert tried == list(range(5, max(tried) + 1)), f"{task}: every seed tried from 5 on is reported"
        if task in set(runs["task"]):
            assert tuple(passing[:20]) == seeds, (task, passing, seeds)
        else:  # still being trained: the passing ones so far begin the plan's list
            assert tuple(passing[:20]) == seeds[:len(passing[:20])], (task, passing, seeds)
        assert all(f < max(seeds) for f in failed), f"{task}: a failed demonstrator is replaced by a later seed"


def _cells(plan, runs):
    """Per task with rows: {(method, demonstrator): stages} of its default runs."""
    default = runs[runs["variant"] == "default"]
    return {task: {(m, int(d)): set(rows["stage"]) for (m, d), rows in mine.groupby(["method", "demonstrator"])}
            for task, mine in default.groupby("task")}


def _complete(plan, task, cells) -> bool:
    return set(cells) == {(m, d) for m in SIX_METHODS for d in plan.demonstrators_of(task)}


def test_every_recorded_cell_is_planned_and_has_its_stages_and_one_task_at_most_is_in_progress(plan, runs):
    assert len(runs), "the confirmatory table has rows"
    assert (runs["seed"] == 0).all() and (runs["preset"] == PRESET).all()
    assert set(runs["variant"]) <= {"default", *CROSSOVER_VARIANTS}
    in_progress = []
    for task, cells in _cells(plan, runs).items():
        for (method, demonstrator), stages in cells.items():
            assert method in SIX_METHODS and demonstrator in plan.demonstrators_of(task), (task, method, demonstrator)
            needed = {"policy"} if method in ("bc", "oracle") else {"extrapolation", "policy"}  # they learn no reward
            assert stages >= needed, (task, method, demonstrator, stages)
        if not _complete(plan, task, cells):
            in_progress.append(task)
    assert len(in_progress) <= 1, f"finish one task's grid before the next: {in_progress}"


def test_a_task_in_progress_has_its_demo_sets_archived_as_recorded(plan, runs):
    """So the grid resumes elsewhere from the very demo sets behind its rows (a retrained demonstrator differs)."""
    table = demonstrators.load(RESULTS, PRESET)
    in_progress = [t for t, cells in _cells(plan, runs).items() if not _complete(plan, t, cells)]
    if not in_progress:
        pytest.skip("every task with rows is complete")
    for task in in_progress:
        for demonstrator in plan.demonstrators_of(task):
            recorded = table[(table["task"] == task) & (table["demonstrator"] == demonstrator)]
            (key,) = set(recorded["demos_key"])
            demo_set = DemoSet.load(archive_dir(RESULTS, PRESET) / task / f"{key}.npz")
            now = demonstrators.demonstrator_rows(PRESET, demo_set, plan_config(task).demos, demonstrator, key, "")
            merged = recorded.merge(now, on=["role", "checkpoint", "episode"], suffixes=("", "_archived"))
            assert len(merged) == len(recorded) == len(now), (task, demonstrator)
            assert (merged["true_return"] == merged["true_return_archived"]).all(), (task, demonstrator)


def plan_config(task: str):
    from genil.configuration.config import preset

    return preset(PRESET, task)


def test_the_crossover_ablation_has_every_step_on_every_planned_halfcheetah_demonstrator(plan, runs):
    ablation = runs[runs["variant"].isin(CROSSOVER_VARIANTS)]
    if ablation.empty:
        pytest.skip("the crossover ablation on the confirmatory demonstrators has not run yet")
    assert set(ablation["task"]) == {"halfcheetah"} and set(ablation["method"]) == {"genil"}
    for variant in CROSSOVER_VARIANTS:
        steps = ablation[ablation["variant"] == variant]
        assert sorted(steps["demonstrator"].unique()) == list(plan.demonstrators_of("halfcheetah")), variant


def test_every_ppo_model_of_the_confirmatory_run_has_its_training_curve(runs):
    curves = pd.read_parquet(RESULTS / PRESET / "ppo_curves.parquet")
    ppo = runs[(runs["stage"] == "policy") & (runs["metric"] == "return_mean") & (runs["method"] != "bc")]
    models = set(zip(ppo["task"], ppo["method"], ppo["demonstrator"], ppo["seed"], ppo["trial"], strict=True))
    curved = set(zip(curves["task"], curves["method"], curves["demonstrator"], curves["seed"], curves["model"],
                     strict=True))
    assert models and models <= curved, sorted(models - curved)[:5]
