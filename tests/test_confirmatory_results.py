"""The confirmatory run's committed rows (``results/confirmatory/small``) keep to its pre-specified plan.

The plan (``analysis.toml`` there) was committed before any of these rows
existed. A task's run rows are committed once all its cells are complete, so
every task in the runs table has every planned cell; a task not yet run has
no run rows, and its demonstrators may still be being trained.
"""

from pathlib import Path

import pandas as pd
import pytest

from genil.pipeline import demonstrators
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


def test_every_task_run_has_one_default_run_per_planned_demonstrator_and_method(plan, runs):
    assert len(runs), "the confirmatory table has rows"
    assert (runs["seed"] == 0).all() and (runs["preset"] == PRESET).all()
    assert set(runs["variant"]) <= {"default", *CROSSOVER_VARIANTS}
    default = runs[runs["variant"] == "default"]
    for task in sorted(set(runs["task"])):
        for method in SIX_METHODS:
            cell = default[(default["task"] == task) & (default["method"] == method)]
            assert sorted(cell["demonstrator"].unique()) == list(plan.demonstrators_of(task)), (task, method)
            stages = {"policy"} if method in ("bc", "oracle") else {"extrapolation", "policy"}  # they learn no reward
            assert set(cell["stage"]) >= stages, (task, method, set(cell["stage"]))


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
