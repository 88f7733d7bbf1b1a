"""The demonstrator-level views (compare, leaderboard, Table 1, plan, planner) against independent computations."""

from __future__ import annotations

import re

import numpy as np
import pandas as pd
import pytest
from scipy import stats as sps

from genil.cli import main
from genil.estimators.nested import effective_n, icc_oneway, stratified_t_interval, tost_p
from genil.infra.errors import GenilError
from genil.infra.results import RUN_COLUMNS, RUN_KEY, table_path, upsert
from genil.views.analysis_plan import load_plan, parse_demonstrators
from genil.views.comparison import comparison_paths, write_comparison
from genil.views.leaderboard import write_leaderboard
from genil.views.plan_report import write_plan_report
from genil.views.planner import demonstrators_needed, dz_interval, paired_power
from paper_figures.__main__ import main as figures_main

DEMONSTRATORS, SEEDS = 6, 2


@pytest.fixture(scope="module")
def nested_results(tmp_path_factory):
    """2 tasks × genil / trex × 6 demonstrators × 2 seeds (seed s on demonstrator s mod 6), a demonstrator effect."""
    rng = np.random.default_rng(3)
    rows = []
    for task, scale in (("halfcheetah", 1000.0), ("hopper", 100.0)):
        shared = rng.normal(0.0, 1.0, DEMONSTRATORS)
        for method, gap in (("genil", 0.8), ("trex", 0.0)):
            for seed in range(DEMONSTRATORS * SEEDS):
                d = seed % DEMONSTRATORS
                score = gap + shared[d] + 0.5 * rng.normal()
                run = {"preset": "small", "task": task, "method": method, "variant": "default", "demonstrator": d,
                       "seed": seed, "config_hash": f"{method}{seed}", "code_version": "synthetic"}
                rows += [{**run, "trial": 0, "stage": "policy", "metric": "normalized_score", "value": score},
                         {**run, "trial": 0, "stage": "policy", "metric": "return_mean", "value": scale * score},
                         {**run, "trial": 0, "stage": "extrapolation", "metric": "spearman", "value": score / 10}]
    results = tmp_path_factory.mktemp("nested")
    upsert(table_path(results, "small"), pd.DataFrame(rows, columns=list(RUN_COLUMNS)), RUN_KEY, RUN_COLUMNS)
    return results


def by_hand(results, metric: str, task: str) -> pd.DataFrame:
    """Demonstrator means of genil and trex, grouped by hand from the table: index demonstrator, one column each."""
    runs = pd.read_parquet(table_path(results, "small"))
    mine = runs[(runs["metric"] == metric) & (runs["task"] == task)]
    return mine.pivot_table(index="demonstrator", columns="method", values="value", aggfunc="mean")


def test_compare_is_scipys_paired_t_and_wilcoxon_over_demonstrators(nested_results):
    write_comparison(nested_results, "small", "genil", "trex")
    frame = pd.read_csv(comparison_paths(nested_results, "small", "genil", "trex")[1]).set_index("task")
    for task in ("halfcheetah", "hopper"):
        means = by_hand(nested_results, "normalized_score", task)
        row = frame.loc[task]
        assert row["n_demonstrators"] == DEMONSTRATORS and row["seeds_a"] == str(SEEDS)
        assert row["p"] == pytest.approx(sps.ttest_rel(means["genil"], means["trex"]).pvalue, rel=1e-9)
        assert row["wilcoxon_p"] == pytest.approx(sps.wilcoxon(means["genil"], means["trex"]).pvalue, rel=1e-9)
        low, high = sps.t.interval(0.95, DEMONSTRATORS - 1, loc=(means["genil"] - means["trex"]).mean(),
                                   scale=sps.sem(means["genil"] - means["trex"]))
        assert (row["diff_ci_low"], row["diff_ci_high"]) == pytest.approx((low, high), rel=1e-9)
    ps = frame.loc[["halfcheetah", "hopper"], "p"].to_numpy()
    np.testing.assert_allclose(frame.loc[["halfcheetah", "hopper"], "p_holm"], np.minimum(1, np.maximum.accumulate(
        np.sort(ps) * [2, 1]))[np.argsort(np.argsort(ps))])
    text = (comparison_paths(nested_results, "small", "genil", "trex")[0]).read_text()
    assert "**Exploratory**" in text and "| `halfcheetah` | 6 | 2 / 2 |" in text


