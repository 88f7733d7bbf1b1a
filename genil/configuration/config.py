"""The run config: frozen, validated sections (the core's here, the methods' own handed in) and typed overrides.

An :class:`ExperimentConfig` is everything one run needs besides the task,
method and seed. It is built from a preset (``smoke``, ``small``, ``paper``; the core's values in
:mod:`genil.configuration.presets`) for a task, optionally changed with ``section.field=value``
overrides (typed by the dataclass annotations; nothing is ``eval``-ed), and
saved as JSON beside every result. This module never loads a method: the method
registry (:mod:`genil.methods.registry`) hands :func:`build_config` the registered
methods' sections and preset values (``registry.resolve_config`` is the one call
most code wants).

Checkpoints are counted in PPO updates (one update = ``n_envs * n_steps``
environment steps), as in the paper: "checkpointed every 20 training steps",
demos from checkpoints 40 and 220 (MuJoCo) or 400 and 1000 (Atari).
"""

from __future__ import annotations

import dataclasses
import typing
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field
from typing import Any, Literal

from genil.configuration.dataclass_io import field_values, to_plain
from genil.configuration.overrides import apply_overrides
from genil.core.reward.config import RewardConfig
from genil.core.snippets import SnippetConfig
from genil.core.tasks import get_task
from genil.infra.checks import bounded, check_fields
from genil.infra.errors import ConfigError, require

MIN_EVALUATION_STEPS = 10


REWARD_SCALINGS = ("return_std", "step_std_clip", "none")


@dataclass(frozen=True)
class PPOConfig:
    """SB3 PPO hyper-parameters (the policy class follows the task: Mlp or Cnn).

    ``backend``: ``sb3`` (SB3's ``PPO``, every task) or ``numpy`` (SB3's ``PPO`` with its minibatch update
    computed in NumPy, :mod:`genil.rl.ppo_numpy`: the same algorithm, several times faster per CPU-second
    on MuJoCo's MLP policies; MuJoCo only, always on the CPU). ``channels_last`` (Atari only): the CNN's
    weights in channels-last memory, so its convolutions run on the faster kernels (~1.4x the CPU update of
    a Nature CNN minibatch; ``benchmarks/test_bench_atari.py``); the same update within float tolerance.
    """

    n_steps: int = bounded(2048, ge=2, why="(a rollout needs more than one step)")  # steps per env per update
    batch_size: int = bounded(64, ge=2, why="(SB3 normalises advantages per batch)")  # minibatch size
    n_epochs: int = bounded(10, ge=1)  # passes over each rollout
    learning_rate: float = bounded(3e-4, gt=0)  # Adam
    gamma: float = bounded(0.99, gt=0, le=1)  # discount
    gae_lambda: float = bounded(0.95, ge=0, le=1)  # GAE lambda
    clip_range: float = bounded(0.2, gt=0)  # PPO clip
    ent_coef: float = bounded(0.0, ge=0)  # entropy bonus weight
    log_std_init: float = 0.0  # initial log std of the Gaussian policy (MuJoCo only)
    backend: Literal["sb3", "numpy"] = "sb3"  # sb3, or numpy: the same update in NumPy (MuJoCo)
    channels_last: bool = False  # the CNN's weights channels-last (Atari)

    def __post_init__(self) -> None:
        check_fields(self, "ppo")


class _UpdateBudget:
    """PPO training length of a section with ``updates``, ``n_envs`` and ``ppo``: one update = ``n_envs * n_steps``."""

    @property
    def steps_per_update(self) -> int:
        return self.n_envs * self.ppo.n_steps

    @property
    def timesteps(self) -> int:
        return self.updates * self.steps_per_update


