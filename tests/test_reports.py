"""View-level tests of the leaderboard and comparison reports (the statistics are tested in test_stats.py)."""

from __future__ import annotations

import subprocess
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from genil.cli import main
from genil.estimators.stats import iqm
from genil.infra.errors import DataError
from genil.infra.results import RUN_COLUMNS, RUN_KEY, table_path, upsert
from genil.views.comparison import comparison_paths, write_comparison
from genil.views.leaderboard import write_leaderboard
from genil.views.reports import fmt

ROOT = Path(__file__).resolve().parent.parent

BOARD_HEADER = ["rank", "method", "mean score", "95% CI", "IQM calibrated", "IQM score (demonstrators)", "demonstrators × seeds", "ICC", "effective n",
                "demonstrators", "mean return", "episode length", "collapsed", "PPO reward per step", "Spearman",
                "Spearman of length alone", "Kendall", "partial Spearman (length)",
                "Spearman above good",
                "above good ranked above"]


def section(text: str, heading: str) -> str:
    """The text of ``### heading`` up to the next heading."""
    return text.split(f"### {heading}", 1)[1].split("\n#", 1)[0]


def test_leaderboard_on_smoke_runs(smoke_results, markdown_tables, capsys) -> None:
    results = smoke_results.results_dir
    assert main(["leaderboard", "--preset", "smoke", "--results-dir", str(results)]) == 0
    text = (results / "smoke" / "LEADERBOARD.md").read_text()
    assert capsys.readouterr().out.strip() == text.strip()
    assert "## Preset `smoke`" in text and "seeds 0, 1; 8 runs" in text
    runs = pd.read_parquet(results / "smoke" / "runs.parquet")
    assert f"code {runs['code_version'].iloc[0]}" in text
    assert "`genetic.crossover_step=3`, `genetic.crossover_step=9`" in text  # listed, not ranked

    table = markdown_tables(section(text, "halfcheetah"))[0]
    assert table[0] == BOARD_HEADER
    assert sorted(r[1] for r in table[1:]) == ["`bc`", "`drex`", "`genil`", "`trex`"]
    assert [r[0] for r in table[1:]] == ["1", "2", "3", "4"]
    scores = [float(r[2]) for r in table[1:]]
    assert scores == sorted(scores, reverse=True)
    by_method = {r[1]: r for r in table[1:]}
    assert by_method["`bc`"][14:] == ["—"] * 6 and by_method["`bc`"][6] == "2 × 1"
    level, collapsed, length = (table[0].index(name) for name in ("PPO reward per step", "collapsed", "episode length"))
    assert by_method["`bc`"][level] == "—", "BC trains no PPO on a learned reward"
    policy = runs[(runs["stage"] == "policy") & (runs["variant"] == "default")]
    for method in ("genil", "trex", "drex", "bc"):
        mine = policy[policy["method"] == method]
        scores = mine[mine["metric"] == "normalized_score"].groupby(["demonstrator", "seed"])["value"].mean()
        assert by_method[f"`{method}`"][collapsed] == f"{int((scores < 0).sum())}/{len(scores)}"
        assert by_method[f"`{method}`"][length] == fmt(mine.loc[mine["metric"] == "episode_length_mean", "value"].mean(), 0)
        if method != "bc":
            levels = mine[mine["metric"] == "ppo_reward_per_step"].groupby(["demonstrator", "seed"])["value"].mean()
            assert len(levels) == 2 and by_method[f"`{method}`"][level] == fmt(float(np.median(levels)), 3)
    length_alone = table[0].index("Spearman of length alone")
    assert all(r[length_alone] == "—" for r in table[1:]), "every HalfCheetah episode lasts 1000 steps: length ranks nothing"
    extrapolation = runs[(runs["stage"] == "extrapolation") & (runs["variant"] == "default")]
    for column, name in (("spearman_above_good", "Spearman above good"),
                         ("frac_above_good_ranked_above", "above good ranked above")):
        cell = table[0].index(name)
        for method in ("genil", "trex", "drex"):
            values = extrapolation[(extrapolation["method"] == method) & (extrapolation["metric"] == column)]["value"]
            assert len(values) == 2  # one per (demonstrator, seed) unit
            assert by_method[f"`{method}`"][cell] == fmt(values.mean())  # NaN seeds skipped; all NaN: —
    # two demonstrators of one (demonstrator, seed) run each, not runs x PPO models; seeds 0 and 1 learn from
    # demonstrators 0 and 1, so there is no within-demonstrator variance (no ICC) and the effective n is 2
    assert by_method["`genil`"][6:10] == ["2 × 1", "—", "2.0", "0, 1"]
    policy = runs[(runs["stage"] == "policy") & (runs["variant"] == "default") & (runs["metric"] == "normalized_score")]
    for method in ("genil", "trex", "drex", "bc"):
        per_demonstrator = policy[policy["method"] == method].groupby("demonstrator")["value"].mean().to_numpy()
        assert by_method[f"`{method}`"][5] == fmt(iqm(per_demonstrator), 3)
    assert all(r[4] == "—" for r in table[1:]), "no calibration rows in these runs"
    for row in table[1:]:
        low, high = (float(x) for x in row[3].strip("[]").split(","))
        assert low <= float(row[2]) <= high
    aggregate = markdown_tables(section(text, "Aggregate across tasks"))[0]
    assert len(aggregate) == 5 and aggregate[0] == ["rank", "method", "mean score", "95% CI", "demonstrators (all tasks)"]


