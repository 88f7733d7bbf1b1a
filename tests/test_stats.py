"""Tests for genil.estimators.stats and genil.estimators.significance: tests, effect sizes, bootstrap intervals, verdicts."""

from __future__ import annotations

import math

import numpy as np
import pandas as pd
import pytest

from genil.estimators.significance import compare_by_task, compare_samples, holm_correct, verdict
from genil.estimators.stats import (
    bootstrap_ci,
    cliffs_delta,
    cohens_d,
    iqm,
    probability_of_improvement,
    stratified_bootstrap_ci,
    stratified_probability_of_improvement,
)
from genil.infra.errors import ConfigError, DataError


@pytest.fixture
def draw() -> np.ndarray:
    return np.random.default_rng(0).normal(size=10)


def separated(n: int = 10, shift: float = 5.0) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(1)
    return rng.normal(shift, 1.0, size=n), rng.normal(0.0, 1.0, size=n)


def test_iqm_trims_a_quarter_each_side() -> None:
    assert iqm([1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 100.0]) == pytest.approx(4.5)
    assert iqm(np.array([[1.0, 2.0, 3.0, 400.0]]), axis=-1) == pytest.approx([2.5])


def test_identical_samples_give_no_difference(draw: np.ndarray) -> None:
    r = compare_samples(draw, draw.copy(), seed=0)
    assert r["mean_diff"] == 0.0
    assert r["welch_p"] == pytest.approx(1.0)
    assert r["mannwhitney_p"] == pytest.approx(1.0)
    assert r["cohens_d"] == 0.0 and r["cliffs_delta"] == 0.0
    assert r["prob_improvement"] == 0.5
    assert r["diff_ci_low"] <= 0.0 <= r["diff_ci_high"]


def test_separated_samples_are_significant() -> None:
    a, b = separated()
    r = compare_samples(a, b, seed=0)
    assert r["welch_p"] < 0.01 and r["mannwhitney_p"] < 0.01
    assert r["diff_ci_low"] <= r["mean_diff"] <= r["diff_ci_high"]
    assert r["diff_ci_low"] > 0
    assert r["n_a"] == 10 and r["n_b"] == 10
    assert r["cliffs_delta"] == 1.0 and r["prob_improvement"] == 1.0
    assert r["cohens_d"] > 3


def test_compare_samples_keys() -> None:
    a, b = separated()
    assert set(compare_samples(a, b, seed=0)) == {
        "n_a",
        "n_b",
        "mean_a",
        "mean_b",
        "mean_diff",
        "diff_ci_low",
        "diff_ci_high",
        "welch_t",
        "welch_p",
        "mannwhitney_u",
        "mannwhitney_p",
        "cohens_d",
        "cliffs_delta",
        "prob_improvement",
    }


def test_compare_samples_degenerate_is_nan_not_error() -> None:
    r = compare_samples([1.0], [2.0, 3.0], seed=0)
    assert math.isnan(r["welch_p"]) and math.isnan(r["diff_ci_low"])
    const = compare_samples([1.0, 1.0, 1.0], [2.0, 2.0, 2.0], seed=0)
    assert math.isnan(const["welch_p"]) and math.isnan(const["cohens_d"])
    assert const["diff_ci_low"] == const["diff_ci_high"] == -1.0


def test_nan_scores_are_rejected() -> None:
    with pytest.raises(DataError, match="NaN"):
        compare_samples([1.0, float("nan")], [1.0, 2.0], seed=0)


def test_bootstrap_ci_contains_estimate_and_is_seeded(draw: np.ndarray) -> None:
    low, high = bootstrap_ci(draw, seed=3)
    assert low <= draw.mean() <= high
    assert bootstrap_ci(draw, seed=3) == (low, high)
    assert bootstrap_ci(draw, seed=4) != (low, high)
    bca = bootstrap_ci(draw, iqm, method="BCa", seed=3)
    assert bca[0] <= iqm(draw) <= bca[1]


def test_bootstrap_ci_degenerate_data() -> None:
    assert all(math.isnan(v) for v in bootstrap_ci([2.0], seed=0))
    assert bootstrap_ci([2.0, 2.0, 2.0], seed=0) == (2.0, 2.0)
    with pytest.raises(ConfigError):
        bootstrap_ci([1.0, 2.0], confidence=1.5, seed=0)


