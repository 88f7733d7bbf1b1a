"""The confirmatory run's committed rows (``results/confirmatory/small``) keep to its pre-specified plan.

The plan (``analysis.toml`` there) was committed before any of these rows
existed. Every planned cell has its rows; the archived demo sets
(``demo_sets/``) are the ones behind them; and every committed view of these
rows (the plan's report, the leaderboard, Table 1) is what its documented
command regenerates, byte for byte, and the manual's Results page (``docs/results.md``) quotes them.
"""

import re
import shutil
from pathlib import Path

import pandas as pd
import pytest
from test_committed_results import RESULTS_PAGE, assert_page_quotes_table1, assert_view_regenerates, results_section

from genil.cli import main as genil_main
from genil.core.data import DemoSet
from genil.demos import demonstrator_table
from genil.demos.archive import restore_demos
from genil.rl.curves import load_curves
from genil.views.analysis_plan import load_plan
from paper_figures.__main__ import main as figures_main

ROOT = Path(__file__).resolve().parent.parent
RESULTS = ROOT / "results" / "confirmatory"
PRESET = "small"
SIX_METHODS = ("genil", "trex", "drex", "bc", "oracle", "random_reward")
PILOT_DEMONSTRATORS = range(5)
PROBES = ("probe_zero_vs_good", "probe_random_vs_good", "probe_alternating_vs_good")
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


def test_planned_demonstrators_are_the_first_twenty_that_pass_their_checks(plan):
    """A failed demonstrator is reported in the table and replaced by the next seed, never silently dropped."""
    table = demonstrator_table.summary(demonstrator_table.load(RESULTS, PRESET))
    assert set(table["task"]) == set(plan.tasks)
    for task in plan.tasks:
        mine = table[table["task"] == task]
        passing = sorted(mine.loc[mine["ordered"] & mine["room_ok"], "demonstrator"].astype(int))
        failed = sorted(mine.loc[~(mine["ordered"] & mine["room_ok"]), "demonstrator"].astype(int))
        seeds = plan.demonstrators_of(task)
        tried = sorted(mine["demonstrator"].astype(int))
        assert tried == list(range(5, max(tried) + 1)), f"{task}: every seed tried from 5 on is reported"
        assert tuple(passing[:20]) == seeds, (task, passing, seeds)
        assert all(f < max(seeds) for f in failed), f"{task}: a failed demonstrator is replaced by a later seed"


def _cells(runs):
    """Per task with rows: {(method, demonstrator): stages} of its default runs."""
    default = runs[runs["variant"] == "default"]
    return {task: {(m, int(d)): set(rows["stage"]) for (m, d), rows in mine.groupby(["method", "demonstrator"])}
            for task, mine in default.groupby("task")}


def test_every_planned_cell_has_its_rows_and_stages_and_no_other_cell_has_any(plan, runs):
    assert (runs["seed"] == 0).all() and (runs["preset"] == PRESET).all()
    assert set(runs["variant"]) <= {"default", *CROSSOVER_VARIANTS}
    cells = _cells(runs)
    assert set(cells) == set(plan.tasks)
    for task, mine in cells.items():
        assert set(mine) == {(m, d) for m in SIX_METHODS for d in plan.demonstrators_of(task)}, task
        for (method, demonstrator), stages in mine.items():
            needed = {"policy"} if method in ("bc", "oracle") else {"extrapolation", "policy"}  # they learn no reward
            assert stages >= needed, (task, method, demonstrator, stages)
    reward_rows = runs[(runs["variant"] == "default") & (runs["stage"] == "extrapolation")]
    for (task, method, demonstrator), rows in reward_rows.groupby(["task", "method", "demonstrator"]):
        assert set(PROBES) <= set(rows["metric"]), (task, method, demonstrator)


