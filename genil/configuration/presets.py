"""The three preset sizes' values for the core sections (one code path, three sizes; budgets differ by domain).

:func:`preset_values` adds each registered method's own ``preset_values``
and returns a partial config dict; :func:`genil.configuration.config.resolve_config` builds
the config from it (fields left out keep the dataclass defaults).
"""

from __future__ import annotations

from typing import Any

from genil.configuration.registry import PRESETS, REGISTRY, method_class
from genil.core.tasks import Task, get_task
from genil.infra.errors import ConfigError, unknown_name

# PPO settings that learn quickly on HalfCheetah/Hopper at CPU budgets (smoke and small presets).
_FAST_MUJOCO_PPO = dict(n_steps=1024, batch_size=64, n_epochs=10, gamma=0.98, gae_lambda=0.92, log_std_init=-1.0)
# The policy stage's PPO on MuJoCo: SB3's, with its minibatch update in NumPy (same algorithm, ~1.8x the env-steps
# per CPU-second; benchmarks/README.md) where its learning curves matched SB3's (benchmarks/ppo_parity.md:
# HalfCheetah). On Hopper they did not (2 of 5 numpy demonstrators stalled near 900), so Hopper keeps SB3's update.
# Demonstrators keep SB3's own update, so every demonstrator of a preset, the pilot's and later ones, comes from one
# trainer.
_MUJOCO_POLICY_BACKEND = {"halfcheetah": "numpy", "hopper": "sb3"}
_ATARI_PPO = dict(n_steps=128, batch_size=256, n_epochs=4, learning_rate=2.5e-4, clip_range=0.1, ent_coef=0.01)


def _smoke(task: Task) -> dict[str, Any]:
    if task.domain == "mujoco":
        return dict(
            # ~65k PPO steps: enough for a real spread of quality on both MuJoCo tasks.
            # Hopper's first smoke demonstrator peaks at checkpoint 28 and falls back by 36, so its good demo
            # is taken at 28 (the demos must order as bad < good).
            demos=dict(
                n_demonstrators=2, n_envs=1, updates=64, checkpoint_every=4, bad_checkpoint=8,
                good_checkpoint=28 if task.name == "hopper" else 36,
                unseen_checkpoints=tuple(c for c in range(0, 65, 4) if c not in (8, 28 if task.name == "hopper" else 36)),
                episodes_per_checkpoint=1, max_episode_steps=1000, normalize=False,
                ppo=_FAST_MUJOCO_PPO,
            ),
            snippets=dict(n_pairs=600, min_length=20, max_length=60),
            reward=dict(epochs=2),
            policy=dict(updates=4, n_envs=1, n_models=2, eval_episodes=2,
                        ppo=dict(n_steps=256, batch_size=64, n_epochs=2, backend=_MUJOCO_POLICY_BACKEND[task.name])),
        )
    return dict(
        demos=dict(
            n_demonstrators=2, n_envs=1, updates=12, checkpoint_every=2, bad_checkpoint=4, good_checkpoint=8,
            unseen_checkpoints=(0, 2, 6, 10, 12), episodes_per_checkpoint=1, max_episode_steps=150, normalize=False,
            misordered="warn",
            ppo=dict(n_steps=64, batch_size=32, n_epochs=2, learning_rate=2.5e-4, ent_coef=0.01),
        ),
        snippets=dict(n_pairs=100, min_length=10, max_length=30, progress_constraint=True),
        reward=dict(epochs=1, batch_pairs=8),
        policy=dict(updates=2, n_envs=1, n_models=1, eval_episodes=1, max_episode_steps=150,
                    ppo=dict(n_steps=64, batch_size=32, n_epochs=1, learning_rate=2.5e-4, ent_coef=0.01)),
    )


