"""The three preset sizes' values for the core sections (one code path, three sizes; budgets differ by domain).

What sets one MuJoCo task apart from the others is data, one :class:`MujocoTuning` entry per task in
:data:`MUJOCO_TUNING`, and what sets one Atari game apart is its demonstrators' budget at ``small``, one
:class:`AtariTuning` entry per game in :data:`ATARI_TUNING`. :func:`core_preset_values` returns a partial config dict
(fields left out keep the dataclass defaults); the method registry adds each method's own preset values and
builds the config (:func:`genil.methods.registry.resolve_config`).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, Literal

from genil.core.tasks import Task, get_task
from genil.infra.errors import ConfigError, unknown_name

PRESETS: tuple[str, ...] = ("smoke", "small", "paper")
"""The preset sizes, smallest first."""

# PPO settings that learn quickly on HalfCheetah/Hopper at CPU budgets (smoke and small presets).
_FAST_MUJOCO_PPO = dict(n_steps=1024, batch_size=64, n_epochs=10, gamma=0.98, gae_lambda=0.92, log_std_init=-1.0)
# Atari: the CNN's weights channels-last (the same update within float tolerance, faster on the CPU).
_ATARI_PPO = dict(n_steps=128, batch_size=256, n_epochs=4, learning_rate=2.5e-4, clip_range=0.1, ent_coef=0.01,
                  channels_last=True)
# The small preset's policy stage on MuJoCo: ~102k PPO steps, 1024 per update as 4 envs x 256 with quick settings
# (under a minute per policy on HalfCheetah), observations normalised for the policy (measured: higher true return
# for GenIL and the oracle).
_QUICK_SMALL_POLICY = dict(updates=100, n_envs=4, n_models=1, eval_episodes=5, normalize_observations=True,
                           ppo=dict(_FAST_MUJOCO_PPO, n_steps=256))


@dataclass(frozen=True)
class MujocoTuning:
    """What a MuJoCo task's presets set apart from the other MuJoCo tasks; the defaults suit a task whose
    episodes run their full 1,000 steps (HalfCheetah). A new MuJoCo task is one :data:`MUJOCO_TUNING` entry."""

    # The policy stage's PPO update: sb3, or numpy (SB3's PPO with its minibatch update in NumPy, ~1.8x the
    # env-steps per CPU-second) only where its learning curves were checked against SB3's (benchmarks/ppo_parity.md).
    # Demonstrators always keep SB3's own update, so every demonstrator of a preset comes from one trainer.
    policy_backend: Literal["sb3", "numpy"] = "sb3"
    smoke_good_checkpoint: int = 36  # the smoke demonstrators' good demo (update; bad is 8)
    small_room_above_good: float = 1.5  # demos.min_room_above_good at small
    small_snippets: Mapping[str, Any] = field(default_factory=lambda: dict(n_pairs=3000, min_length=50,
                                                                           max_length=100))
    small_policy: Mapping[str, Any] = field(default_factory=lambda: _QUICK_SMALL_POLICY)  # policy section at small


MUJOCO_TUNING: dict[str, MujocoTuning] = {
    # The numpy update's curves matched SB3's on HalfCheetah.
    "halfcheetah": MujocoTuning(policy_backend="numpy"),
    # Hopper: SB3's update (2 of 5 numpy demonstrators stalled near 900). Its first smoke demonstrator peaks at
    # update 28 and falls back by 36, so the smoke good demo is taken at 28 (the demos must order as bad < good).
    # Its early checkpoints fall within ~30 steps, so its snippets are short (T-REX's MuJoCo snippets were at most
    # 40 steps). The quick policy settings stay near the bad demo even at 307k steps, so its policy stage gets the
    # demonstrators' PPO (4 envs x 512) for 120 updates (246k steps, 2x the good demo's) with the true reward scaled
    # as the demonstrators saw it; chosen with `python -m ablations.policy_settings` on demonstrators 0-4
    # (results/small/policy_settings).
    "hopper": MujocoTuning(
        smoke_good_checkpoint=28, small_room_above_good=1.3,
        small_snippets=dict(n_pairs=3000, min_length=10, max_length=30),
        small_policy=dict(updates=120, n_envs=4, n_models=1, eval_episodes=5, normalize_observations=True,
                          scale_true_reward=True, ppo=dict(n_steps=512)),
    ),
    "walker2d": MujocoTuning(),
}
"""MuJoCo task name -> what its presets set apart."""


def mujoco_tuning(task: Task) -> MujocoTuning:
    if task.name not in MUJOCO_TUNING:
        raise ConfigError(f"MuJoCo task {task.name!r} has no entry in MUJOCO_TUNING (genil/configuration/presets.py); "
                          f"add one, e.g. \"{task.name}\": MujocoTuning() for the defaults")
    return MUJOCO_TUNING[task.name]


@dataclass(frozen=True)
class AtariTuning:
    """One Atari game's ``small`` demonstrators: PPO updates and the bad and good demos' checkpoints (every 10th
    update is a checkpoint; every other one from 0 to ``small_updates`` is unseen). Set by the rule committed
    before the games' demonstrators (``results/atari_budget/small/RULE_atari_budget.md``) from each game's pilot;
    ``python -m ablations.atari_budget`` writes the decision, and a test checks these entries equal it."""

    small_updates: int
    small_bad_checkpoint: int
    small_good_checkpoint: int


ATARI_TUNING: dict[str, AtariTuning] = {
    "breakout": AtariTuning(small_updates=140, small_bad_checkpoint=10, small_good_checkpoint=50),
    "spaceinvaders": AtariTuning(small_updates=140, small_bad_checkpoint=10, small_good_checkpoint=50),
    # beamrider: none. Its pilot does not learn in 300 updates by the rule's first step (smoothed return 638 at
    # update 0, at most 728), so the rule gives it no small demonstrators.
}
"""Atari task name -> its ``small`` demonstrators' budget; a game without an entry has no ``small`` preset."""