def test_compare_samples_same_seed_same_ci() -> None:
    a, b = separated(shift=0.5)
    first, again = compare_samples(a, b, seed=7), compare_samples(a, b, seed=7)
    other = compare_samples(a, b, seed=8)
    assert (first["diff_ci_low"], first["diff_ci_high"]) == (again["diff_ci_low"], again["diff_ci_high"])
    assert (first["diff_ci_low"], first["diff_ci_high"]) != (other["diff_ci_low"], other["diff_ci_high"])


def test_stratified_bootstrap_resamples_within_tasks() -> None:
    rng = np.random.default_rng(5)
    scores = {"hopper": rng.normal(0.0, 1.0, size=8), "cheetah": rng.normal(10.0, 1.0, size=8)}
    est, low, high = stratified_bootstrap_ci(scores, np.mean, seed=0)
    assert est == pytest.approx(np.mean(np.concatenate(list(scores.values()))))
    assert low <= est <= high
    # Stratified: each replicate keeps 8 runs per task, so the 10-point task gap
    # adds no variance; an unstratified bootstrap of the pool would be ~5x wider.
    assert high - low < 1.5
    assert stratified_bootstrap_ci(scores, np.mean, seed=0) == (est, low, high)
    reordered = {"cheetah": scores["cheetah"], "hopper": scores["hopper"]}
    assert stratified_bootstrap_ci(reordered, np.mean, seed=0) == (est, low, high)
    assert stratified_bootstrap_ci(scores, np.mean, seed=1) != (est, low, high)
    iqm_est, iqm_low, iqm_high = stratified_bootstrap_ci(scores, seed=0)
    assert iqm_low <= iqm_est <= iqm_high
    with pytest.raises(DataError, match="no runs"):
        stratified_bootstrap_ci({"hopper": []}, seed=0)


def test_probability_of_improvement_and_cliffs_delta() -> None:
    assert probability_of_improvement([3.0, 4.0], [1.0, 2.0]) == 1.0
    assert probability_of_improvement([1.0, 2.0], [3.0, 4.0]) == 0.0
    assert probability_of_improvement([1.0, 2.0], [1.0, 2.0]) == 0.5
    assert probability_of_improvement([2.0], [1.0, 2.0, 3.0]) == pytest.approx(0.5)
    assert cliffs_delta([3.0, 4.0], [1.0, 2.0]) == 1.0
    assert cliffs_delta([1.0, 2.0], [3.0, 4.0]) == -1.0
    assert math.isnan(probability_of_improvement([], [1.0]))


def test_stratified_probability_of_improvement() -> None:
    a = {"t1": np.array([5.0, 6.0, 7.0]), "t2": np.array([1.0, 2.0, 3.0])}
    b = {"t1": np.array([1.0, 2.0, 3.0]), "t2": np.array([1.0, 2.0, 3.0])}
    est, low, high = stratified_probability_of_improvement(a, b, seed=0)
    assert est == pytest.approx(0.75)  # mean of 1.0 (t1) and 0.5 (t2)
    assert low <= est <= high
    assert stratified_probability_of_improvement(a, b, seed=0) == (est, low, high)
    with pytest.raises(DataError, match="same tasks"):
        stratified_probability_of_improvement(a, {"t1": b["t1"]}, seed=0)


def test_cohens_d_pooled_sd() -> None:
    a, b = np.array([1.0, 2.0, 3.0]), np.array([3.0, 4.0, 5.0])
    assert cohens_d(a, b) == pytest.approx(-2.0)  # pooled SD 1
    assert math.isnan(cohens_d([1.0], [2.0]))
    assert math.isnan(cohens_d([1.0, 1.0], [1.0, 1.0]))


