"""The committed Atari run (``results/atari/small/``): its demonstrators are the preset's, and each one that counts
by the demonstrator rule is archived beside its rows."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest
from test_committed_results import assert_view_regenerates

from genil.cli import main as genil_main
from genil.core.data import DemoSet
from genil.core.tasks import get_task
from genil.demos import demonstrator_table
from genil.demos.archive import restore_demos
from genil.demos.training import demos_key
from genil.infra.results import read_table, table_path
from genil.methods.registry import preset
from genil.views.analysis_plan import load_plan

RESULTS = Path(__file__).resolve().parent.parent / "results" / "atari"
PRESET = "small"


def test_the_atari_demonstrators_are_the_presets_and_those_that_count_are_archived(tmp_path):
    plan = load_plan(RESULTS / PRESET / "analysis.toml")
    table = demonstrator_table.load(RESULTS, PRESET)
    assert set(table["task"]) <= set(plan.tasks), "only the planned games are trained"
    # A restore checks every archived set (one file or joined from its parts) against its rows before it copies any.
    archived = {(p.parent.parent.name, p.parent.name): p for p, _ in restore_demos(tmp_path, RESULTS, PRESET)}
    summary = demonstrator_table.summary(table)
    for row in summary.to_dict("records"):
        task, demonstrator, key = row["task"], int(row["demonstrator"]), row["demos_key"]
        config = preset(PRESET, task)
        assert key == demos_key(get_task(task), config.demos, demonstrator), "trained at the preset's budget"
        assert 1 <= demonstrator <= 10, "the rule tries seeds 1-10 (0 is the game's pilot)"
        if not (row["ordered"] and row["room_ok"]):
            continue
        assert (task, key) in archived, f"{task} demonstrator {demonstrator} counts, so it is archived"
        rows = table[(table["task"] == task) & (table["demos_key"] == key)]
        now = demonstrator_table.demonstrator_rows(PRESET, DemoSet.load(archived[(task, key)]), config.demos,
                                                   demonstrator, key, "")
        merged = rows.merge(now, on=["role", "checkpoint", "episode"], suffixes=("", "_archived"))
        assert len(merged) == len(rows) == len(now) and (merged["true_return"] == merged["true_return_archived"]).all()


def test_each_games_method_rows_are_its_planned_grid_at_the_extrapolation_stage_with_probes():
    """Each planned game's method rows are GenIL, T-REX and D-REX on exactly its planned demonstrators × seeds 0-1
    (no other demonstrator learns a reward), extrapolation only (the policy stage needs a GPU here), each run with
    the plan's metrics and the reward probes."""
    plan = load_plan(RESULTS / PRESET / "analysis.toml")
    runs = read_table(table_path(RESULTS, PRESET))
    assert len(runs) and set(runs["stage"]) == {"extrapolation"}
    assert set(runs["task"]) == set(plan.tasks)
    for task, rows in runs.groupby("task"):
        planned = {(m, d, s) for m in ("genil", "trex", "drex") for d in plan.demonstrators_of(str(task)) for s in (0, 1)}
        cells = set(zip(rows["method"], rows["demonstrator"], rows["seed"], strict=True))
        assert cells == planned, task
        for cell, metrics in rows.groupby(["method", "demonstrator", "seed"])["metric"]:
            assert {*dict(plan.margins), "probe_noop_vs_good", "probe_random_vs_good"} <= set(metrics), (task, cell)


@pytest.fixture(scope="module")
def regenerated(tmp_path_factory) -> Path:
    """``compare --plan`` on a copy of the committed Atari tables; the copy's preset folder."""
    root = tmp_path_factory.mktemp("atari")
    work = root / "results" / "atari" / PRESET
    shutil.copytree(RESULTS / PRESET, work, ignore=shutil.ignore_patterns("demo_sets", "sweep*"))
    with pytest.MonkeyPatch.context() as patch:
        patch.chdir(root)
        assert genil_main(["compare", "--plan", "--preset", PRESET, "--results-dir", "results/atari", "--quiet"]) == 0
    return work


@pytest.mark.parametrize("view", ["analysis_atari.md", "analysis_atari.csv"])
def test_the_committed_atari_report_is_what_compare_plan_regenerates(view, regenerated):
    assert_view_regenerates(regenerated / view, RESULTS / PRESET / view)
