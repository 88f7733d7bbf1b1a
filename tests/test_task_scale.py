"""``calibrated_score``: one scale per task from its calibration runs, an affine map of the return a plan compares."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest
from scipy import stats as sps

from genil.infra.errors import DataError
from genil.infra.results import RUN_COLUMNS, RUN_KEY, table_path, upsert
from genil.views.analysis_plan import load_plan
from genil.views.plan_report import write_plan_report
from genil.views.task_scale import task_scales

DEMONSTRATORS, CALIBRATION_SEEDS = 6, 5
PLAN = """name = "scaled"
preset = "small"
method = "genil"
tasks = ["halfcheetah", "hopper"]
demonstrators = "0-5"
test = "paired-t"
alpha = 0.05
family = "tasks"
min_demonstrators = 5
report = "analysis_scaled.md"
metrics = ["calibrated_score", "return_mean"]

[margins]
calibrated_score = 0.1

[[comparisons]]
against = "trex"
metrics = ["calibrated_score", "return_mean"]

[[comparisons]]
against = "good_demo"
metrics = ["calibrated_score"]
"""


def _results(tmp_path, oracle_shift: float = 0.0, without: str = ""):
    """genil and trex (seed 0) and the calibration rows (seeds 0-4, the same run on every demonstrator) on two tasks
    whose returns differ in scale; a demonstrators table with each good demo's return."""
    rng = np.random.default_rng(11)
    rows, demos = [], []
    for task, scale in (("halfcheetah", 1000.0), ("hopper", 100.0)):
        calibration = {("oracle", s): scale * (3 + rng.normal()) + oracle_shift for s in range(CALIBRATION_SEEDS)}
        calibration |= {("random_reward", s): scale * (-1 + 0.2 * rng.normal()) for s in range(CALIBRATION_SEEDS)}
        for d in range(DEMONSTRATORS):
            demos += [{"preset": "small", "task": task, "demonstrator": d, "demos_key": f"k{d}", "role": role,
                       "checkpoint": c, "episode": 0, "fraction": c / 240, "length": 1000, "true_return": value,
                       "min_room_above_good": 1.3, "code_version": "synthetic"}
                      for role, c, value in (("bad", 20, 0.0), ("good", 60, scale * (1 + 0.1 * d)))]
            cells = [("genil", 0, scale * (2 + rng.normal())), ("trex", 0, scale * (1 + rng.normal()))]
            for (method, seed, value) in cells + [(m, s, v) for (m, s), v in calibration.items() if m != without]:
                rows.append({"preset": "small", "task": task, "method": method, "variant": "default",
                             "demonstrator": d, "seed": seed, "trial": 0, "stage": "policy", "metric": "return_mean",
                             "value": value, "config_hash": f"{method}{seed}", "code_version": "synthetic"})
    results = tmp_path / "results"
    upsert(table_path(results, "small"), pd.DataFrame(rows, columns=list(RUN_COLUMNS)), RUN_KEY, RUN_COLUMNS)
    pd.DataFrame(demos).to_parquet(table_path(results, "small", "demonstrators.parquet"))
    (tmp_path / "plan.toml").write_text(PLAN)
    return results, pd.DataFrame(rows), pd.DataFrame(demos)


def test_the_calibrated_score_is_the_return_on_each_tasks_calibration_scale(tmp_path):
    results, rows, demos = _results(tmp_path)
    text = write_plan_report(load_plan(tmp_path / "plan.toml"), results)
    frame = pd.read_csv(results / "small" / "analysis_scaled.csv").set_index(["method_b", "metric", "task"])
    for task in ("halfcheetah", "hopper"):
        mine = rows[rows["task"] == task]
        oracle = mine.loc[mine["method"] == "oracle", "value"].mean()
        random = mine.loc[mine["method"] == "random_reward", "value"].mean()
        per = mine.pivot_table(index="demonstrator", columns="method", values="value")
        genil, trex = ((per[m] - random) / (oracle - random) for m in ("genil", "trex"))
        good = demos[(demos["task"] == task) & (demos["role"] == "good")].set_index("demonstrator")["true_return"]
        good = (good - random) / (oracle - random)
        scaled, raw = frame.loc[("trex", "calibrated_score", task)], frame.loc[("trex", "return_mean", task)]
        assert scaled["mean_diff"] == pytest.approx(float((genil - trex).mean()), rel=1e-9)
        assert scaled["p"] == pytest.approx(sps.ttest_rel(genil, trex).pvalue, rel=1e-9)
        assert scaled["p"] == pytest.approx(raw["p"], rel=1e-9)  # an affine map per task: the same test
        one_sample = frame.loc[("good_demo", "calibrated_score", task)]
        assert one_sample["mean_diff"] == pytest.approx(float((genil - good).mean()), rel=1e-9)
        assert f"{task}: R_oracle {oracle:.1f} (mean of {DEMONSTRATORS * CALIBRATION_SEEDS} runs)" in text


def test_a_scale_needs_both_calibration_methods_and_an_oracle_above_random(tmp_path):
    results, _, _ = _results(tmp_path, without="random_reward")
    with pytest.raises(DataError, match="needs calibration runs of random_reward on its planned demonstrators"):
        task_scales(results, "small", {"hopper": range(DEMONSTRATORS)})
    low, _, _ = _results(tmp_path / "low", oracle_shift=-1e6)
    with pytest.raises(DataError, match="is not above the random reward's"):
        task_scales(low, "small", {"hopper": range(DEMONSTRATORS)})


def test_an_interim_task_without_its_calibration_rows_is_left_out_of_the_plan_not_an_error(tmp_path):
    """Hopper has GenIL on one demonstrator and nothing else yet: the plan reports HalfCheetah and names Hopper."""
    results, rows, _ = _results(tmp_path)
    interim = rows[(rows["task"] == "halfcheetah") | ((rows["method"] == "genil") & (rows["demonstrator"] == 0))]
    path = table_path(results, "small")
    path.unlink()
    path.with_suffix(".csv").unlink()
    upsert(path, interim.reset_index(drop=True), RUN_KEY, RUN_COLUMNS)
    text = write_plan_report(load_plan(tmp_path / "plan.toml"), results)
    frame = pd.read_csv(results / "small" / "analysis_scaled.csv")
    assert set(frame["task"]) == {"halfcheetah"} and "calibrated_score" in set(frame["metric"])
    assert "good_demo / calibrated_score: hopper left out until its cells are complete: 1 of its 6" in text
    assert "trex / calibrated_score: hopper left out until its cells are complete" in text
