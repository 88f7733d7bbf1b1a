"""One trial's objective: its configuration on the trial seeds, pruning, and the exact trial-limit guard."""

from __future__ import annotations

import contextlib
import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
import optuna
import pandas as pd
from optuna.trial import TrialState

from ablations.sweep.space import Param, params_to_overrides, sample_genil_params, space_to_dict, variant_name
from genil.infra.errors import ConfigError
from genil.infra.progress import Log
from genil.infra.studies import Heartbeat, mark_worker
from genil.runs.run_spec import RunSpec

METHOD = "genil"


class ObjectiveSpec(NamedTuple):
    """What an objective reads (the tidy rows of ``stage`` with ``metric``) and how the summary states it."""

    stage: str
    metric: str
    description: str


# ``extrapolation_common_length`` is the length-free one, for tasks whose episodes end on failure.
OBJECTIVE_SPECS = {
    "extrapolation": ObjectiveSpec(
        "extrapolation", "spearman", "Spearman correlation of learned vs true return on the unseen trajectories"),
    "extrapolation_common_length": ObjectiveSpec(
        "extrapolation", "spearman_common_length",
        "Spearman correlation of learned vs true return on the unseen trajectories, each cut to the shortest one's "
        "length (no frame count or per-step level can carry it)"),
    "policy": ObjectiveSpec(
        "policy", "normalized_score", "mean normalised true score of the PPO models trained on the learned reward"),
}
OBJECTIVES = tuple(OBJECTIVE_SPECS)
FINISHED = (TrialState.COMPLETE, TrialState.PRUNED)
LIVE = (*FINISHED, TrialState.RUNNING, TrialState.WAITING)  # the trials that hold a slot of the limit

Evaluator = Callable[[RunSpec], float]


def objective_value(rows: pd.DataFrame, objective: str) -> float:
    """The objective of one run from its tidy rows (NaN when the run produced none)."""
    stage, metric, _ = OBJECTIVE_SPECS[objective]
    values = pd.to_numeric(rows[(rows["stage"] == stage) & (rows["metric"] == metric)]["value"], errors="coerce")
    return float(values.mean()) if len(values) and values.notna().all() else float("nan")


def make_evaluator(objective: str, results_dir: Path, cache_dir: Path, command: str = "", quiet: bool = True) -> Evaluator:
    """The real evaluation: :func:`genil.runs.runner.execute` (cached by content) into ``<results-dir>/sweeps``."""
    from genil.runs.runner import execute

    stage = OBJECTIVE_SPECS[objective].stage

    def evaluate(spec: RunSpec) -> float:
        result = execute(spec, stage, results_dir=Path(results_dir) / "sweeps", cache_dir=cache_dir,
                         command=command, quiet=quiet)
        return objective_value(result.rows, objective)

    return evaluate


@dataclass
class SweepContext:
    """What a worker needs to run trials of one task's study."""

    task: str
    objective: str
    preset: str
    seeds: tuple[int, ...]
    space: dict[str, Param]
    evaluate: Evaluator
    base_overrides: tuple[str, ...] = ()
    sampler_seed: int = 0
    startup_trials: int = 10
    demonstrators: tuple[int, ...] = ()  # seed s learns from demonstrators[s mod len]; () = the preset's s mod n

    def spec(self, seed: int, overrides: tuple[str, ...], variant: str) -> RunSpec:
        """The run of one trial (or held-out) seed under ``overrides``."""
        demonstrator = self.demonstrators[seed % len(self.demonstrators)] if self.demonstrators else None
        return RunSpec(self.task, METHOD, seed, self.preset, overrides, variant, demonstrator)

    def study_identity(self) -> dict[str, Any]:
        """What a study is about; a loaded study must agree or the worker refuses to add to it."""
        identity = {"task": self.task, "objective": self.objective, "preset": self.preset, "method": METHOD,
                    "seeds": list(self.seeds), "space": space_to_dict(self.space),
                    "base_overrides": list(self.base_overrides)}
        if self.demonstrators:  # absent at the default, so the studies made before this field load unchanged
            identity["demonstrators"] = list(self.demonstrators)
        return identity