def test_the_seed_level_analysis_stays_behind_a_flag(nested_results):
    text = write_comparison(nested_results, "small", "genil", "trex", unit="run")
    assert "treating seeds as independent" in text and "--unit run" in text and "Welch p" in text


def test_few_demonstrators_get_estimates_only(nested_results, tmp_path):
    runs = pd.read_parquet(table_path(nested_results, "small"))
    upsert(table_path(tmp_path, "small"), runs[runs["demonstrator"] < 3], RUN_KEY, RUN_COLUMNS)
    write_comparison(tmp_path, "small", "genil", "trex")
    frame = pd.read_csv(comparison_paths(tmp_path, "small", "genil", "trex")[1]).set_index("task")
    assert frame.loc["halfcheetah", "verdict"] == "estimates only (3 demonstrators; a verdict needs ≥ 5)"
    assert np.isnan(frame.loc["halfcheetah", "p_holm"]) and np.isfinite(frame.loc["halfcheetah", "p"])


def test_icc_effective_n_and_intervals_match_hand_computations():
    values, groups = np.array([1.0, 1.2, 3.0, 3.4, 5.0, 4.6]), np.array([0, 0, 1, 1, 2, 2])
    msb = 2 * np.var([1.1, 3.2, 4.8], ddof=1)
    msw = np.mean([np.var([1.0, 1.2], ddof=1), np.var([3.0, 3.4], ddof=1), np.var([5.0, 4.6], ddof=1)])
    assert icc_oneway(values, groups) == pytest.approx((msb - msw) / (msb + msw))
    assert effective_n(10, 5, 0.5) == pytest.approx(10 / 1.5) and effective_n(5, 5, np.nan) == 5
    assert np.isnan(icc_oneway([1.0, 2.0], [0, 1]))
    est, low, high = stratified_t_interval([np.array([1.0, 2.0, 3.0]), np.array([5.0, 7.0, 9.0])])
    se = np.sqrt((1 / 3 + 4 / 3) / 4)
    dof = se**4 / (((1 / 3) ** 2 / 2 + (4 / 3) ** 2 / 2) / 16)
    assert (est, low, high) == pytest.approx((4.5, 4.5 - sps.t.ppf(0.975, dof) * se, 4.5 + sps.t.ppf(0.975, dof) * se))
    d = np.array([0.01, -0.02, 0.0, 0.015, -0.01])
    expected = max(sps.ttest_1samp(d, -0.05, alternative="greater").pvalue,
                   sps.ttest_1samp(d, 0.05, alternative="less").pvalue)
    assert float(tost_p(d, 0.05)) == pytest.approx(expected)


def test_leaderboard_and_table1_intervals_come_from_demonstrators(nested_results, tmp_path, markdown_tables):
    text = write_leaderboard(nested_results, "small")
    table = markdown_tables(text.split("### halfcheetah", 1)[1])[0]
    genil = {h: c for h, c in zip(table[0], next(r for r in table[1:] if r[1] == "`genil`"), strict=True)}
    means = by_hand(nested_results, "normalized_score", "halfcheetah")["genil"]
    low, high = sps.t.interval(0.95, DEMONSTRATORS - 1, loc=means.mean(), scale=sps.sem(means))
    assert genil["mean score"] == f"{means.mean():.3f}" and genil["95% CI"] == f"[{low:.3f}, {high:.3f}]"
    assert genil["demonstrators × seeds"] == "6 × 2"
    assert figures_main(["table1", "--preset", "small", "--results-dir", str(nested_results), "--out", str(tmp_path)]) == 0
    measured, nested = markdown_tables((tmp_path / "table1_small.md").read_text())[:2]
    returns = by_hand(nested_results, "return_mean", "halfcheetah")["genil"]
    assert measured[1][1:4] == [f"**{returns.mean():.1f}**", f"{returns.std(ddof=1):.1f}", str(DEMONSTRATORS)]
    assert nested[1][1] == "6 × 2"


PLAN = """name = "test"
preset = "small"
method = "genil"
tasks = ["halfcheetah", "hopper"]
demonstrators = "{demonstrators}"
test = "paired-t"
alpha = 0.05
family = "{family}"
min_demonstrators = 5
report = "analysis_test.md"
metrics = ["spearman", "normalized_score"]

[margins]
normalized_score = 0.25

[[comparisons]]
against = "trex"
metrics = ["spearman", "normalized_score"]
"""