@dataclass(frozen=True)
class DemoConfig(_UpdateBudget):
    """Demonstrator training and the trajectories recorded from its checkpoints.

    A demonstrator is identified by (task, this config, demonstrator seed);
    each is trained once and shared by every method, so methods are compared
    on identical demos. Run seed ``s`` learns from demonstrator
    ``s mod n_demonstrators`` unless one is given explicitly. Rollouts use the
    stochastic policy. ``normalize`` wraps the demonstrator's training envs in
    ``VecNormalize`` (observations and rewards), as OpenAI-baselines PPO does
    on MuJoCo; its statistics are saved with every checkpoint and used, frozen,
    for that checkpoint's rollouts (the demo files keep raw observations).
    ``min_room_above_good``: the demonstrator report warns when the best unseen
    trajectory's true return is below this multiple of the good demo's.
    ``misordered``: what a demo set whose bad demo does not score below its
    good demo does: ``error`` (refused) or ``warn`` (tiny smoke Atari
    demonstrators, whose returns are mostly ties).
    ``n_demonstrators``, ``min_room_above_good`` and ``misordered`` do not
    change what one demonstrator is, so they are not part of its cache key.
    """

    n_demonstrators: int = bounded(5, ge=1)  # demonstrators a default grid uses (seed s -> s mod this)
    n_envs: int = bounded(1, ge=1)  # parallel envs of its PPO
    updates: int = bounded(480, ge=1)  # the paper's 1M steps are 488 updates; its last checkpoint (every 20) is 480
    checkpoint_every: int = bounded(20, ge=1)  # updates between saved checkpoints
    bad_checkpoint: int = 40  # the bad demo: a rollout of this checkpoint
    good_checkpoint: int = 220  # the good demo
    # checkpoints whose rollouts are the unseen trajectories the extrapolation stage ranks
    unseen_checkpoints: tuple[int, ...] = (20, 60, 100, 140, 180, 260, 300, 340, 380, 420, 460, 480)
    episodes_per_checkpoint: int = bounded(1, ge=1)  # rollouts recorded per checkpoint
    max_episode_steps: int | None = bounded(None, ge=1)  # rollouts' horizon (None: the env's)
    normalize: bool = True
    min_room_above_good: float = bounded(1.0, ge=0)
    misordered: Literal["error", "warn"] = "error"
    ppo: PPOConfig = field(default_factory=PPOConfig)

    def __post_init__(self) -> None:
        check_fields(self, "demos")
        require(
            self.updates % self.checkpoint_every == 0,
            "demos.updates",
            f"must be a multiple of demos.checkpoint_every ({self.checkpoint_every}), got {self.updates}",
        )
        require(
            self.bad_checkpoint < self.good_checkpoint,
            "demos.bad_checkpoint",
            f"must be earlier than demos.good_checkpoint ({self.bad_checkpoint} >= {self.good_checkpoint})",
        )
        named = [("bad_checkpoint", self.bad_checkpoint), ("good_checkpoint", self.good_checkpoint)]
        named += [(f"unseen_checkpoints[{i}]", c) for i, c in enumerate(self.unseen_checkpoints)]
        for name, value in named:
            require(
                0 <= value <= self.updates and value % self.checkpoint_every == 0,
                f"demos.{name}",
                f"must be a multiple of demos.checkpoint_every ({self.checkpoint_every}) in 0..{self.updates}, got {value}",
            )
        require(
            not {self.bad_checkpoint, self.good_checkpoint} & set(self.unseen_checkpoints),
            "demos.unseen_checkpoints",
            "must not contain the bad or good demo checkpoint",
        )
        require(len(self.unseen_checkpoints) >= 3, "demos.unseen_checkpoints", "needs at least 3 checkpoints")
        require(
            len(set(self.unseen_checkpoints)) == len(self.unseen_checkpoints),
            "demos.unseen_checkpoints",
            f"must not repeat a checkpoint (copies would be scored as different trajectories), got {self.unseen_checkpoints}",
        )

    @property
    def checkpoints(self) -> tuple[int, ...]:
        """Every checkpoint that is saved: 0, checkpoint_every, ..., up to ``updates``."""
        return tuple(range(0, self.updates + 1, self.checkpoint_every))