def test_holm_matches_hand_computation() -> None:
    # sorted 0.01, 0.03, 0.04 -> 3*0.01, max(0.03, 2*0.03), max(0.06, 1*0.04)
    got = holm_correct([0.01, 0.04, 0.03, float("nan")])
    np.testing.assert_allclose(got[:3], [0.03, 0.06, 0.06])
    assert math.isnan(got[3])
    np.testing.assert_allclose(holm_correct([0.9, 0.2]), [0.9, 0.4])  # 2*0.2, max(0.4, 0.9)
    assert all(math.isnan(v) for v in holm_correct([float("nan")]))
    with pytest.raises(DataError):
        holm_correct([1.5])


def test_verdict_texts() -> None:
    a, b = separated(n=3)
    assert verdict(compare_samples(a, b, seed=0)) == "not enough units (n_a=3, n_b=3; need ≥ 5 per method)"
    a, b = separated()
    better = compare_samples(a, b, seed=0)
    assert verdict(better).startswith("A better than B (welch_p=")
    assert verdict(compare_samples(b, a, seed=0), name_a="GenIL", name_b="T-REX").startswith("T-REX better than GenIL")
    assert verdict({**better, "p_holm": 0.2}) == "no significant difference (p_holm=0.2)"
    draw = np.random.default_rng(0).normal(size=10)
    assert verdict(compare_samples(draw, draw, seed=0)).startswith("no significant difference")


def tidy(seeds: int = 6) -> pd.DataFrame:
    """genil clearly beats trex on the MuJoCo tasks; on Breakout both have the same scores."""
    rng = np.random.default_rng(11)
    rows = []
    for task, scale, gap in (("HalfCheetah", 1000.0, 3.0), ("Hopper", 100.0, 3.0), ("Breakout", 10.0, 0.0)):
        trex = rng.normal(size=seeds)
        genil = rng.normal(size=seeds) + gap if gap else rng.permutation(trex)
        scores = {"genil": scale * genil, "trex": scale * trex}
        for method, values in scores.items():
            rows += [{"task": task, "method": method, "seed": s, "value": v} for s, v in enumerate(values)]
    return pd.DataFrame(rows)


def test_compare_by_task_rows_holm_and_verdicts() -> None:
    df = tidy()
    out = compare_by_task(df, a="genil", b="trex", seed=0)
    assert out["task"].tolist() == ["Breakout", "HalfCheetah", "Hopper", "aggregate"]
    tasks = out.iloc[:3]
    np.testing.assert_allclose(tasks["p_holm"], holm_correct(tasks["welch_p"]))
    agg = out.iloc[3]
    assert agg["n_a"] == 18 and agg["p_holm"] == agg["welch_p"]
    assert agg["diff_ci_low"] <= agg["mean_diff"] <= agg["diff_ci_high"]
    verdicts = dict(zip(out["task"], out["verdict"], strict=True))
    assert verdicts["HalfCheetah"].startswith("genil better than trex")
    assert verdicts["Hopper"].startswith("genil better than trex")
    assert verdicts["Breakout"].startswith("no significant difference")
    assert verdicts["aggregate"].startswith("genil better than trex")
    assert out.equals(compare_by_task(df, a="genil", b="trex", seed=0))


def test_compare_by_task_row_independent_of_other_tasks() -> None:
    df = tidy()
    full = compare_by_task(df, a="genil", b="trex", seed=0).set_index("task")
    alone = compare_by_task(df[df["task"] == "Hopper"], a="genil", b="trex", seed=0).set_index("task")
    assert full.loc["Hopper", "diff_ci_low"] == alone.loc["Hopper", "diff_ci_low"]


def test_compare_by_task_few_seeds() -> None:
    out = compare_by_task(tidy(seeds=3), a="genil", b="trex", seed=0)
    assert out.iloc[0]["verdict"] == "not enough units (n_a=3, n_b=3; need ≥ 5 per method)"


def test_compare_by_task_errors_name_what_exists() -> None:
    df = tidy()
    with pytest.raises(DataError, match=r"drex.*methods present: \['genil', 'trex'\].*Breakout"):
        compare_by_task(df, a="genil", b="drex", seed=0)
    with pytest.raises(DataError, match="lacks"):
        compare_by_task(df[~((df.task == "Hopper") & (df.method == "trex"))], a="genil", b="trex", seed=0)
    with pytest.raises(DataError, match="column"):
        compare_by_task(df, a="genil", b="trex", metric_column="return", seed=0)
