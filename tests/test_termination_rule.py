"""The committed rule for Hopper's snippets.termination (ablations/termination_rule.py), applied to made-up rows."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from ablations import termination_rule as rule
from genil.infra.errors import DataError
from genil.infra.results import RUN_COLUMNS, RUN_KEY, table_path, upsert


def _arm(scores, levels=None, fallen=None) -> pd.DataFrame:
    index = pd.MultiIndex.from_product([rule.METHODS, rule.DEMONSTRATORS], names=["method", "demonstrator"])
    return pd.DataFrame({"normalized_score": scores, "ppo_reward_per_step": levels if levels is not None else np.nan,
                         "probe_fallen_vs_good": fallen if fallen is not None else np.nan}, index=index)


CUT = _arm([5.8, 6.0, 1.75, -0.49, 1.09, -1.93, 2.17, 4.39, 1.2, -0.51])  # median 1.475, 3 collapsed


@pytest.mark.parametrize(("scores", "levels", "fallen", "choice", "said"), [
    ([2.0] * 8 + [-1, -1], [0.5] * 10, [0.2] * 10, "absorbing", "met"),           # 2 collapsed, median 2
    ([2.0] * 6 + [-1] * 4, [0.5] * 10, [0.2] * 10, "cut", "absorbing 4 vs cut 3"),  # more collapses
    ([1.2] * 10, [0.5] * 10, [0.2] * 10, "cut", "needed at least 1.225"),           # median too low
    ([2.0] * 10, [0.5] * 7 + [-0.1] * 3, [0.2] * 10, "cut", "> 0 in 7 of 10"),     # level not learned
    ([2.0] * 10, [0.5] * 10, [0.2] * 7 + [1.5] * 3, "cut", "in 7 of 10"),           # pays for lying down
])
def test_the_rule_adopts_absorbing_only_when_every_step_holds(scores, levels, fallen, choice, said):
    got, lines = rule.decide(_arm(scores, levels, fallen), CUT)
    assert got == choice and said in " ".join(lines)


def _rows(results, variant, scores, levels=None, fallen=None):
    rows = []
    for (method, demonstrator), score, level, probe in zip(
            pd.MultiIndex.from_product([rule.METHODS, rule.DEMONSTRATORS]), scores,
            levels or [None] * 10, fallen or [None] * 10, strict=True):
        base = {"preset": "small", "task": "hopper", "method": method, "variant": variant, "demonstrator": demonstrator,
                "seed": 0, "config_hash": f"{variant}{method}{demonstrator}", "code_version": "synthetic", "trial": 0}
        rows.append({**base, "stage": "policy", "metric": "normalized_score", "value": score})
        if level is not None:
            rows += [{**base, "stage": "policy", "metric": "ppo_reward_per_step", "value": level},
                     {**base, "stage": "extrapolation", "metric": "probe_fallen_vs_good", "value": probe}]
    upsert(table_path(results, "small"), pd.DataFrame(rows, columns=list(RUN_COLUMNS)), RUN_KEY, RUN_COLUMNS)


def test_the_decision_is_written_from_the_two_tables(tmp_path):
    tuning, first = tmp_path / "tuning", tmp_path / "first"
    _rows(first, "default", list(CUT["normalized_score"]))
    with pytest.raises(DataError, match="lacks the snippets.termination=absorbing policy rows of genil 5"):
        rule.write_decision(tuning.parent / "first", first)  # the tuning table has no absorbing rows
    _rows(tuning, rule.ABSORBING, [2.0] * 8 + [-1, -1], [0.5] * 10, [0.2] * 10)
    text = rule.write_decision(tuning, first)
    assert "**Choice: `absorbing`.**" in text and (tuning / "small" / rule.REPORT).read_text() == text
    assert "| genil | 5 | 2.000 | 0.500 | 0.200 | 5.800 | nan | nan |" in text