def test_leaderboard_is_seeded(synthetic_results) -> None:
    """Seed-level bootstraps follow --bootstrap-seed; the t-intervals over demonstrators need no seed."""
    def board(seed: int, unit: str) -> str:
        return write_leaderboard(synthetic_results, "small", seed=seed, unit=unit)

    assert board(3, "run") == board(3, "run") and board(3, "run") != board(4, "run")
    assert board(3, "demonstrator") == board(4, "demonstrator")


def test_leaderboard_ranks_and_aggregates_tasks(synthetic_results, markdown_tables) -> None:
    text = write_leaderboard(synthetic_results, "small")
    for heading in ("Aggregate across tasks", "halfcheetah", "breakout"):
        table = markdown_tables(section(text, heading))[0]
        assert [r[1] for r in table[1:]] == ["`genil`", "`trex`", "`drex`", "`bc`"]
    assert "### Aggregate across tasks (halfcheetah, breakout)" in text
    assert text.index("### halfcheetah") < text.index("### breakout")  # registry order: MuJoCo first


def test_each_preset_has_its_own_leaderboard(synthetic_results, smoke_results, tmp_path) -> None:
    """Regenerating one preset's leaderboard (make smoke does ``smoke``'s) never rewrites another's; each header
    names the command that regenerates that file as it is."""
    for preset, source in (("small", synthetic_results), ("smoke", smoke_results.results_dir)):
        (tmp_path / preset).mkdir()
        (tmp_path / preset / "runs.parquet").write_bytes((source / preset / "runs.parquet").read_bytes())
    small = write_leaderboard(tmp_path, "small")
    before = (tmp_path / "small" / "LEADERBOARD.md").stat().st_mtime_ns
    smoke = write_leaderboard(tmp_path, "smoke", seed=2)
    assert (tmp_path / "small" / "LEADERBOARD.md").read_text() == small
    assert (tmp_path / "small" / "LEADERBOARD.md").stat().st_mtime_ns == before
    assert (tmp_path / "smoke" / "LEADERBOARD.md").read_text() == smoke and not (tmp_path / "LEADERBOARD.md").exists()
    assert "## Preset `small`" in small and "## Preset `smoke`" not in small
    assert "## Preset `smoke`" in smoke and "## Preset `small`" not in smoke
    assert f"Regenerated by `python -m genil leaderboard --preset smoke --results-dir {tmp_path}` from" in smoke
    assert write_leaderboard(tmp_path, "smoke") == smoke, "the demonstrator-level board bootstraps nothing"
    by_run = write_leaderboard(tmp_path, "smoke", seed=2, unit="run")
    assert (f"Regenerated by `python -m genil leaderboard --preset smoke --results-dir {tmp_path} --bootstrap-seed 2 "
            "--unit run` from") in by_run
    assert main(["leaderboard", "--preset", "smoke", "--results-dir", str(tmp_path), "--bootstrap-seed", "2",
                 "--unit", "run"]) == 0 and (tmp_path / "smoke" / "LEADERBOARD.md").read_text() == by_run