def atari_tuning(task: Task) -> AtariTuning:
    if task.name not in ATARI_TUNING:
        raise ConfigError(f"Atari task {task.name!r} has no small preset: its demonstrators' budget comes from its "
                          "pilot by the rule in results/atari_budget/small/RULE_atari_budget.md, which gives it none "
                          "(results/atari_budget/small/decision_atari_budget.md; no ATARI_TUNING entry in "
                          "genil/configuration/presets.py); use --preset smoke or paper")
    return ATARI_TUNING[task.name]


def _with_backend(policy: Mapping[str, Any], tuning: MujocoTuning) -> dict[str, Any]:
    return {**policy, "ppo": {**policy.get("ppo", {}), "backend": tuning.policy_backend}}


def _smoke(task: Task) -> dict[str, Any]:
    if task.domain == "mujoco":
        tuning = mujoco_tuning(task)
        good = tuning.smoke_good_checkpoint
        return dict(
            # ~65k PPO steps: enough for a real spread of quality on both MuJoCo tasks.
            demos=dict(
                n_demonstrators=2, n_envs=1, updates=64, checkpoint_every=4, bad_checkpoint=8, good_checkpoint=good,
                unseen_checkpoints=tuple(c for c in range(0, 65, 4) if c not in (8, good)),
                episodes_per_checkpoint=1, max_episode_steps=1000, normalize=False,
                ppo=_FAST_MUJOCO_PPO,
            ),
            snippets=dict(n_pairs=600, min_length=20, max_length=60),
            reward=dict(epochs=2),
            policy=_with_backend(dict(updates=4, n_envs=1, n_models=2, eval_episodes=2,
                                      ppo=dict(n_steps=256, batch_size=64, n_epochs=2)), tuning),
        )
    return dict(
        demos=dict(
            n_demonstrators=2, n_envs=1, updates=12, checkpoint_every=2, bad_checkpoint=4, good_checkpoint=8,
            unseen_checkpoints=(0, 2, 6, 10, 12), episodes_per_checkpoint=1, max_episode_steps=150, normalize=False,
            misordered="warn",
            ppo=dict(n_steps=64, batch_size=32, n_epochs=2, learning_rate=2.5e-4, ent_coef=0.01, channels_last=True),
        ),
        snippets=dict(n_pairs=100, min_length=10, max_length=30, progress_constraint=True),
        reward=dict(epochs=1, batch_pairs=8),
        policy=dict(updates=2, n_envs=1, n_models=1, eval_episodes=1, max_episode_steps=150,
                    ppo=dict(n_steps=64, batch_size=32, n_epochs=1, learning_rate=2.5e-4, ent_coef=0.01,
                             channels_last=True)),
    )


