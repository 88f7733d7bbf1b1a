"""A plan file is a typed schema: every malformed field is one ``error:`` line naming it, exit 2, nothing written."""

from __future__ import annotations

from pathlib import Path

import pytest
from test_paired import PLAN

from genil.cli import main
from genil.views.analysis_plan import load_plan

ROOT = Path(__file__).resolve().parent.parent
GOOD = PLAN.format(demonstrators="0-5", family="tasks")


def _edit(old: str, new: str) -> str:
    assert old in GOOD, old
    return GOOD.replace(old, new)


CASES = [
    # (what, plan text, the message it must give)
    ("a report named after a table", _edit('report = "analysis_test.md"', 'report = "runs.md"'), "report must be a file name analysis_"),
    ("a report named after the leaderboard", _edit('report = "analysis_test.md"', 'report = "LEADERBOARD.md"'), "report must be"),
    ("a report with no name", _edit('report = "analysis_test.md"', 'report = ".md"'), "report must be"),
    ("a NUL in the report name", _edit('report = "analysis_test.md"', 'report = "analysis_a\\u0000b.md"'), "report must be"),
    ("a newline in the report name", _edit('report = "analysis_test.md"', 'report = "analysis_a\\nb.md"'), "report must be"),
    ("a report outside the preset folder", _edit('report = "analysis_test.md"', 'report = "../analysis_x.md"'), "report must be"),
    ("margins that are a number", _edit("[margins]\nnormalized_score = 0.25\n", "").replace(
        'metrics = ["spearman", "normalized_score"]\n', 'metrics = ["spearman", "normalized_score"]\nmargins = 5\n', 1),
     "margins must be a [margins] table"),
    ("an infinite margin", _edit("normalized_score = 0.25", "normalized_score = inf"), "margins.normalized_score must be a number in (0, 1e+06]"),
    ("a margin of true", _edit("normalized_score = 0.25", "normalized_score = true"), "margins.normalized_score must be a number"),
    ("a margin of 1e308", _edit("normalized_score = 0.25", "normalized_score = 1e308"), "margins.normalized_score must be a number"),
    ("overlapping demonstrator ranges", _edit('demonstrators = "0-5"', 'demonstrators = "0-4, 2-3, 4"'), "names 2, 3, 4 more than once"),
    ("a task twice", _edit('tasks = ["halfcheetah", "hopper"]', 'tasks = ["hopper", "hopper"]'), "tasks names ['hopper'] more than once"),
    ("tasks as a string", _edit('tasks = ["halfcheetah", "hopper"]', 'tasks = "halfcheetah"'), "tasks must be a list of names"),
    ("no tasks", _edit('tasks = ["halfcheetah", "hopper"]', "tasks = []"), "tasks is empty"),
    ("an unknown task", _edit('tasks = ["halfcheetah", "hopper"]', 'tasks = ["walker"]'), "tasks: unknown ['walker']"),
    ("a metric twice", _edit('metrics = ["spearman", "normalized_score"]\n\n', 'metrics = ["spearman", "spearman"]\n\n'),
     "metrics names ['spearman'] more than once"),
    ("metrics as a string", _edit('metrics = ["spearman", "normalized_score"]\n\n', 'metrics = "spearman"\n\n'), "metrics must be a list of names"),
    ("a comparison twice", GOOD + '\n[[comparisons]]\nagainst = "trex"\nmetrics = ["spearman"]\n', "against ['trex'] more than once"),
    ("a comparison of a method with itself", _edit('against = "trex"', 'against = "genil"'), "against another method than 'genil'"),
    ("a comparison with an unknown method", _edit('against = "trex"', 'against = "gail"'), "against must be one of"),
    ("a name that is a table", _edit('name = "test"', "name = {a = 1}"), "name must be one line of text"),
    ("an unknown preset", _edit('preset = "small"', 'preset = "tiny"'), "preset must be one of"),
]


@pytest.mark.parametrize("text,message", [c[1:] for c in CASES], ids=[c[0] for c in CASES])
def test_a_malformed_plan_is_one_error_and_writes_nothing(text, message, tmp_path, capsys):
    plan = tmp_path / "plan.toml"
    plan.write_text(text)
    results = tmp_path / "results"
    (results / "small").mkdir(parents=True)
    (results / "small" / "runs.csv").write_text("a committed view\n")
    before = {p: p.read_bytes() for p in results.rglob("*") if p.is_file()}
    assert main(["compare", "--plan", str(plan), "--results-dir", str(results)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: analysis plan") and message in err and len(err.splitlines()) == 1, err
    assert {p: p.read_bytes() for p in results.rglob("*") if p.is_file()} == before


def test_a_plan_that_is_a_directory_or_not_utf8_is_one_error(tmp_path, capsys):
    (tmp_path / "plan.toml").write_bytes(GOOD.encode() + b"\n# \xff\n")
    for path, message in ((tmp_path, "is a directory; pass the plan file"), (tmp_path / "plan.toml", "is not UTF-8 text (byte 0xff")):
        assert main(["compare", "--plan", str(path), "--results-dir", str(tmp_path / "results")]) == 2
        err = capsys.readouterr().err.strip()
        assert message in err and len(err.splitlines()) == 1, err


def test_the_committed_plans_load():
    for path in ("results/small/analysis.toml", "results/confirmatory/small/analysis.toml",
                 "results/confirmatory2/small/analysis.toml"):
        assert load_plan(ROOT / path).report.startswith("analysis_")


def test_compare_plan_refuses_a_preset_other_than_the_plans(tmp_path, capsys):
    plan = tmp_path / "plan.toml"
    plan.write_text(GOOD)
    assert main(["compare", "--plan", str(plan), "--preset", "paper", "--results-dir", str(tmp_path / "results")]) == 2
    err = capsys.readouterr().err.strip()
    assert err == (f"error: the plan {plan} is for preset 'small', not --preset paper; a plan names its own preset: "
                   "drop --preset, or pass a plan of that preset")
