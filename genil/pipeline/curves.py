"""Over-optimisation curves: PPO's training episodes, their learned and true returns, as a tidy table.

``results/<preset>/ppo_curves.parquet`` (+ ``.csv``) has one row per finished
training episode of every PPO model (the ``curve_<k>.json`` files of the run
directories, see :class:`genil.pipeline.rl.EpisodeCurve`): the run's identity, the
model, the episode's index, the PPO ``update`` count and ``env_step`` when it
ended, its ``length``, ``learned_return`` (unscaled learned reward summed
over the episode; NaN for the ``oracle``, which trains on the true reward) and
``true_return`` (the ``Monitor``'s). Figure 5 is drawn from it. Reward
hacking shows as learned return up, true return down.
"""

from __future__ import annotations

import json
from collections.abc import Iterable
from pathlib import Path

import numpy as np
import pandas as pd

from genil.infra.results import RUN_IDENTITY

CURVE_COLUMNS = (*RUN_IDENTITY, "model", "episode", "update", "env_step", "length", "learned_return", "true_return")
CURVE_KEY = (*RUN_IDENTITY, "model", "episode")
CURVES_FILE = "ppo_curves.parquet"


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