def test_archived_demo_sets_are_the_recorded_demonstrators(plan, tmp_path):
    """The archived demo sets (``demos restore`` puts them back in a cache) are the very ones behind the rows."""
    table = demonstrator_table.load(RESULTS, PRESET)
    archived = [path for path, _ in restore_demos(tmp_path, RESULTS, PRESET)]  # each set checked against its rows
    assert archived, "the Hopper demo sets are archived beside the rows"
    for path in archived:
        task, key = path.parent.parent.name, path.parent.name
        recorded = table[(table["task"] == task) & (table["demos_key"] == key)]
        (demonstrator,) = set(recorded["demonstrator"].astype(int))
        assert demonstrator in plan.demonstrators_of(task), (task, demonstrator)
        now = demonstrator_table.demonstrator_rows(PRESET, DemoSet.load(path), plan_config(task).demos, demonstrator, key, "")
        merged = recorded.merge(now, on=["role", "checkpoint", "episode"], suffixes=("", "_archived"))
        assert len(merged) == len(recorded) == len(now), (task, demonstrator)
        assert (merged["true_return"] == merged["true_return_archived"]).all(), (task, demonstrator)


def plan_config(task: str):
    from genil.methods.registry import preset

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
    curves = load_curves(RESULTS, PRESET)
    ppo = runs[(runs["stage"] == "policy") & (runs["metric"] == "return_mean") & (runs["method"] != "bc")]
    models = set(zip(ppo["task"], ppo["method"], ppo["demonstrator"], ppo["seed"], ppo["trial"], strict=True))
    curved = set(zip(curves["task"], curves["method"], curves["demonstrator"], curves["seed"], curves["model"],
                     strict=True))
    assert models and models <= curved, sorted(models - curved)[:5]


VIEWS = [("results/confirmatory/small/LEADERBOARD.md",) * 2,
         ("results/confirmatory/small/analysis_confirmatory.md",) * 2,
         ("results/confirmatory/small/analysis_confirmatory.csv",) * 2,
         ("paper_figures/confirmatory/small/table1_small.md",) * 2,
         ("results/supplementary/small/LEADERBOARD.md",) * 2]


@pytest.fixture(scope="module")
def regenerated(tmp_path_factory):
    """The view commands docs/results.md gives for the confirmatory run, on a copy of its tables; the working folder."""
    work = tmp_path_factory.mktemp("confirmatory")
    for name in ("confirmatory", "supplementary"):
        shutil.copytree(ROOT / "results" / name / PRESET, work / "results" / name / PRESET,
                        ignore=shutil.ignore_patterns("ppo_curve*", "demo_sets"))
    with pytest.MonkeyPatch.context() as patch:
        patch.chdir(work)
        common = ["--preset", PRESET, "--results-dir", "results/confirmatory"]
        assert genil_main(["leaderboard", *common, "--quiet"]) == 0
        assert genil_main(["compare", "--plan", *common, "--quiet"]) == 0
        assert figures_main(["table1", *common, "--out", "paper_figures/confirmatory/small"]) == 0
        assert genil_main(["leaderboard", "--preset", PRESET, "--results-dir", "results/supplementary", "--quiet"]) == 0
    return work


@pytest.mark.parametrize("regenerated_path, committed_path", VIEWS)
def test_committed_confirmatory_view_is_what_its_command_regenerates(regenerated, regenerated_path, committed_path):
    assert_view_regenerates(regenerated / regenerated_path, ROOT / committed_path)


def test_the_verdict_table_quotes_the_confirmatory_report_with_the_pilot_beside_it(regenerated, markdown_tables):
    """Each row of the verdict table in docs/results.md is the plan's row: means, diff [CI], Holm p, d_z, verdict; then the pilot's."""
    def report_rows(path: Path) -> list[list[str]]:  # the report's first table: the plan's tests
        return markdown_tables(path.read_text())[0][1:]

    pilot = {tuple(r[:3]): r for r in report_rows(ROOT / "results" / PRESET / "analysis_pilot.md")}
    section = results_section()
    rows = report_rows(regenerated / "results" / "confirmatory" / PRESET / "analysis_confirmatory.md")
    assert len(rows) == 14
    for row in rows:
        against, metric, task, *_ = row
        mean_a, mean_b, diff, ci, holm, dz, verdict = row[7], row[8], row[9], row[10], row[13], row[14], row[15]
        old = pilot[(against, metric, task)]
        quoted = (f"| {against} | {metric} | {task} | {mean_a} | {mean_b} | {diff} {ci} | {holm} | {dz} | {verdict} "
                  f"| {old[9]} {old[10]}, {old[13]} |")
        assert quoted in section, f"docs/results.md's verdict table lacks or misquotes: {quoted}"


