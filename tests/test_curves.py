"""PPO curves are stored once per content key and joined back to every run and model that trained them."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from genil.infra.errors import DataError
from genil.infra.results import table_path
from genil.rl.curves import CURVE_COLUMNS, CURVE_KEY, CURVE_MAP_FILE, CURVES_FILE, load_curves, record_curves


def _curves(demonstrators, offset: float = 0.0) -> pd.DataFrame:
    """One model per run, three episodes; the same curve on every demonstrator unless ``offset`` differs."""
    rows = []
    for d in demonstrators:
        run = {"preset": "small", "task": "hopper", "method": "oracle", "variant": "default", "demonstrator": d,
               "seed": 0, "config_hash": "c0", "model": 0}
        rows += [{**run, "episode": e, "update": e // 2, "env_step": 100 * (e + 1), "length": 20 + e,
                  "learned_return": np.nan, "true_return": 10.0 * e + offset * (d + 1)} for e in range(3)]
    return pd.DataFrame(rows, columns=list(CURVE_COLUMNS))


def test_runs_that_trained_one_ppo_run_share_one_stored_curve(tmp_path):
    shared, own = _curves(range(20)), _curves([0, 1], offset=1.0).assign(method="genil", config_hash="g")
    record_curves(tmp_path, "small", shared)
    record_curves(tmp_path, "small", own)
    stored = pd.read_parquet(table_path(tmp_path, "small", CURVES_FILE))
    mapping = pd.read_parquet(table_path(tmp_path, "small", CURVE_MAP_FILE))
    assert stored["curve_key"].nunique() == 1 + 2  # the oracle's one curve; genil's two differ by demonstrator
    assert len(stored) == 3 * 3 and len(mapping) == 20 + 2
    expected = pd.concat([shared, own]).sort_values(list(CURVE_KEY), kind="stable").reset_index(drop=True)
    pd.testing.assert_frame_equal(load_curves(tmp_path, "small"), expected, check_dtype=False)


def test_no_curves_is_an_empty_frame_and_a_lost_curve_an_error(tmp_path):
    assert load_curves(tmp_path, "small").empty
    record_curves(tmp_path, "small", _curves([0]))
    table_path(tmp_path, "small", CURVES_FILE).unlink()
    table_path(tmp_path, "small", CURVES_FILE).with_suffix(".csv").unlink()
    with pytest.raises(DataError, match="names 1 curve\\(s\\) that ppo_curves.parquet lacks"):
        load_curves(tmp_path, "small")
