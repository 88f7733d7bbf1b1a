"""A task's Optuna study: the per-trial seeded sampler, the pruner, creating / loading and checking the study."""

from __future__ import annotations

from collections.abc import Sequence

import optuna
from optuna.distributions import BaseDistribution
from optuna.trial import FrozenTrial, TrialState

from ablations.sweep.objective import SweepContext
from ablations.sweep.space import space_from_dict
from genil.infra.errors import GenilError
from genil.infra.seeding import derive_seed

STUDY_ATTR = "genil_sweep"


class TrialSeededSampler(optuna.samplers.BaseSampler):
    """TPE (multivariate, constant liar) seeded anew for every trial from (sampler seed, task, trial number).

    One worker replays a study exactly, and workers never share a random
    stream, so two of them never draw the same configuration.
    """

    def __init__(self, seed: int, task: str, startup_trials: int):
        self.seed, self.task, self.startup_trials = seed, task, startup_trials
        self._number: int | None = None
        self._tpe: optuna.samplers.TPESampler | None = None

    def _for(self, trial: FrozenTrial) -> optuna.samplers.TPESampler:
        if self._tpe is None or self._number != trial.number:
            self._number = trial.number
            self._tpe = optuna.samplers.TPESampler(seed=derive_seed("sweep-sampler", self.seed, self.task, trial.number),
                                                   n_startup_trials=self.startup_trials, multivariate=True,
                                                   constant_liar=True)
        return self._tpe

    def infer_relative_search_space(self, study: optuna.Study, trial: FrozenTrial) -> dict[str, BaseDistribution]:
        return self._for(trial).infer_relative_search_space(study, trial)

    def sample_relative(self, study: optuna.Study, trial: FrozenTrial,
                        search_space: dict[str, BaseDistribution]) -> dict[str, object]:
        return self._for(trial).sample_relative(study, trial, search_space)

    def sample_independent(self, study: optuna.Study, trial: FrozenTrial, param_name: str,
                           param_distribution: BaseDistribution) -> object:
        return self._for(trial).sample_independent(study, trial, param_name, param_distribution)

    def before_trial(self, study: optuna.Study, trial: FrozenTrial) -> None:
        self._for(trial).before_trial(study, trial)

    def after_trial(self, study: optuna.Study, trial: FrozenTrial, state: TrialState,
                    values: Sequence[float] | None) -> None:
        self._for(trial).after_trial(study, trial, state, values)


def make_sampler(ctx: SweepContext) -> TrialSeededSampler:
    return TrialSeededSampler(ctx.sampler_seed, ctx.task, ctx.startup_trials)


def make_pruner(kind: str) -> optuna.pruners.BasePruner:
    if kind == "none":
        return optuna.pruners.NopPruner()
    return optuna.pruners.MedianPruner(n_startup_trials=5, n_warmup_steps=0)


def context_from_study(study: optuna.Study, ctx: SweepContext) -> SweepContext:
    """``ctx`` with the seeds, space, base overrides and demonstrators the study was created with (for ``summary``)."""
    stored = study.user_attrs[STUDY_ATTR]
    return SweepContext(ctx.task, ctx.objective, ctx.preset, tuple(stored["seeds"]), space_from_dict(stored["space"]),
                        ctx.evaluate, tuple(stored["base_overrides"]), ctx.sampler_seed, ctx.startup_trials,
                        tuple(stored.get("demonstrators", ())))


def open_sweep_study(storage, name: str, ctx: SweepContext, pruner: str = "median", *, create: bool = True) -> optuna.Study:
    """Create or load the study and check that it was made by this sweep with the same setup."""
    if create:
        study = optuna.create_study(storage=storage, study_name=name, load_if_exists=True, direction="maximize",
                                    sampler=make_sampler(ctx), pruner=make_pruner(pruner))
    else:
        try:
            study = optuna.load_study(storage=storage, study_name=name, sampler=make_sampler(ctx),
                                      pruner=make_pruner(pruner))
        except KeyError:
            names = optuna.get_all_study_names(storage=storage)
            raise GenilError(f"no study named {name!r} in the storage (it has: {', '.join(names) or 'none'}); "
                             "run `python -m ablations.sweep run ...` first, or pass the right --study-name") from None
    identity = ctx.study_identity()
    stored = study.user_attrs.get(STUDY_ATTR)
    if not create:
        if stored is None:
            raise GenilError(f"study {name!r} was not made by ablations.sweep (it has no {STUDY_ATTR!r} attribute)")
        return study
    if stored is None and study.get_trials(deepcopy=False):
        # Read again: a worker that started at the same time may have set it and asked a trial since.
        stored = study.user_attrs.get(STUDY_ATTR)
        if stored is None:
            raise GenilError(f"study {name!r} already holds trials that ablations.sweep did not make; "
                             "pass another --study-name")
    if stored is None:
        study.set_user_attr(STUDY_ATTR, identity)
    elif stored != identity:
        keys = [*identity, *(k for k in stored if k not in identity)]
        diff = {k: (stored.get(k), identity.get(k)) for k in keys if stored.get(k) != identity.get(k)}
        raise GenilError(
            f"study {name!r} was created with a different setup: "
            + "; ".join(f"{k}: study has {a!r}, this command has {b!r}" for k, (a, b) in diff.items())
            + ". Repeat the study's options or pass another --study-name"
        )
    return study