@dataclass(frozen=True)
class PolicyConfig(_UpdateBudget):
    """PPO on a learned reward, evaluated on the true return.

    ``n_models`` PPO policies are trained per learned reward (the paper's
    "five models in each trial"). ``reward_scaling`` (see :mod:`genil.rl.learned_reward_env`):
    ``return_std`` divides the learned reward by a running std of its
    discounted return; ``step_std_clip`` divides each ensemble member's reward
    by its own running per-step std and clips it to +-10 (the T-REX reference
    code's wrapper); ``none`` leaves it as learned. After scaling,
    ``control_cost_weight`` adds ``-w * ||a||^2`` on MuJoCo tasks (as the
    T-REX reference code does; 0, off, by default so the policy sees only
    what was learned from observations) and ``alive_bonus`` is added to every
    step's reward (0 by default). ``normalize_observations`` (MuJoCo only)
    gives the policy running-normalised observations (the reward net still
    sees raw states); off in the dataclass and at ``smoke``, on for MuJoCo at
    ``small`` and ``paper`` (as in the T-REX/GenIL reference code; measured by
    ``python -m ablations.policy_settings``). ``scale_true_reward``: PPO on
    the true reward (the ``oracle``) sees it scaled by the running std of its
    discounted return, as SB3's ``VecNormalize`` scales rewards (and as the
    demonstrators' PPO sees it); off, the true reward is given unscaled.
    ``fixed_horizon_training`` (a diagnostic, for every method alike): PPO
    trains in an env that does not end an episode when the body falls (on a
    task that :attr:`~genil.core.tasks.Task.terminates_when_unhealthy`), so
    a per-step level of the learned reward cannot act as an alive bonus;
    evaluation is always on the standard env. Off: the paper's set-up.
    """

    updates: int = bounded(480, ge=1)  # PPO updates per policy
    n_envs: int = bounded(1, ge=1)  # parallel envs of its PPO
    n_models: int = bounded(5, ge=1)
    eval_episodes: int = bounded(10, ge=1)  # true-return episodes per evaluated policy
    reward_scaling: str = bounded("return_std", choices=REWARD_SCALINGS)
    control_cost_weight: float = bounded(0.0, ge=0)
    alive_bonus: float = bounded(0.0)
    normalize_observations: bool = False
    scale_true_reward: bool = False
    fixed_horizon_training: bool = False
    # evaluation horizon in steps (None: the env's own)
    max_episode_steps: int | None = bounded(None, ge=MIN_EVALUATION_STEPS,
                                            why="(a shorter evaluation measures next to nothing)")
    ppo: PPOConfig = field(default_factory=PPOConfig)

    def __post_init__(self) -> None:
        check_fields(self, "policy")


CORE_SECTIONS: dict[str, type] = {
    "demos": DemoConfig, "snippets": SnippetConfig, "reward": RewardConfig, "policy": PolicyConfig,
}
"""The sections every run has; the registered methods add their own (``genil.methods.registry.section_types``)."""
RESERVED_SECTIONS = ("preset", "task", *CORE_SECTIONS)
"""Names a method's own section may not take."""


class Sections(Mapping):
    """A read-only ``name -> section`` mapping (picklable, unlike ``types.MappingProxyType``)."""

    def __init__(self, sections: Mapping[str, Any]):
        self._sections = dict(sections)

    def __getitem__(self, name: str) -> Any:
        return self._sections[name]

    def __iter__(self) -> Iterator[str]:
        return iter(self._sections)

    def __len__(self) -> int:
        return len(self._sections)

    def __repr__(self) -> str:
        return f"Sections({self._sections!r})"