def test_the_plan_runs_exactly_as_written(nested_results, tmp_path, markdown_tables):
    path = tmp_path / "plan.toml"
    path.write_text(PLAN.format(demonstrators="0-5", family="tasks"))
    text = write_plan_report(load_plan(path), nested_results)
    assert text == (nested_results / "small" / "analysis_test.md").read_text()
    rows = markdown_tables(text)[0]
    assert [r[:3] for r in rows[1:]] == [["`trex`", "`spearman`", "`halfcheetah`"], ["`trex`", "`spearman`", "`hopper`"],
                                         ["`trex`", "`normalized_score`", "`halfcheetah`"],
                                         ["`trex`", "`normalized_score`", "`hopper`"]]
    path.write_text(PLAN.format(demonstrators="0-5", family="plan"))
    write_plan_report(load_plan(path), nested_results)
    frame = pd.read_csv(nested_results / "small" / "analysis_test.csv")
    assert frame["p_holm"].max() <= 1 and frame["p_holm"].min() >= frame["p"].min() * 4 * (1 - 1e-12)
    path.write_text(PLAN.format(demonstrators="6-9", family="tasks"))
    assert main(["compare", "--plan", str(path), "--preset", "small", "--results-dir", str(nested_results)]) == 2
    before = (nested_results / "small" / "analysis_test.csv").read_bytes()
    for extra in (["--a", "genil"], ["--metric", "spearman"], ["--unit", "run"]):  # the plan decides these
        assert main(["compare", "--plan", str(path), *extra, "--results-dir", str(nested_results)]) == 2
    assert (nested_results / "small" / "analysis_test.csv").read_bytes() == before
    assert parse_demonstrators("0, 2, 5-7", "x") == (0, 2, 5, 6, 7)
    with pytest.raises(GenilError, match="family must be one of"):
        path.write_text(PLAN.format(demonstrators="0-5", family="everything"))
        load_plan(path)


def table_plan(path, **per_task: str):
    """The test plan with a ``[demonstrators]`` table ``task = "seeds"`` in place of the one string; loaded."""
    text = PLAN.format(demonstrators="-", family="tasks").replace('demonstrators = "-"\n', "")
    path.write_text(text + "\n[demonstrators]\n" + "".join(f'{task} = "{seeds}"\n' for task, seeds in per_task.items()))
    return load_plan(path)


def test_a_string_plan_gives_every_task_the_same_demonstrators(tmp_path):
    path = tmp_path / "plan.toml"
    path.write_text(PLAN.format(demonstrators="0, 2-5", family="tasks"))
    plan = load_plan(path)
    assert plan.demonstrators_text == "0, 2-5"
    assert [plan.demonstrators_of(task) for task in plan.tasks] == [(0, 2, 3, 4, 5)] * 2


def test_a_table_plan_keeps_each_tasks_own_demonstrators(nested_results, tmp_path, markdown_tables):
    plan = table_plan(tmp_path / "plan.toml", hopper="1, 3-5", halfcheetah="0-2")
    assert (plan.demonstrators_of("halfcheetah"), plan.demonstrators_of("hopper")) == ((0, 1, 2), (1, 3, 4, 5))
    text = write_plan_report(plan, nested_results)
    assert "; demonstrators halfcheetah 0-2; hopper 1, 3-5; test paired-t" in text  # in the plan's task order
    frame = pd.read_csv(nested_results / "small" / "analysis_test.csv")
    for task, kept in (("halfcheetah", [0, 1, 2]), ("hopper", [1, 3, 4, 5])):
        for metric in ("spearman", "normalized_score"):
            row = frame[(frame["task"] == task) & (frame["metric"] == metric)].iloc[0]
            means = by_hand(nested_results, metric, task).loc[kept]
            assert row["n_demonstrators"] == len(kept)
            assert row["p"] == pytest.approx(sps.ttest_rel(means["genil"], means["trex"]).pvalue, rel=1e-9)
    text = write_plan_report(table_plan(tmp_path / "plan.toml", halfcheetah="0-5", hopper="6-9"), nested_results)
    assert [r[2] for r in markdown_tables(text)[0][1:]] == ["`halfcheetah`"] * 2
    assert "left out (no rows from its demonstrators): hopper (demonstrators 6, 7, 8, 9 asked for, 0, 1, 2, 3, 4, 5" in text


