"""The committed reference results (``results/small``) and their views are consistent.

Every committed view (leaderboard, GenIL-vs-T-REX reports, the pre-specified
plan's report, Table 1) must be what the documented command regenerates from
the committed tidy tables, byte for byte, and the manual's Results page
(``docs/results.md``) must quote Table 1 and the planner's output.
"""

import re
import shutil
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from genil.cli import main as genil_main
from genil.demos.demonstrator_table import room_ratio
from genil.rl.curves import load_curves
from genil.views.analysis_plan import load_plan
from paper_figures.__main__ import main as figures_main

ROOT = Path(__file__).resolve().parent.parent
PRESET = "small"

TABLE = ROOT / "results" / PRESET / "runs.parquet"
RESULTS_PAGE = ROOT / "docs" / "results.md"
"""The manual's Results page: it quotes the committed views (Table 1, the verdicts, the leaderboards, the planner)."""


def results_section() -> str:
    """The Results page's section "Results (`small` preset, committed)": from its title to "The confirmatory run"."""
    text = RESULTS_PAGE.read_text()
    start, end = "# Results (`small` preset", "\n## The confirmatory run ("
    assert start in text and end in text, f"docs/results.md lacks its sections {start!r} and {end.strip()!r}"
    return text.split(start)[1].split(end)[0]


@pytest.fixture(autouse=True, scope="module")
def committed_table():
    """Every test here reads the committed tidy table: one missing fails them all, with the fix."""
    if not TABLE.is_file():
        pytest.fail(f"the committed reference table {TABLE.relative_to(ROOT)} is missing; restore it with "
                    f"`git checkout -- {TABLE.relative_to(ROOT)}`", pytrace=False)


COMPARISONS = [("trex", metric) for metric in ("normalized_score", "return_mean", "spearman", "spearman_above_good",
                                              "probe_zero_vs_good", "probe_random_vs_good", "probe_alternating_vs_good",
                                              "probe_noop_vs_good")]
COMPARISONS += [("drex", "normalized_score"), ("drex", "spearman")]
"""The committed comparisons (docs/results.md gives their commands): GenIL against each of these (method, metric)."""


def _comparison_file(b: str, metric: str) -> str:
    return f"results/small/compare_genil_vs_{b}{'' if metric == 'normalized_score' else '_' + metric}.md"


@pytest.fixture(scope="module")
def regenerated(tmp_path_factory):
    """Run the documented view commands on a copy of the committed tables; return the working folder."""
    work = tmp_path_factory.mktemp("regenerated")
    shutil.copytree(ROOT / "results" / PRESET, work / "results" / PRESET)
    with pytest.MonkeyPatch.context() as patch:
        patch.chdir(work)
        assert genil_main(["leaderboard", "--preset", PRESET, "--quiet"]) == 0
        for b, metric in COMPARISONS:
            assert genil_main(["compare", "--a", "genil", "--b", b, "--metric", metric, "--preset", PRESET,
                               "--quiet"]) == 0
        assert genil_main(["compare", "--plan", "--preset", PRESET, "--quiet"]) == 0
        assert figures_main(["table1", "--preset", PRESET]) == 0
    return work


@pytest.mark.parametrize("regenerated_path, committed_path", [
    ("results/small/LEADERBOARD.md", "results/small/LEADERBOARD.md"),
    *[(_comparison_file(b, m), _comparison_file(b, m)) for b, m in COMPARISONS],
    ("results/small/analysis_pilot.md", "results/small/analysis_pilot.md"),
    ("results/small/analysis_pilot.csv", "results/small/analysis_pilot.csv"),
    ("paper_figures/small/table1_small.md",) * 2,
])
def test_committed_view_is_what_its_command_regenerates(regenerated, regenerated_path, committed_path):
    assert_view_regenerates(regenerated / regenerated_path, ROOT / committed_path)


VIEW_RTOL = 1e-9
"""A CSV view's full-precision numbers may differ in their last bits between CPU types (BLAS kernels, e.g. in the
MixedLM fit); its text, and every Markdown view (rounded numbers), must be identical."""


def assert_view_regenerates(ours: Path, committed: Path) -> None:
    """``ours`` (regenerated) equals the committed view: byte for byte, or for a CSV cell for cell with numbers to
    :data:`VIEW_RTOL`."""
    stale = f"{committed.relative_to(ROOT)} is stale: regenerate it with the commands in docs/results.md"
    if committed.suffix != ".csv":
        assert ours.read_text() == committed.read_text(), stale
        return
    mine, theirs = pd.read_csv(ours), pd.read_csv(committed)
    assert list(mine.columns) == list(theirs.columns) and mine.shape == theirs.shape, stale
    for column in mine.columns:
        if pd.api.types.is_float_dtype(theirs[column]) and pd.api.types.is_float_dtype(mine[column]):
            np.testing.assert_allclose(mine[column], theirs[column], rtol=VIEW_RTOL, atol=1e-12, equal_nan=True,
                                       err_msg=f"{stale} (column {column})")
        else:
            assert mine[column].astype(str).tolist() == theirs[column].astype(str).tolist(), f"{stale} (column {column})"