@dataclass(frozen=True)
class ExperimentConfig:
    """The resolved configuration of one run (besides task, method and seed).

    The core sections are fields; ``methods`` holds the sections the registered
    methods own (``genetic``, ``bc``, ``drex``, ...), read as attributes too
    (``config.genetic``). Serialised flat: ``{"preset", "task", "demos", ...,
    "genetic", "bc", ...}``.
    """

    preset: str
    task: str
    demos: DemoConfig
    snippets: SnippetConfig
    reward: RewardConfig
    policy: PolicyConfig
    methods: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        task = get_task(self.task)
        for name, section in self.methods.items():
            if name in CORE_SECTIONS or not dataclasses.is_dataclass(section):
                raise ConfigError(f"config section {name!r} must be a method's config dataclass, got {section!r}")
        object.__setattr__(self, "methods", Sections(self.methods))
        require(
            not (self.demos.normalize and task.domain == "atari"),
            "demos.normalize",
            "is for state-vector (MuJoCo) tasks; set demos.normalize=false for Atari",
        )
        for section in ("demos", "policy"):
            require(
                not (self.section(section).ppo.backend == "numpy" and task.domain == "atari"),
                f"{section}.ppo.backend",
                "numpy covers MLP policies on state vectors, not Atari's CNN; set it to sb3",
            )
            require(
                not (self.section(section).ppo.channels_last and task.domain != "atari"),
                f"{section}.ppo.channels_last",
                f"is for Atari's CNN, and {self.task}'s policy is an MLP; leave it false",
            )
        require(
            not (self.policy.normalize_observations and task.domain == "atari"),
            "policy.normalize_observations",
            f"is for MuJoCo state vectors, not {self.task}'s Atari frames; leave it false",
        )

    def __getattr__(self, name: str) -> Any:
        # Only called for names that are not fields; while unpickling, before the fields exist, say no plainly.
        methods = self.__dict__.get("methods")
        if methods is None or name.startswith("__"):
            raise AttributeError(name)
        if name in methods:
            return methods[name]
        raise AttributeError(f"config has no section {name!r} (sections: {', '.join(self.sections())})")

    def sections(self) -> dict[str, Any]:
        """``name -> section`` for the core's and the methods' sections."""
        return {**{name: getattr(self, name) for name in CORE_SECTIONS}, **self.methods}

    def section(self, name: str) -> Any:
        return getattr(self, name)

    def to_dict(self) -> dict[str, Any]:
        return to_dict(self)


def build_config(values: dict[str, Any], method_sections: Mapping[str, type], overrides: typing.Iterable[str] = (),
                 *, defaults: bool = True) -> ExperimentConfig:
    """An :class:`ExperimentConfig` from a flat config dict, ``overrides`` applied, built (and validated) once.

    ``values``: ``{"preset", "task", "demos", ..., <method section>: {...}}``, partial when ``defaults`` (a
    preset's values: missing fields keep the dataclass defaults), complete otherwise (a stored config: a
    missing or unknown field is a :class:`ConfigError`). ``method_sections``: ``section -> dataclass`` of
    the methods' own sections.
    """
    sections = {**CORE_SECTIONS, **method_sections}
    data = apply_overrides(values, overrides, sections)
    kwargs = field_values({"preset": str, "task": str, **sections}, data, "config", defaults=defaults)
    methods = {name: kwargs.pop(name) for name in list(kwargs) if name not in RESERVED_SECTIONS}
    return ExperimentConfig(**kwargs, methods=methods)


KEY_OMITTED_AT = {
    "backend": "sb3", "scale_true_reward": False, "termination": "cut", "fixed_horizon_training": False,
    "channels_last": False,
}
"""Fields added after cache keys existed, left out of a key at the value every older key meant (so keys stay)."""


def key_data(obj: Any) -> Any:
    """``obj`` as :func:`to_dict` gives it, less the :data:`KEY_OMITTED_AT` fields at those values: what keys hash."""

    def strip(data: Any) -> Any:
        if isinstance(data, dict):
            return {k: strip(v) for k, v in data.items() if not (k in KEY_OMITTED_AT and v == KEY_OMITTED_AT[k])}
        return data

    return strip(to_dict(obj))


def to_dict(obj: Any) -> Any:
    """``obj`` as plain JSON-able data; an :class:`ExperimentConfig` flat (its method sections beside the core's)."""
    if isinstance(obj, ExperimentConfig):
        return {"preset": obj.preset, "task": obj.task, **{n: to_plain(v) for n, v in obj.sections().items()}}
    return to_plain(obj)