def test_the_results_page_quotes_the_confirmatory_table1(regenerated):
    table1 = regenerated / "paper_figures" / "confirmatory" / PRESET / "table1_small.md"
    assert_page_quotes_table1(table1.read_text(), results_section().split("Table 1, the confirmatory run")[1])


def _calibration_rows(board: str, task: str, markdown_tables) -> dict[str, list[str]]:
    """A leaderboard's ranked and calibration rows of ``task`` by method, the cells from "mean score" on."""
    ranked, *calibration = markdown_tables(board.split(f"### {task}\n")[1].split("\n### ")[0])[:2]
    rows = {r[1]: r[2:] for r in ranked[1:]}
    rows.update({r[0]: r[1:] for table in calibration for r in table[1:]})
    return rows


def test_the_results_page_quotes_the_confirmatory_leaderboards_iqm_scores(regenerated, markdown_tables):
    """The "<task> score, IQM" rows of docs/results.md, the oracle's included (the calibration asked of the policy stage)."""
    board = (regenerated / "results" / "confirmatory" / PRESET / "LEADERBOARD.md").read_text()
    section = results_section().split("Table 1, the confirmatory run")[1]
    assert "\n## The pilot (" in section, "docs/results.md lacks its section on the pilot"
    section = section.split("\n## The pilot (")[0]
    for task, label in (("halfcheetah", "HalfCheetah"), ("hopper", "Hopper")):
        rows = _calibration_rows(board, task, markdown_tables)
        iqm = [float(rows[f"`{m}`"][3]) for m in SIX_METHODS]  # "IQM score (demonstrators)"
        quoted = re.search(rf"^\| {label} score, IQM \|(.*)$", section, re.M).group(1).split("|")
        assert [float(c.replace("*", "").replace("−", "-")) for c in quoted[:6]] == [round(v, 2) for v in iqm]


def test_the_supplementary_oracle_is_apart_from_the_plan_and_quoted_by_the_results_page(regenerated, plan, markdown_tables):
    """Seeds 1-4 of Hopper's ``oracle`` on the planned demonstrators, in their own results dir (no verdict reads
    them); docs/results.md quotes their leaderboard row."""
    supplementary = pd.read_parquet(ROOT / "results" / "supplementary" / PRESET / "runs.parquet")
    assert set(supplementary["task"]) == {"hopper"} and set(supplementary["method"]) == {"oracle"}
    assert set(supplementary["seed"]) == {1, 2, 3, 4}
    assert set(supplementary["demonstrator"]) == set(plan.demonstrators_of("hopper"))
    board = (regenerated / "results" / "supplementary" / PRESET / "LEADERBOARD.md").read_text()
    mean, ci, _, iqm, *_, mean_return = _calibration_rows(board, "hopper", markdown_tables)["`oracle`"][:9]
    page = " ".join(RESULTS_PAGE.read_text().split("a supplementary `oracle` shows")[1].split("\n## ")[0].split())
    assert f"average a true return of {mean_return}" in page
    assert f"mean score is {iqm} (mean {mean} {ci})" in page


def test_the_hopper_leaderboard_shows_what_counting_steps_scores_beside_each_spearman(regenerated, runs, markdown_tables):
    """Hopper's "Spearman of length alone" is the mean ``spearman_length_only`` of each method's runs: ~0.99, at or
    above every method's plain Spearman, so there a reward's Spearman says what length already says."""
    board = (regenerated / "results" / "confirmatory" / PRESET / "LEADERBOARD.md").read_text()
    table = markdown_tables(board.split("### hopper\n")[1].split("\n### ")[0])[0]
    header, rows = table[0], {r[1]: r for r in table[1:]}
    alone, spearman = header.index("Spearman of length alone"), header.index("Spearman")
    extrapolation = runs[(runs["task"] == "hopper") & (runs["stage"] == "extrapolation")]
    for method in ("genil", "trex", "drex"):
        values = extrapolation.loc[(extrapolation["method"] == method) & (extrapolation["metric"] == "spearman_length_only"), "value"]
        assert len(values) == 20 and rows[f"`{method}`"][alone] == f"{values.mean():.2f}"
        assert float(rows[f"`{method}`"][alone]) >= float(rows[f"`{method}`"][spearman])