@pytest.mark.skipif(not (ROOT / ".git").exists(), reason="not a git checkout")
def test_make_smoke_writes_where_git_ignores_and_the_committed_leaderboard_is_tracked() -> None:
    """``make smoke`` writes results/smoke/ (tables and leaderboard) only: git ignores it, so the checkout stays
    clean; the committed small leaderboard is not ignored."""
    recipe = (ROOT / "Makefile").read_text().split("\nsmoke:")[1].split("\n\n")[0]
    assert "--preset $(PRESET)" in recipe and "--results-dir" not in recipe and "PRESET ?= smoke" in (ROOT / "Makefile").read_text()
    ignored = lambda path: subprocess.run(["git", "check-ignore", "-q", path], cwd=ROOT).returncode == 0  # noqa: E731
    assert ignored("results/smoke/LEADERBOARD.md") and ignored("results/smoke/runs.parquet")
    assert not ignored("results/small/LEADERBOARD.md") and (ROOT / "results" / "small" / "LEADERBOARD.md").is_file()


def test_comparison_on_smoke_runs(smoke_results, markdown_tables) -> None:
    results = smoke_results.results_dir
    assert main(["compare", "--a", "genil", "--b", "trex", "--preset", "smoke", "--results-dir", str(results)]) == 0
    md_path, csv_path = comparison_paths(results, "smoke", "genil", "trex")
    assert md_path.name == "compare_genil_vs_trex.md"
    table = markdown_tables(md_path.read_text())[0]
    assert len(table[0]) == 14 and [r[0] for r in table[1:]] == ["`halfcheetah`", "`aggregate`"]
    assert table[1][1:3] == ["2", "1 / 1"]  # two demonstrators, one seed each: the unit is the demonstrator
    assert all(r[-1] == "estimates only (2 demonstrators; a verdict needs ≥ 5)" for r in table[1:])
    frame = pd.read_csv(csv_path)
    assert list(frame["task"]) == ["halfcheetah", "aggregate"]
    assert {"preset", "metric", "n_demonstrators", "seeds_a", "icc_a", "n_eff_a", "mean_diff", "diff_ci_low", "p",
            "wilcoxon_p", "p_holm", "dz", "tost_p", "mixed_diff", "mixed_note", "verdict"} <= set(frame.columns)


def test_comparison_verdict_with_enough_seeds(synthetic_results, markdown_tables) -> None:
    """Six seeds on three demonstrators: a seed-level verdict (--unit run), estimates only by demonstrator."""
    text = write_comparison(synthetic_results, "small", "genil", "trex", seed=1, unit="run")
    rows = markdown_tables(text)[0][1:]
    assert [r[0] for r in rows] == ["`halfcheetah`", "`breakout`", "`aggregate`"]
    assert all(r[-1].startswith("genil better than trex") for r in rows)
    assert write_comparison(synthetic_results, "small", "genil", "trex", seed=1, unit="run") == text
    by_demonstrator = markdown_tables(write_comparison(synthetic_results, "small", "genil", "trex"))[0][1:]
    assert [r[-1] for r in by_demonstrator[:2]] == ["estimates only (3 demonstrators; a verdict needs ≥ 5)"] * 2
    assert by_demonstrator[2][-1].startswith("genil better than trex")  # 6 (task, demonstrator) pairs across tasks
    other = comparison_paths(synthetic_results, "small", "genil", "trex", "return_mean")[0]
    write_comparison(synthetic_results, "small", "genil", "trex", metric="return_mean")
    assert other.name == "compare_genil_vs_trex_return_mean.md" and other.is_file()


