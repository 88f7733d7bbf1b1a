"""Over-optimisation curves: PPO's training episodes, their learned and true returns, stored once per curve.

Every finished training episode of every PPO model (the ``curve_<k>.json``
files of the run directories, see :class:`genil.rl.policy_training.EpisodeCurve`)
has the PPO ``update`` count and ``env_step`` when it ended, its ``length``,
``learned_return`` (unscaled learned reward summed over the episode; NaN for
the ``oracle``, which trains on the true reward) and ``true_return`` (the
``Monitor``'s). Runs whose PPO inputs are identical share one trained model
(the calibration rows: one PPO run per seed, copied to every demonstrator), so
a curve is stored once under its content key:

* ``results/<preset>/ppo_curves.parquet``: ``curve_key``, ``episode`` and the episode's columns;
* ``results/<preset>/ppo_curve_runs.parquet``: the run identity and ``model`` -> ``curve_key``.

:func:`load_curves` joins them back to one row per (run, model, episode)
(:data:`CURVE_COLUMNS`); Figure 5 is drawn from it. Reward hacking shows as
learned return up, true return down.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Iterable
from pathlib import Path

import numpy as np
import pandas as pd

from genil.infra.errors import DataError
from genil.infra.results import RUN_IDENTITY, read_table, table_path, upsert

EPISODE_COLUMNS = ("update", "env_step", "length", "learned_return", "true_return")
CURVE_COLUMNS = (*RUN_IDENTITY, "model", "episode", *EPISODE_COLUMNS)
"""One row per (run, model, episode): what :func:`load_curves` returns."""
CURVE_KEY = (*RUN_IDENTITY, "model", "episode")
STORED_COLUMNS, STORED_KEY = ("curve_key", "episode", *EPISODE_COLUMNS), ("curve_key", "episode")
MAP_COLUMNS, MAP_KEY = (*RUN_IDENTITY, "model", "curve_key"), (*RUN_IDENTITY, "model")
CURVES_FILE = "ppo_curves.parquet"
CURVE_MAP_FILE = "ppo_curve_runs.parquet"
# Delta-coded counters and byte-split floats: the curve table is the largest committed one.
PARQUET_OPTIONS = {"compression": "zstd", "compression_level": 19, "use_dictionary": ["curve_key"],
                   "column_encoding": {"episode": "DELTA_BINARY_PACKED", "update": "DELTA_BINARY_PACKED",
                                       "env_step": "DELTA_BINARY_PACKED", "length": "DELTA_BINARY_PACKED",
                                       "learned_return": "BYTE_STREAM_SPLIT", "true_return": "BYTE_STREAM_SPLIT"}}


def read_curve(directory: Path, model: int) -> list[dict] | None:
    """The episodes of ``curve_<model>.json`` in a run directory; None when absent or unreadable
    (runs made before curves were logged have none, and none are made up for them)."""
    try:
        return json.loads((Path(directory) / f"curve_{model}.json").read_text())
    except (OSError, json.JSONDecodeError):
        return None


def curve_rows(identity: dict, directory: Path, models: Iterable[int]) -> pd.DataFrame:
    """Tidy curve rows of the PPO ``models`` of one run; ``identity`` holds the :data:`RUN_IDENTITY` columns."""
    rows = []
    for model in models:
        for episode, record in enumerate(read_curve(directory, model) or []):
            learned = record["learned_return"]
            rows.append({**identity, "model": model, "episode": episode, "update": record["update"],
                         "env_step": record["env_step"], "length": record["length"],
                         "learned_return": np.nan if learned is None else float(learned),
                         "true_return": float(record["true_return"])})
    return pd.DataFrame(rows, columns=list(CURVE_COLUMNS))


def curve_key(episodes: pd.DataFrame) -> str:
    """Content key of one model's curve: sha256 of its :data:`EPISODE_COLUMNS` as float64, episodes in order."""
    return hashlib.sha256(episodes[list(EPISODE_COLUMNS)].to_numpy(np.float64).tobytes()).hexdigest()[:16]


def split_curves(long: pd.DataFrame) -> tuple[pd.DataFrame, pd.DataFrame]:
    """Rows of :data:`CURVE_COLUMNS` (one per run, model and episode) as the stored curves (one copy per
    ``curve_key``) and the map from (run, model) to its key."""
    long = long.sort_values(list(CURVE_KEY), kind="stable")
    keys = {model: curve_key(group) for model, group in long.groupby(list(MAP_KEY), sort=False)}
    mapping = pd.DataFrame([(*model, key) for model, key in keys.items()], columns=list(MAP_COLUMNS))
    keyed = long.assign(curve_key=[keys[tuple(r)] for r in long[list(MAP_KEY)].itertuples(index=False)])
    stored = keyed.drop_duplicates(list(STORED_KEY))[list(STORED_COLUMNS)]
    return stored, mapping


def record_curves(results_dir: Path, preset: str, long: pd.DataFrame) -> None:
    """Add curve rows (:data:`CURVE_COLUMNS`) to the preset's curve tables: the curves first, then the map."""
    stored, mapping = split_curves(long)
    upsert(table_path(results_dir, preset, CURVES_FILE), stored, STORED_KEY, STORED_COLUMNS, PARQUET_OPTIONS)
    upsert(table_path(results_dir, preset, CURVE_MAP_FILE), mapping, MAP_KEY, MAP_COLUMNS)


def load_curves(results_dir: Path, preset: str) -> pd.DataFrame:
    """The preset's curves as one row per (run, model, episode) (:data:`CURVE_COLUMNS`); an empty frame when
    none are recorded; a map naming a curve the curve table lacks is a :class:`DataError`."""
    stored = read_table(table_path(results_dir, preset, CURVES_FILE), STORED_COLUMNS, STORED_KEY)
    mapping = read_table(table_path(results_dir, preset, CURVE_MAP_FILE), MAP_COLUMNS, MAP_KEY)
    lost = sorted(set(mapping["curve_key"]) - set(stored["curve_key"]))
    if lost:
        raise DataError(f"{table_path(results_dir, preset, CURVE_MAP_FILE)} names {len(lost)} curve(s) that "
                        f"{CURVES_FILE} lacks (e.g. {lost[0]}); restore both tables from version control together")
    joined = mapping.merge(stored, on="curve_key", how="inner", validate="many_to_many")
    return joined[list(CURVE_COLUMNS)].sort_values(list(CURVE_KEY), kind="stable").reset_index(drop=True)