def assert_page_quotes_table1(table1: str, page: str) -> None:
    """The first HalfCheetah and Hopper rows of ``page`` (docs/results.md's text) quote Table 1's (``table1``, its Markdown) mean ± std
    of GenIL, T-REX, D-REX and BC."""
    measured = table1.split("## Published numbers")[0]
    for task in ("HalfCheetah", "Hopper"):
        cells = re.search(rf"^\| {task} \|(.*)$", measured, re.M).group(1).split("|")
        avg_std = [(cells[k].strip(" *"), cells[k + 1].strip()) for k in (0, 3, 6, 9)]  # GenIL, T-REX, D-REX, BC
        row = re.search(rf"^\| {task} \|(.*)$", page, re.M).group(1).split("|")
        quoted = [tuple(cell.replace("*", "").strip().split(" ± ")) for cell in row[:4]]
        assert quoted == avg_std, f"docs/results.md: the Table 1 row {task} does not match Table 1"


def test_the_results_page_quotes_table1(regenerated):
    assert_page_quotes_table1((regenerated / "paper_figures" / "small" / "table1_small.md").read_text(),
                              RESULTS_PAGE.read_text().split("**Table 1, the pilot**")[1])


PLANNED = [("trex", "spearman"), ("trex", "normalized_score")]
"""The Results page's planner tables: GenIL against T-REX, one seed per demonstrator (the confirmatory design)."""


@pytest.mark.parametrize("b, metric", PLANNED)
def test_the_results_page_quotes_the_planner(b, metric, capsys, monkeypatch):
    monkeypatch.chdir(ROOT)
    argv = ["plan", "--preset", PRESET, "--a", "genil", "--b", b, "--metric", metric, "--seeds-per-demonstrator", "1"]
    assert genil_main(argv) == 0
    rows = [line for line in capsys.readouterr().out.splitlines() if line.startswith("| `")]
    section = results_section()
    assert rows and all(row in section for row in rows), f"docs/results.md's planner table for {b} / {metric} is stale"


def test_the_confirmatory_plan_is_separate_from_the_pilot():
    pilot = load_plan(ROOT / "results" / PRESET / "analysis.toml")
    confirmatory = load_plan(ROOT / "results" / "confirmatory" / PRESET / "analysis.toml")
    runs = pd.read_parquet(ROOT / "results" / PRESET / "runs.parquet")
    assert confirmatory.tasks == pilot.tasks
    for task in pilot.tasks:
        assert set(pilot.demonstrators_of(task)) == set(runs.loc[runs["task"] == task, "demonstrator"]), task
        # 20 new demonstrators per task; one that fails the demonstrator checks is replaced by the next seed
        seeds = confirmatory.demonstrators_of(task)
        assert len(seeds) == 20 and min(seeds) == 5 and not set(seeds) & set(runs["demonstrator"]), task
    assert (confirmatory.comparisons, confirmatory.margins, confirmatory.alpha) == (pilot.comparisons, pilot.margins, pilot.alpha)


MUJOCO = ("halfcheetah", "hopper")
SIX_METHODS = ("genil", "trex", "drex", "bc", "oracle", "random_reward")


def test_the_reference_grid_has_ten_units_from_five_demonstrators_per_cell():
    runs = pd.read_parquet(ROOT / "results" / PRESET / "runs.parquet")
    default = runs[(runs["variant"] == "default") & runs["task"].isin(MUJOCO)]
    assert default["demonstrator"].notna().all() and default["code_version"].notna().all()
    for task in MUJOCO:
        for method in SIX_METHODS:
            units = default.loc[(default["task"] == task) & (default["method"] == method), ["demonstrator", "seed"]]
            units = units.drop_duplicates()
            assert len(units) == 10 and units["demonstrator"].nunique() == 5, (task, method, units)


def test_every_demonstrator_has_room_above_its_good_demo():
    table = pd.read_parquet(ROOT / "results" / PRESET / "demonstrators.parquet")
    for (task, demonstrator), rows in table[table["task"].isin(MUJOCO)].groupby(["task", "demonstrator"]):
        good = rows.loc[rows["role"] == "good", "true_return"].max()
        best = rows.loc[rows["role"] == "unseen", "true_return"].max()
        assert room_ratio(best, good) >= rows["min_room_above_good"].iloc[0], (task, demonstrator)


def test_every_ppo_model_has_its_training_curve():
    runs = pd.read_parquet(ROOT / "results" / PRESET / "runs.parquet")
    curves = load_curves(ROOT / "results", PRESET)
    ppo = runs[(runs["stage"] == "policy") & (runs["metric"] == "return_mean") & (runs["method"] != "bc")]
    models = set(zip(ppo["task"], ppo["method"], ppo["variant"], ppo["demonstrator"], ppo["seed"], ppo["trial"],
                     strict=True))
    curved = set(zip(curves["task"], curves["method"], curves["variant"], curves["demonstrator"], curves["seed"],
                     curves["model"], strict=True))
    assert models and models <= curved, sorted(models - curved)[:5]