def _small(task: Task) -> dict[str, Any]:
    """CPU reproduction: the MuJoCo rows in under an hour of 2 cores, Atari extrapolation."""
    if task.domain == "mujoco":
        tuning = mujoco_tuning(task)
        return dict(
            # Five demonstrators like the paper's: PPO's default settings (2048 steps per update as 4 envs x 512,
            # initial log-std 0, so rollouts are noisy) with VecNormalize, ~492k steps each. Demos at 8 % (bad)
            # and 25 % (good) of training; every other checkpoint, up to the end, is an unseen trajectory,
            # so the unseen set reaches well above the good demo (the report checks the room).
            demos=dict(
                n_demonstrators=5, n_envs=4, updates=240, checkpoint_every=10, bad_checkpoint=20, good_checkpoint=60,
                unseen_checkpoints=tuple(c for c in range(0, 241, 10) if c not in (20, 60)),
                episodes_per_checkpoint=1, normalize=True, min_room_above_good=tuning.small_room_above_good,
                ppo=dict(n_steps=512),
            ),
            snippets=dict(tuning.small_snippets),
            reward=dict(epochs=3),
            # One policy per learned reward (seeds give the spread).
            policy=_with_backend(tuning.small_policy, tuning),
        )
    tuning = atari_tuning(task)
    updates, bad, good = tuning.small_updates, tuning.small_bad_checkpoint, tuning.small_good_checkpoint
    return dict(
        # The Nature CNN's PPO (8 envs x 128 steps per update) for the game's own budget, ~100 env steps per second
        # of one core; five demonstrators, each passing the MuJoCo demonstrator rule with 1.3x room.
        demos=dict(
            n_demonstrators=5, n_envs=8, updates=updates, checkpoint_every=10, bad_checkpoint=bad,
            good_checkpoint=good, unseen_checkpoints=tuple(c for c in range(0, updates + 1, 10) if c not in (bad, good)),
            episodes_per_checkpoint=1, max_episode_steps=2000, normalize=False, min_room_above_good=1.3,
            ppo=_ATARI_PPO,
        ),
        snippets=dict(n_pairs=2000, min_length=50, max_length=100, progress_constraint=True),
        reward=dict(epochs=1, batch_pairs=16),
        policy=dict(updates=100, n_envs=8, n_models=1, eval_episodes=3, max_episode_steps=2000, ppo=_ATARI_PPO),
    )


def _paper(task: Task) -> dict[str, Any]:
    """The paper's settings: OpenAI-baselines PPO defaults, checkpoints every 20 updates."""
    if task.domain == "mujoco":
        return dict(
            demos=dict(),  # the dataclass defaults are the paper's MuJoCo settings (baselines PPO + VecNormalize)
            policy=_with_backend(dict(updates=480, n_models=5, normalize_observations=True), mujoco_tuning(task)),
        )
    return dict(
        demos=dict(
            n_envs=8, updates=1400, checkpoint_every=20, bad_checkpoint=400, good_checkpoint=1000,
            unseen_checkpoints=(100, 200, 300, 500, 600, 700, 800, 900, 1100, 1200, 1300, 1400),
            normalize=False, ppo=_ATARI_PPO,
        ),
        snippets=dict(progress_constraint=True),
        reward=dict(batch_pairs=16),
        policy=dict(updates=3000, n_envs=8, n_models=5, ppo=_ATARI_PPO),
    )


_PRESET_BUILDERS = {"smoke": _smoke, "small": _small, "paper": _paper}


def defines(name: str, task_name: str) -> bool:
    """Whether preset ``name`` exists on the task: every one does, but ``small`` on an Atari game whose pilot the
    budget rule gave no demonstrators (no :data:`ATARI_TUNING` entry)."""
    return not (name == "small" and get_task(task_name).domain == "atari" and task_name not in ATARI_TUNING)


def core_preset_values(name: str, task_name: str) -> dict[str, Any]:
    """The preset's values of the core sections as a (partial) config dict, with its ``preset`` and ``task``."""
    if name not in _PRESET_BUILDERS:
        raise ConfigError(unknown_name("preset", name, PRESETS))
    return {"preset": name, "task": task_name, **_PRESET_BUILDERS[name](get_task(task_name))}