def test_a_task_whose_planned_cells_are_incomplete_is_left_out_of_the_plan(nested_results, tmp_path, markdown_tables):
    """No verdict from an interim look: hopper's plan names demonstrators 3-8, the rows have 3-5 only."""
    text = write_plan_report(table_plan(tmp_path / "plan.toml", halfcheetah="0-5", hopper="3-8"), nested_results)
    assert [r[2] for r in markdown_tables(text)[0][1:]] == ["`halfcheetah`"] * 2
    assert ("hopper left out until its cells are complete: 3 of its 6 planned demonstrators have rows of both "
            "`genil` and `trex`") in text
    table_plan(tmp_path / "plan.toml", halfcheetah="4-7", hopper="3-8")
    assert main(["compare", "--plan", str(tmp_path / "plan.toml"), "--results-dir", str(nested_results)]) == 2


def test_a_table_plan_must_name_exactly_the_plans_tasks(nested_results, tmp_path, capsys):
    path = tmp_path / "plan.toml"
    with pytest.raises(GenilError, match=r"\[demonstrators\] table must name exactly .* missing \['hopper'\], extra \[\]"):
        table_plan(path, halfcheetah="0-5")
    with pytest.raises(GenilError, match=r"\[demonstrators\] table must name exactly .* extra \['walker'\]"):
        table_plan(path, halfcheetah="0-5", hopper="0-5", walker="0-5")
    with pytest.raises(GenilError, match=r"demonstrators\.hopper: demonstrators 'x' is not a list"):
        table_plan(path, halfcheetah="0-5", hopper="x")
    table_plan(path, halfcheetah="6-7", hopper="8-9")
    assert main(["compare", "--plan", str(path), "--results-dir", str(nested_results)]) == 2
    assert "come from demonstrators halfcheetah 6, 7; hopper 8, 9; the table has demonstrators " \
           "halfcheetah 0, 1, 2, 3, 4, 5; hopper 0, 1, 2, 3, 4, 5" in capsys.readouterr().err


def test_planner_power_counts_and_effect_interval():
    assert float(paired_power(0.0, 10, 0.05)) == pytest.approx(0.05)
    n = demonstrators_needed(1.0, 0.8, 0.025)
    assert paired_power(1.0, n, 0.025) >= 0.8 > paired_power(1.0, n - 1, 0.025)
    assert demonstrators_needed(0.0, 0.8, 0.05) is None
    for dz, n in ((0.9, 6), (1.92, 5), (-2.5, 5), (5.0, 3)):  # large effects: scipy's nct gives NaN far out
        low, high = dz_interval(dz, n)
        t = dz * np.sqrt(n)
        assert sps.nct.sf(t, n - 1, low * np.sqrt(n)) == pytest.approx(0.025) and low < dz < high
        assert sps.nct.cdf(t, n - 1, high * np.sqrt(n)) == pytest.approx(0.025)


def test_plan_command_prints_a_row_per_task(nested_results, capsys, markdown_tables):
    argv = ["plan", "--preset", "small", "--a", "genil", "--b", "trex", "--metric", "spearman",
            "--results-dir", str(nested_results)]
    assert main(argv) == 0
    out = capsys.readouterr().out
    rows = markdown_tables(out)[0]
    assert [r[0] for r in rows[1:]] == ["`halfcheetah`", "`hopper`"] and "alpha / m = 0.05 / 2 = 0.025" in out
    assert main([*argv, "--power", "2"]) == 2