def _small(task: Task) -> dict[str, Any]:
    """CPU reproduction: the MuJoCo rows in under an hour of 2 cores, Atari extrapolation."""
    if task.domain == "mujoco":
        return dict(
            # Five demonstrators like the paper's: PPO's default settings (2048 steps per update as 4 envs x 512,
            # initial log-std 0, so rollouts are noisy) with VecNormalize, ~492k steps each. Demos at 8 % (bad)
            # and 25 % (good) of training; every other checkpoint, up to the end, is an unseen trajectory,
            # so the unseen set reaches well above the good demo (the report checks the room).
            demos=dict(
                n_demonstrators=5, n_envs=4, updates=240, checkpoint_every=10, bad_checkpoint=20, good_checkpoint=60,
                unseen_checkpoints=tuple(c for c in range(0, 241, 10) if c not in (20, 60)),
                episodes_per_checkpoint=1, normalize=True,
                min_room_above_good=1.3 if task.name == "hopper" else 1.5,
                ppo=dict(n_steps=512),
            ),
            # Hopper's early checkpoints fall within ~30 steps, so its snippets are short (T-REX's MuJoCo
            # snippets were at most 40 steps); HalfCheetah episodes always last 1000 steps.
            snippets=dict(n_pairs=3000, min_length=10, max_length=30) if task.name == "hopper"
            else dict(n_pairs=3000, min_length=50, max_length=100),
            reward=dict(epochs=3),
            # One policy per learned reward (seeds give the spread), observations normalised for the policy
            # (measured: higher true return for GenIL and the oracle). HalfCheetah: ~102k PPO steps, 1024 per
            # update as 4 envs x 256 with quick settings (under a minute per policy). Hopper: those settings stay
            # near the bad demo even at 307k steps, so it gets the demonstrators' PPO (4 envs x 512) for 120
            # updates (246k steps, 2x the good demo's) with the true reward scaled as the demonstrators saw it;
            # chosen with `python -m ablations.policy_settings` on demonstrators 0-4 (results/small/policy_settings).
            policy=dict(updates=100, n_envs=4, n_models=1, eval_episodes=5, normalize_observations=True,
                        ppo=dict(_FAST_MUJOCO_PPO, n_steps=256, backend=_MUJOCO_POLICY_BACKEND[task.name]))
            if task.name != "hopper" else
            dict(updates=120, n_envs=4, n_models=1, eval_episodes=5, normalize_observations=True,
                 scale_true_reward=True, ppo=dict(n_steps=512, backend=_MUJOCO_POLICY_BACKEND[task.name])),
        )
    return dict(
        # ~100k demonstrator frames-steps (8 envs x 128 x 100 updates; ~7 min of CNN PPO on 2 cores).
        demos=dict(
            n_demonstrators=3, n_envs=8, updates=100, checkpoint_every=10, bad_checkpoint=20, good_checkpoint=70,
            unseen_checkpoints=(0, 10, 30, 40, 50, 60, 80, 90, 100), episodes_per_checkpoint=1,
            max_episode_steps=2000, normalize=False, ppo=_ATARI_PPO,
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
            policy=dict(updates=480, n_models=5, normalize_observations=True,
                        ppo=dict(backend=_MUJOCO_POLICY_BACKEND[task.name])),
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


def preset_values(name: str, task_name: str) -> dict[str, Any]:
    """The preset's values as a (partial) config dict: the core's builder, then each method's ``preset_values``."""
    if name not in _PRESET_BUILDERS:
        raise ConfigError(unknown_name("preset", name, PRESETS))
    task = get_task(task_name)
    data: dict[str, Any] = {"preset": name, "task": task_name, **_PRESET_BUILDERS[name](task)}
    for method in REGISTRY:
        values = getattr(method_class(method), "preset_values", None)
        for section, fields in (values(name, task) if values else {}).items():
            if section in data:
                raise ConfigError(f"method {method!r} sets preset values of section {section!r}, which are set "
                                  "elsewhere already; one owner sets a section's presets")
            data[section] = fields
    return data