class _Prune(Exception):
    """This trial becomes PRUNED; the message is stored as its ``pruned_reason``."""


class SurplusTrial(Exception):
    """The trial lost the race for the last slot of the trial limit: it ends FAIL with ``surplus=True``, never run."""


def evaluate_trial(trial: optuna.Trial, ctx: SweepContext) -> float:
    """Sample the trial's configuration and run it on every trial seed; the mean objective.

    Reports the running mean after each seed, so the pruner can stop a
    hopeless trial; raises :class:`_Prune` for a pruned, rejected or NaN trial.
    """
    params = sample_genil_params(trial, ctx.space)
    overrides = tuple(ctx.base_overrides) + tuple(params_to_overrides(params))
    variant = variant_name(overrides)
    trial.set_user_attr("overrides", list(overrides))
    trial.set_user_attr("variant", variant)
    trial.set_user_attr("seeds", list(ctx.seeds))
    values: list[float] = []
    for step, seed in enumerate(ctx.seeds):
        spec = ctx.spec(seed, overrides, variant)
        try:
            value = ctx.evaluate(spec)
        except ConfigError as error:  # includes GeneticSelectionError: this configuration cannot run
            raise _Prune(f"seed {seed}: {type(error).__name__}: {error}") from None
        if not math.isfinite(value):
            raise _Prune(f"seed {seed}: objective {ctx.objective} is {value} (diverged or degenerate run)")
        values.append(value)
        mean = float(np.mean(values))
        trial.report(mean, step)
        if trial.should_prune():
            raise _Prune(f"median pruner after {len(values)} seed(s), running mean {mean:.4f}")
    return float(np.mean(values))


class TrialObjective:
    """The function :meth:`optuna.study.Study.optimize` calls for each trial of one worker.

    ``heartbeat``: seconds between this worker's own beats (:class:`genil.infra.studies.Heartbeat`),
    or None where the storage's Optuna heartbeat shows that the trial is alive.
    After a trial another worker failed as stale, :attr:`lost` holds its number; :attr:`current` is the
    number of the trial started last.
    """

    def __init__(self, ctx: SweepContext, n_trials: int, log: Log, heartbeat: float | None):
        self.ctx, self.n_trials, self.log, self.heartbeat = ctx, n_trials, log, heartbeat
        self.lost: int | None = None
        self.current: int | None = None  # the number of the trial this worker runs or ran last

    def __call__(self, trial: optuna.Trial) -> float:
        # Optuna only stops after a trial (MaxTrialsCallback): two workers can ask for the last slot at once.
        taken = [t for t in trial.study.get_trials(deepcopy=False, states=LIVE) if t.number < trial.number]
        if len(taken) >= self.n_trials:
            trial.set_user_attr("surplus", True)
            raise SurplusTrial(f"trial {trial.number}: the {self.n_trials} trial slots are taken by other workers")
        started = time.perf_counter()
        self.current = trial.number
        try:
            try:
                if self.heartbeat is None:
                    mark_worker(trial)
                beat = contextlib.nullcontext() if self.heartbeat is None else Heartbeat(trial, self.heartbeat, self.log)
                with beat:
                    value = evaluate_trial(trial, self.ctx)
            except _Prune as pruned:
                trial.set_user_attr("pruned_reason", str(pruned))
                trial.set_user_attr("elapsed_s", round(time.perf_counter() - started, 3))
                raise optuna.TrialPruned(str(pruned)) from None
            trial.set_user_attr("elapsed_s", round(time.perf_counter() - started, 3))
            return value
        except optuna.TrialPruned:
            raise
        except optuna.exceptions.UpdateFinishedTrialError:
            self.lost = trial.number
            raise
        except BaseException as error:
            with contextlib.suppress(Exception):  # the original error matters more
                trial.set_user_attr("fail_reason", f"{type(error).__name__}: {error}"[:500])
            raise
