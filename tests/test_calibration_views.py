"""Calibration rows (``oracle``, ``random_reward``) in the views: shown apart, never ranked, and the second normalisation."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from genil.infra.results import RUN_COLUMNS, RUN_KEY, table_path, upsert
from genil.views.leaderboard import write_leaderboard
from genil.views.reports import calibrated_scores
from paper_figures.__main__ import main as figures_main

RETURNS = {"oracle": [1000.0, 1000.0, 1000.0], "random_reward": [0.0, 0.0, 0.0],
           "genil": [250.0, 500.0, 750.0], "trex": [100.0, 100.0, 100.0]}
"""Per method, seeds 0-2: genil's calibrated scores are 0.25, 0.5, 0.75 and trex's 0.1."""
DEMOS = (0.0, 500.0)  # bad and good demo returns: the demonstrator-normalised score is R / 500


def _rows(returns: dict[str, list[float]], task: str = "halfcheetah") -> list[dict]:
    rows = []
    for method, values in returns.items():
        for seed, value in enumerate(values):
            base = {"preset": "small", "task": task, "method": method, "variant": "default", "demonstrator": 0, "seed": seed,
                    "config_hash": f"{method}{seed}", "code_version": "synthetic", "stage": "policy"}
            for trial, offset in enumerate((-1.0, 1.0)):  # two PPO models around the seed's return
                score = (value + offset - DEMOS[0]) / (DEMOS[1] - DEMOS[0])
                rows += [{**base, "trial": trial, "metric": "return_mean", "value": value + offset},
                         {**base, "trial": trial, "metric": "normalized_score", "value": score}]
    return rows


@pytest.fixture
def calibrated_results(tmp_path):
    upsert(table_path(tmp_path, "small"), pd.DataFrame(_rows(RETURNS), columns=list(RUN_COLUMNS)), RUN_KEY, RUN_COLUMNS)
    return tmp_path


def test_calibrated_score_is_relative_to_the_oracle_and_the_random_reward():
    scores = calibrated_scores(pd.DataFrame(_rows(RETURNS))).set_index(["method", "seed"])["calibrated"]
    np.testing.assert_allclose(scores.loc["genil"].to_numpy(), [0.25, 0.5, 0.75])
    np.testing.assert_allclose(scores.loc["trex"].to_numpy(), [0.1, 0.1, 0.1])
    np.testing.assert_allclose(scores.loc["oracle"].to_numpy(), 1.0)
    np.testing.assert_allclose(scores.loc["random_reward"].to_numpy(), 0.0)


def test_calibration_is_per_demonstrator_where_the_table_has_one():
    """Two demonstrators with different oracle returns: each unit is calibrated by its own demonstrator's rows."""
    frames = []
    for demonstrator, scale, shift in (("A", 1.0, 0.0), ("B", 0.1, 100.0)):
        returns = {m: [shift + scale * v for v in values] for m, values in RETURNS.items()}
        frames.append(pd.DataFrame(_rows(returns)).assign(demonstrator=demonstrator))
    scores = calibrated_scores(pd.concat(frames, ignore_index=True))
    assert set(scores.columns) >= {"demonstrator", "seed", "calibrated"} and len(scores) == 2 * 4 * 3
    genil = scores[scores["method"] == "genil"].sort_values(["demonstrator", "seed"])
    np.testing.assert_allclose(genil["calibrated"].to_numpy(), [0.25, 0.5, 0.75] * 2)


def test_missing_calibration_rows_give_no_calibrated_score():
    scores = calibrated_scores(pd.DataFrame(_rows({"genil": RETURNS["genil"], "oracle": RETURNS["oracle"]})))
    assert scores["calibrated"].isna().all()


def test_leaderboard_shows_calibration_apart_and_never_ranks_it(calibrated_results, markdown_tables):
    text = write_leaderboard(calibrated_results, "small")
    section = text.split("### halfcheetah", 1)[1]
    ranked, calibration = markdown_tables(section)[:2]
    assert ranked[0][:5] == ["rank", "method", "mean score", "95% CI", "IQM calibrated"]
    assert [r[:2] for r in ranked[1:]] == [["1", "`genil`"], ["2", "`trex`"]]
    assert [r[4] for r in ranked[1:]] == ["0.500", "0.100"]
    assert "Calibration (reference policies" in section
    assert [r[0] for r in calibration[1:]] == ["`oracle`", "`random_reward`"]
    assert [r[3] for r in calibration[1:]] == ["1.000", "0.000"]
    aggregate = markdown_tables(text.split("### Aggregate across tasks", 1)[1].split("### halfcheetah")[0])[0]
    assert [r[1] for r in aggregate[1:]] == ["`genil`", "`trex`"]


def test_leaderboard_says_when_calibration_rows_are_missing(tmp_path):
    rows = pd.DataFrame(_rows({"genil": RETURNS["genil"]}), columns=list(RUN_COLUMNS))
    upsert(table_path(tmp_path, "small"), rows, RUN_KEY, RUN_COLUMNS)
    text = write_leaderboard(tmp_path, "small")
    assert "No `oracle` or `random_reward` calibration rows for this task" in text


def test_table1_puts_calibration_in_its_own_block_with_both_normalisations(calibrated_results, tmp_path,
                                                                         markdown_tables):
    out = tmp_path / "figures"
    assert figures_main(["table1", "--preset", "small", "--results-dir", str(calibrated_results), "--out", str(out)]) == 0
    text = (out / "table1_small.md").read_text()
    measured, _, calibration, normalised = markdown_tables(text.split("## Published numbers")[0])
    assert [c for c in measured[0] if c.endswith("Avg")] == ["GenIL Avg", "T-REX Avg"]
    assert measured[1][1] == "**500.0**", "the best method is bold; the oracle is not a competitor"
    assert [c for c in calibration[0] if c.endswith("Avg")] == ["Oracle Avg", "Random reward Avg"]
    assert calibration[1][1:4] == ["1000.0", "—", "1"], "one demonstrator: a mean, no spread, n = 1"
    assert normalised[0] == ["Task", "GenIL score", "GenIL calibrated", "T-REX score", "T-REX calibrated"]
    assert normalised[1] == ["HalfCheetah", "1.00", "0.50", "0.20", "0.10"]
    assert "oracle" not in (out / "table1_small.tex").read_text().lower()