def test_missing_method_lists_what_exists(smoke_results, capsys) -> None:
    argv = ["compare", "--a", "genil", "--b", "gail", "--preset", "smoke", "--results-dir", str(smoke_results.results_dir)]
    assert main(argv) == 2
    message = capsys.readouterr().err
    assert message.startswith("error: ") and "gail" in message
    assert "halfcheetah: bc, drex, genil, trex" in message


def test_missing_preset_and_metric_are_clear(synthetic_results, tmp_path, capsys) -> None:
    assert main(["leaderboard", "--preset", "paper", "--results-dir", str(tmp_path)]) == 2
    assert "no results for preset 'paper'" in capsys.readouterr().err
    with pytest.raises(DataError, match="metrics present"):
        write_comparison(synthetic_results, "small", "genil", "trex", metric="nonsense")


def test_comparison_leaves_out_undefined_values_and_says_so(synthetic_results, tmp_path, markdown_tables) -> None:
    runs = pd.read_parquet(table_path(synthetic_results, "small"))
    above = runs[runs["metric"] == "spearman"].assign(metric="spearman_above_good")
    undefined = (above["task"] == "halfcheetah") & (above["method"] == "genil") & (above["seed"] == 2)
    above.loc[undefined, "value"] = np.nan  # e.g. fewer than 3 trajectories above the good demo
    upsert(table_path(tmp_path, "small"), pd.concat([runs, above]), RUN_KEY, RUN_COLUMNS)
    text = write_comparison(tmp_path, "small", "genil", "trex", metric="spearman_above_good")
    assert "- left out as undefined (NaN): halfcheetah/genil seed 2\n" in text
    rows = {r[0]: r for r in markdown_tables(text)[0][1:]}
    assert rows["`halfcheetah`"][1:3] == ["3", "1–2 / 2"] and rows["`breakout`"][1:3] == ["3", "2 / 2"]
    assert "left out" not in write_comparison(tmp_path, "small", "genil", "trex", metric="spearman")


def test_compare_on_a_beyond_demo_metric_from_the_command_line(smoke_results, markdown_tables) -> None:
    results = smoke_results.results_dir
    argv = ["compare", "--a", "genil", "--b", "trex", "--metric", "spearman_above_good", "--preset", "smoke",
            "--results-dir", str(results)]
    assert main(argv) == 0
    md_path, csv_path = comparison_paths(results, "smoke", "genil", "trex", "spearman_above_good")
    text = md_path.read_text()
    assert text.startswith("# `genil` vs `trex` on `spearman_above_good` (preset `smoke`)")
    runs = pd.read_parquet(results / "smoke" / "runs.parquet")
    values = runs[(runs["metric"] == "spearman_above_good") & (runs["variant"] == "default")]
    defined = values[np.isfinite(values["value"])]
    means = defined.pivot_table(index="demonstrator", columns="method", values="value", aggfunc="mean").dropna()
    row = markdown_tables(text)[0][1]
    assert row[0] == "`halfcheetah`" and row[1] == str(len(means))  # demonstrators where both are defined
    assert row[5] == fmt(means["genil"].mean(), 3)  # mean over those demonstrators' defined seeds
    assert set(pd.read_csv(csv_path)["metric"]) == {"spearman_above_good"}


def test_the_regenerating_command_of_a_view_pastes_back_with_spaces_in_its_path(tmp_path, smoke_results):
    """The "Regenerated by" command quotes a results folder with a space, so a shell gets it back as one path."""
    import shlex
    import shutil

    from genil.views.leaderboard import write_leaderboard

    spaced = tmp_path / "my results"
    shutil.copytree(smoke_results.results_dir / "smoke", spaced / "smoke")
    text = write_leaderboard(spaced, "smoke")
    command = text.split("Regenerated by `", 1)[1].split("`", 1)[0]
    argv = shlex.split(command)
    assert argv[argv.index("--results-dir") + 1] == str(spaced)
