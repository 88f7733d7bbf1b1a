"""The committed rule that sets the Atari demonstrators' budget, applied to its pilots."""

from __future__ import annotations

from pathlib import Path

import pandas as pd
import pytest

from ablations import atari_budget
from ablations.atari_budget import decide, smoothed, write_decision

ROOT = Path(__file__).resolve().parent.parent
RESULTS = ROOT / "results" / "atari_budget"


def _curve(values) -> pd.Series:
    return pd.Series(values, index=range(0, 10 * len(values), 10), dtype=float)


def test_smoothing_is_the_mean_of_each_checkpoint_and_its_neighbours():
    assert smoothed(_curve([0, 3, 6, 0])).tolist() == [1.5, 3.0, 3.0, 3.0]


def test_breakouts_pilot_gives_the_budget_the_rule_states_by_hand():
    # Breakout's pilot: s0 = 1, s_max = 14.67 at update 140 (returns 7, 12 and 25 around it), so 0.8 of the rise
    # (11.93) is first reached at 140: U = 140, bad nearest 14 -> 10, good nearest 49 -> 50.
    curve = atari_budget.pilot_curve(atari_budget.demonstrator_table.load(RESULTS, "small"), "breakout")
    budget = decide(curve)
    assert (budget.updates, budget.bad, budget.good) == (140, 10, 50)
    assert budget.unseen() == (0, 20, 30, 40, 60, 70, 80, 90, 100, 110, 120, 130, 140)


def test_a_flat_pilot_gets_no_demonstrators_and_an_early_rise_at_least_60_updates():
    flat = decide(_curve([100.0] * 31))
    assert flat.updates is None and "does not learn" in flat.lines[-1]
    early = decide(_curve([0, 10] + [10] * 29))  # reaches 80 % of its rise by update 10
    assert (early.updates, early.bad, early.good) == (60, 10, 20)


def test_the_committed_decision_is_what_the_rule_writes_from_the_committed_pilots(tmp_path):
    committed = (RESULTS / "small" / atari_budget.REPORT).read_text()
    copy = tmp_path / "atari_budget"
    (copy / "small").mkdir(parents=True)
    (copy / "small" / "demonstrators.parquet").write_bytes((RESULTS / "small" / "demonstrators.parquet").read_bytes())
    text = write_decision(copy)
    assert text.replace(str(copy), "results/atari_budget") == committed


def test_a_pilot_with_missing_checkpoints_is_one_clear_error():
    table = atari_budget.demonstrator_table.load(RESULTS, "small")
    cut = table[~((table["task"] == "breakout") & (table["checkpoint"] == 150))]
    with pytest.raises(atari_budget.DataError, match="not every 10th update of 300"):
        atari_budget.pilot_curve(cut, "breakout")


@pytest.mark.parametrize("game", atari_budget.GAMES)
def test_the_small_preset_trains_each_game_for_the_budget_its_pilot_decided(game):
    from genil.configuration.presets import ATARI_TUNING
    from genil.infra.errors import ConfigError
    from genil.methods.registry import preset

    curve = atari_budget.pilot_curve(atari_budget.demonstrator_table.load(RESULTS, "small"), game)
    budget = None if curve is None else decide(curve)
    if budget is None or budget.updates is None:
        assert game not in ATARI_TUNING, "a budget no pilot decided"
        with pytest.raises(ConfigError, match=f"Atari task '{game}' has no small preset"):
            preset("small", game)
        return
    demos = preset("small", game).demos
    assert (demos.updates, demos.bad_checkpoint, demos.good_checkpoint, demos.checkpoint_every) == (
        budget.updates, budget.bad, budget.good, atari_budget.EVERY)
    assert demos.unseen_checkpoints == budget.unseen()
    assert demos.min_room_above_good == 1.3 and demos.ppo.channels_last
