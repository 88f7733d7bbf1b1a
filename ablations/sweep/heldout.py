"""The held-out check: a study's best configuration and the preset default, re-run on fresh seeds."""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np
import optuna
from optuna.trial import TrialState

from ablations.sweep.objective import Evaluator, SweepContext
from ablations.sweep.space import variant_name
from genil.infra.errors import ConfigError
from genil.infra.progress import Log
from genil.runs.run_spec import RunSpec

HELDOUT_SEED_BASE = 1000
DEFAULT_HELDOUT_SEEDS = 5


def heldout_seeds(n: int) -> list[int]:
    return [HELDOUT_SEED_BASE + i for i in range(n)]


def seed_range(seeds: Sequence[int]) -> str:
    return str(seeds[0]) if len(seeds) == 1 else f"{seeds[0]}..{seeds[-1]}"


def format_value(value: float | None, digits: int = 3) -> str:
    return "n/a" if value is None or (isinstance(value, float) and not math.isfinite(value)) else f"{value:.{digits}f}"


def _safe_evaluate(evaluate: Evaluator, spec: RunSpec, log: Log) -> float | None:
    try:
        value = evaluate(spec)
    except ConfigError as error:
        log(f"held-out {spec.label()}: {error}")
        return None
    return value if math.isfinite(value) else None


def heldout_check(study: optuna.Study, ctx: SweepContext, n_seeds: int | None, log: Log) -> dict | None:
    """Re-run the best trial's configuration (and the preset default) on fresh seeds; stored on the study.

    ``n_seeds=None``: keep a stored check of the current best trial whatever
    its size, else run :data:`DEFAULT_HELDOUT_SEEDS`.
    """
    if n_seeds == 0 or not study.get_trials(deepcopy=False, states=(TrialState.COMPLETE,)):
        return None
    best = study.best_trial
    stored = study.user_attrs.get("heldout")
    if stored and stored.get("trial") == best.number and (n_seeds is None or stored.get("seeds") == heldout_seeds(n_seeds)):
        return stored
    seeds = heldout_seeds(DEFAULT_HELDOUT_SEEDS if n_seeds is None else n_seeds)
    log(f"sweep {ctx.task}: held-out check of trial {best.number} on seeds {seed_range(seeds)}")
    result: dict[str, Any] = {"trial": best.number, "seeds": seeds, "tuned_value": best.value,
                              "params": best.params, "overrides": best.user_attrs.get("overrides", [])}
    for label, overrides in (("best", tuple(result["overrides"])), ("default", tuple(ctx.base_overrides))):
        values = [_safe_evaluate(ctx.evaluate, ctx.spec(seed, overrides, variant_name(overrides)), log)
                  for seed in seeds]
        finite = [v for v in values if v is not None]
        result[f"{label}_values"] = values
        result[f"{label}_mean"] = float(np.mean(finite)) if finite else None
        result[f"{label}_std"] = float(np.std(finite, ddof=1)) if len(finite) > 1 else None
        result[f"{label}_failed"] = len(values) - len(finite)
    study.set_user_attr("heldout", result)
    log(f"sweep {ctx.task}: held-out {ctx.objective} of the best config {format_value(result['best_mean'])} "
        f"(tuned {best.value:.4f}), preset default {format_value(result['default_mean'])}")
    return result
