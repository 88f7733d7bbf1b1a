"""One worker's loop over a task's study: the trial limit across workers, stale trials, progress lines.

Trials run through :meth:`optuna.study.Study.optimize`, so on an RDB storage
opened with a heartbeat Optuna itself beats for the running trial and fails
the stale trials of dead workers; on a journal (Optuna 5.1's journal backend
has no heartbeat) and in memory the worker beats itself and watches the
others (:class:`genil.infra.studies.StaleWatch`). Either way a stale trial's
parameters are queued again (Optuna's ``RetryHeartbeatStaleTrialCallback``).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from datetime import timedelta

import numpy as np
import optuna
from optuna.study import MaxTrialsCallback
from optuna.trial import FrozenTrial, TrialState

from ablations.sweep.objective import FINISHED, LIVE, SurplusTrial, SweepContext, TrialObjective
from ablations.sweep.space import format_params
from genil.infra.progress import Log
from genil.infra.studies import STALE_AFTER_BEATS, StaleCallback, StaleWatch, optuna_experimental


@dataclass
class WorkerReport:
    ran: int = 0  # trials this worker finished (COMPLETE or PRUNED)
    surplus: int = 0  # trials that lost the race for the last slot


def stale_retry(log: Log | None = None, grace: float = 0.0) -> StaleCallback:
    """Queue a stale trial's parameters again as a WAITING trial; with ``log``, say so (``grace``: its seconds)."""
    with optuna_experimental():
        retry = optuna.storages.RetryHeartbeatStaleTrialCallback()

    def on_stale(study: optuna.Study, trial: FrozenTrial) -> None:
        if log is not None:
            log(f"sweep study {study.study_name}: trial {trial.number} of worker {trial.user_attrs.get('worker')} has "
                f"had no heartbeat for {grace:g} s (worker died?); marked FAIL, its parameters are run again")
        retry(study, trial)

    return on_stale


def run_worker(study: optuna.Study, ctx: SweepContext, n_trials: int, log: Log, *, heartbeat: float = 30.0,
               storage_beats: bool = False, poll: float | None = None) -> WorkerReport:
    """Run trials of ``study`` until ``n_trials`` are finished (COMPLETE or PRUNED) across all workers.

    ``storage_beats``: the storage is an RDB opened with
    ``genil.infra.studies.resolve_storage(url, heartbeat=heartbeat, on_stale=stale_retry(...))``,
    whose Optuna heartbeat shows which trials are alive; otherwise this worker
    beats every ``heartbeat`` seconds itself. A worker whose last slots are
    taken by other workers' running trials waits (checking every ``poll``
    seconds), so that it can take over a slot if one of them dies.
    """
    poll = min(max(heartbeat, 0.1), 5.0) if poll is None else poll
    watch = None if storage_beats else StaleWatch(STALE_AFTER_BEATS * heartbeat, log, f"sweep {ctx.task}", stale_retry())
    objective = TrialObjective(ctx, n_trials, log, None if storage_beats else heartbeat)
    report = WorkerReport()

    def check_stale() -> None:
        with optuna_experimental():
            optuna.storages.fail_stale_trials(study)  # a no-op where Optuna does not beat
        if watch is not None:
            watch.check(study)

    def finished(study: optuna.Study, trial: FrozenTrial) -> None:
        if trial.state == TrialState.FAIL:  # caught, so a surplus trial: any other failure stops the worker
            report.surplus += 1
        else:
            report.ran += 1
            _log_trial(study, ctx, trial, n_trials, log)

    # Optuna's own count includes the running trials, so that a worker never asks past the limit
    # while other workers run the last slots; TrialObjective settles the race for the last slot.
    callbacks = [finished, MaxTrialsCallback(n_trials, states=(*FINISHED, TrialState.RUNNING))]
    if watch is not None:  # where Optuna beats, it fails the stale trials itself before each trial
        callbacks.insert(1, lambda study, trial: watch.check(study))
    waiting_logged = False
    while True:
        check_stale()
        trials = study.get_trials(deepcopy=False, states=LIVE)
        if not any(t.state == TrialState.WAITING for t in trials):  # queued trials are run (or made surplus) first
            done = sum(t.state in FINISHED for t in trials)
            if done >= n_trials:
                return report
            if len(trials) >= n_trials:  # the last slots run in other workers; wait in case one dies
                if not waiting_logged:
                    log(f"sweep {ctx.task}: {done}/{n_trials} trials finished, the rest run in other workers; waiting")
                    waiting_logged = True
                time.sleep(poll)
                continue
        waiting_logged = False
        try:
            study.optimize(objective, callbacks=callbacks, catch=(SurplusTrial,))
        except KeyboardInterrupt:
            _retry_interrupted(study, objective.current, log)
            raise
        except ValueError:  # Optuna cannot tell a trial another worker has failed already
            if objective.lost is None:
                raise
            log(f"sweep {ctx.task}: trial {objective.lost} was marked FAIL by another worker (its heartbeat looked "
                "stale); its result is dropped. Raise --heartbeat if this machine is overloaded")
            objective.lost = None


def _retry_interrupted(study: optuna.Study, number: int | None, log: Log) -> None:
    """Queue the parameters of the trial an interrupt (SIGINT) failed again, as for a killed worker's stale trial."""
    trial = next((t for t in study.get_trials(deepcopy=False) if t.number == number), None)
    if trial is not None and trial.state == TrialState.FAIL:
        stale_retry()(study, trial)
        log(f"sweep study {study.study_name}: trial {trial.number} was interrupted; marked FAIL, its parameters are "
            "queued to run again")


def _log_trial(study: optuna.Study, ctx: SweepContext, trial: FrozenTrial, n_trials: int, log: Log) -> None:
    trials = study.get_trials(deepcopy=False)
    finished = [t for t in trials if t.state in FINISHED]
    running = sum(t.state == TrialState.RUNNING for t in trials)
    durations = [t.user_attrs["elapsed_s"] for t in finished if "elapsed_s" in t.user_attrs]
    remaining = max(0, n_trials - len(finished))
    workers = max(1, running + (1 if remaining > running else 0))
    eta = timedelta(seconds=round(np.mean(durations) * math.ceil(remaining / workers))) if durations else "?"
    shown = (f"value {trial.value:.4f}" if trial.state == TrialState.COMPLETE
             else f"pruned ({trial.user_attrs.get('pruned_reason', '')})")
    log(f"sweep {ctx.task}: trial {trial.number} {trial.state.name} {shown} | {format_params(trial.params)} | "
        f"{trial.user_attrs.get('elapsed_s', float('nan')):.1f}s | {len(finished)}/{n_trials} finished, "
        f"{running} running elsewhere, ETA {eta}")
