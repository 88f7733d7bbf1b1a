"""The second confirmatory run's committed state: its plan loads, its trained demonstrators pass the rule its
plan states, and every archived demo set is the one behind its demonstrator rows."""

from __future__ import annotations

from pathlib import Path

from genil.core.data import DemoSet
from genil.demos import demonstrator_table
from genil.demos.archive import restore_demos
from genil.estimators.stats import iqm
from genil.infra.results import read_table, table_path
from genil.methods.registry import preset
from genil.views.analysis_plan import load_plan

ROOT = Path(__file__).resolve().parent.parent
RESULTS, PRESET = ROOT / "results" / "confirmatory2", "small"


def test_recorded_demonstrators_are_planned_archived_and_pass_the_rule(tmp_path):
    plan = load_plan(RESULTS / PRESET / "analysis.toml")
    table = demonstrator_table.load(RESULTS, PRESET)
    assert set(table["task"]) <= set(plan.tasks) and len(table), "the run's demonstrators are recorded"
    # A restore checks every archived set (one file or joined from its parts) against its rows before it copies any.
    archived = {(p.parent.parent.name, p.parent.name): p for p, _ in restore_demos(tmp_path, RESULTS, PRESET)}
    for (task, demonstrator), rows in table.groupby(["task", "demonstrator"]):
        config = preset(PRESET, str(task)).demos
        (key,) = set(rows["demos_key"])
        assert (task, key) in archived, f"{task} demonstrator {demonstrator} is archived beside its rows"
        now = demonstrator_table.demonstrator_rows(PRESET, DemoSet.load(archived[(task, key)]), config, int(demonstrator),
                                              key, "")
        merged = rows.merge(now, on=["role", "checkpoint", "episode"], suffixes=("", "_archived"))
        assert len(merged) == len(rows) == len(now) and (merged["true_return"] == merged["true_return_archived"]).all()
        bad, good = (float(rows.loc[rows["role"] == role, "true_return"].iloc[0]) for role in ("bad", "good"))
        best = float(rows.loc[rows["role"] == "unseen", "true_return"].max())
        if int(demonstrator) in plan.demonstrators_of(str(task)):  # a planned demonstrator passes the rule
            assert bad < good and demonstrator_table.room_ratio(best, good) >= config.min_room_above_good, (task, demonstrator)
    assert len(archived) == table.groupby(["task", "demonstrator"]).ngroups


def test_hoppers_policy_stage_lets_the_true_reward_clear_the_calibration_bar():
    """The stage the plan chose for Hopper: the ``oracle`` (PPO on the true reward) scores an IQM demonstrator-
    normalised score of at least 1.5 over at least 5 PPO seeds, each seed a run on every planned demonstrator."""
    runs = read_table(table_path(RESULTS, PRESET))
    oracle = runs[(runs["task"] == "hopper") & (runs["method"] == "oracle") & (runs["variant"] == "default")
                  & (runs["metric"] == "normalized_score")]
    assert oracle["seed"].nunique() >= 5, "the calibration rows cover five PPO seeds"
    planned = set(load_plan(RESULTS / PRESET / "analysis.toml").demonstrators_of("hopper"))
    assert set(oracle["demonstrator"]) == planned
    assert iqm(oracle["value"].to_numpy(dtype=float)) >= 1.5