def test_a_plan_tests_the_good_demo_one_sample_and_a_variant_paired(tmp_path):
    """``against = "good_demo"`` is the method's demonstrator means against 1 (normalised score) or the good demo's
    recorded true return; ``variant = ...`` pairs the method's default rows with its own rows of that variant.
    Both are scipy's paired t over demonstrators."""
    from genil.infra.results import read_table

    rng = np.random.default_rng(5)
    good_return = {d: 1000.0 + 100 * d for d in range(DEMONSTRATORS)}
    rows, demos = [], []
    for d in range(DEMONSTRATORS):
        demos += [{"preset": "small", "task": "hopper", "demonstrator": d, "demos_key": f"k{d}", "role": role,
                   "checkpoint": c, "episode": 0, "fraction": c / 240, "length": 1000, "true_return": value,
                   "min_room_above_good": 1.3, "code_version": "synthetic"}
                  for role, c, value in (("bad", 20, 100.0), ("good", 60, good_return[d]))]
        for variant, lift in (("default", 0.4), ("genetic.crossover_step=1", 0.0)):
            for seed in range(SEEDS):
                score = 1.0 + lift + 0.3 * rng.normal()
                run = {"preset": "small", "task": "hopper", "method": "genil", "variant": variant, "demonstrator": d,
                       "seed": seed, "config_hash": f"{variant}{d}{seed}", "code_version": "synthetic",
                       "trial": 0, "stage": "policy"}
                rows += [{**run, "metric": "normalized_score", "value": score},
                         {**run, "metric": "return_mean", "value": score * good_return[d]}]
    results = tmp_path / "results"
    upsert(table_path(results, "small"), pd.DataFrame(rows, columns=list(RUN_COLUMNS)), RUN_KEY, RUN_COLUMNS)
    pd.DataFrame(demos).to_parquet(table_path(results, "small", "demonstrators.parquet"))
    path = tmp_path / "plan.toml"
    path.write_text(PLAN.format(demonstrators="0-5", family="tasks")
                    .replace('tasks = ["halfcheetah", "hopper"]', 'tasks = ["hopper"]')
                    .replace('metrics = ["spearman", "normalized_score"]\n\n', 'metrics = ["normalized_score", "return_mean"]\n\n')
                    .replace('against = "trex"\nmetrics = ["spearman", "normalized_score"]',
                             'against = "good_demo"\nmetrics = ["normalized_score", "return_mean"]\n\n[[comparisons]]\n'
                             'against = "genil"\nvariant = "genetic.crossover_step=1"\nmetrics = ["normalized_score"]'))
    plan = load_plan(path)
    assert [c.arm for c in plan.comparisons] == ["good_demo", "genil[genetic.crossover_step=1]"]
    text = write_plan_report(plan, results)
    frame = pd.read_csv(results / "small" / "analysis_test.csv").set_index(["method_b", "metric"])
    runs = read_table(table_path(results, "small"))
    means = runs.pivot_table(index="demonstrator", columns=["variant", "metric"], values="value", aggfunc="mean")
    default = means["default"]
    expected = {("good_demo", "normalized_score"): (default["normalized_score"], np.ones(DEMONSTRATORS)),
                ("good_demo", "return_mean"): (default["return_mean"], np.array(list(good_return.values()))),
                ("genil[genetic.crossover_step=1]", "normalized_score"):
                    (default["normalized_score"], means["genetic.crossover_step=1"]["normalized_score"])}
    for key, (a, b) in expected.items():
        row = frame.loc[key]
        assert row["mean_diff"] == pytest.approx(float(np.mean(a - b)), rel=1e-9)
        assert row["p"] == pytest.approx(sps.ttest_rel(a, b).pvalue, rel=1e-9)
    assert "`good_demo` (normalized_score, return_mean), `genil[genetic.crossover_step=1]` (normalized_score)" in text


@pytest.mark.parametrize(("comparison", "message"), [
    ('against = "good_demo"\nmetrics = ["spearman"]', "the good demo is compared on ['normalized_score', 'return_mean', 'calibrated_score'] only"),
    ('against = "good_demo"\nvariant = "x=1"\nmetrics = ["normalized_score"]', "the good demo has no variants"),
    ('against = "genil"\nmetrics = ["normalized_score"]', "or its rows of another variant"),
])
def test_a_good_demo_or_variant_comparison_is_checked(comparison, message, tmp_path):
    path = tmp_path / "plan.toml"
    path.write_text(PLAN.format(demonstrators="0-5", family="tasks").replace(
        'against = "trex"\nmetrics = ["spearman", "normalized_score"]', comparison))
    with pytest.raises(GenilError, match=re.escape(message)):
        load_plan(path)


def test_a_planned_task_where_an_arm_has_no_rows_yet_is_left_out_not_an_error(nested_results, tmp_path, markdown_tables):
    """An interim table: D-REX has run on HalfCheetah only, so Hopper waits (named in the notes)."""
    import shutil

    results = tmp_path / "results"
    shutil.copytree(nested_results, results)
    runs = pd.read_parquet(table_path(results, "small"))
    drex = runs[(runs["method"] == "trex") & (runs["task"] == "halfcheetah")].assign(method="drex")
    upsert(table_path(results, "small"), drex, RUN_KEY, RUN_COLUMNS)
    path = tmp_path / "plan.toml"
    path.write_text(PLAN.format(demonstrators="0-5", family="tasks").replace('against = "trex"', 'against = "drex"'))
    text = write_plan_report(load_plan(path), results)
    assert [r[2] for r in markdown_tables(text)[0][1:]] == ["`halfcheetah`"] * 2
    assert "hopper left out until its cells are complete: no rows of both `genil` and `drex`" in text
