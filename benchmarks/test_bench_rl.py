"""PPO on the learned reward vs PPO on the true reward, side by side (HalfCheetah, MLP reward net).

Target (issue 4, item 3): PPO through :class:`genil.rl.policy_training.LearnedRewardVecEnv`
runs at >= 0.9x the env-steps/s of PPO on the true reward. Both runs use the
same PPO settings (the ``small`` preset's MuJoCo policy config, which is what
CPU reproductions run; 1 env as there, and 8 envs, where one batched reward
call serves 8 env steps), the same seed and the same number of steps; rounds
interleave the two (true, then learned) so that machine load hits both alike.
The ``1env-obsnorm`` case runs both with ``policy.normalize_observations`` on
(``VecNormalize`` outside the learned-reward wrapper), with the same target.
The reward model is the paper's 3 x 256 MLP (``RewardConfig()`` defaults); its
weights do not change its cost, so it is untrained.

``benchmark.extra_info`` gets both env-steps/s (per round and median) and the
ratio; the benchmark's own timing is the learned-reward run, so
``--benchmark-compare`` shows a slowdown of the wrapper as a ratio. Set
``GENIL_BENCH_STRICT=1`` to fail when the ratio is below the target (off by
default: a shared machine's load can swing a single run by more than 10 %).

The second benchmark isolates the wrapper: raw VecEnv stepping with random
actions, with and without the learned reward (no PPO; the reward is computed
every 1,024 steps, as at the end of a PPO rollout), i.e. the worst case where
nothing else hides the reward net's forward pass.

Run: ``python -m pytest benchmarks/test_bench_rl.py --benchmark-only``.
"""

from __future__ import annotations

import dataclasses
import os
import statistics
import time

import numpy as np
import pytest
import torch

from genil.core.reward.config import RewardConfig
from genil.core.reward.model import RewardModel
from genil.core.tasks import get_task
from genil.methods.registry import preset
from genil.rl.learned_reward_env import LearnedRewardVecEnv
from genil.rl.policy_training import train_policy

TASK = "halfcheetah"
STEPS = 8192  # env steps per PPO run (updates x n_envs x n_steps, n_steps = 1024)
ROUNDS = 3
TARGET = 0.9
ROLLOUT_STEPS = preset("small", TASK).policy.ppo.n_steps  # the raw-stepping benchmark relabels this often


def _reward_model(obs_shape) -> RewardModel:
    return RewardModel("mlp", obs_shape, None, RewardConfig())


def _policy_config(n_envs: int, steps: int = STEPS, normalize_observations: bool = False):
    policy = preset("small", TASK).policy
    return dataclasses.replace(policy, updates=max(1, steps // (n_envs * policy.ppo.n_steps)), n_envs=n_envs,
                               normalize_observations=normalize_observations)


def _ppo_fps(task, config, reward_fn) -> float:
    started = time.perf_counter()
    train_policy(task, config, seed=0, log=lambda _m: None, reward_fn=reward_fn)
    return config.timesteps / (time.perf_counter() - started)


@pytest.mark.parametrize(("n_envs", "normalize_observations"), [(1, False), (8, False), (1, True)],
                         ids=["1env", "8envs", "1env-obsnorm"])
def test_ppo_learned_reward_vs_true_reward_env_steps_per_second(benchmark, n_envs, normalize_observations):
    torch.set_num_threads(1)
    task = get_task(TASK)
    config = _policy_config(n_envs, normalize_observations=normalize_observations)
    reward_fn = _reward_model(task.observation_shape).member_rewards
    warm = _policy_config(n_envs, steps=1, normalize_observations=normalize_observations)
    _ppo_fps(task, warm, None), _ppo_fps(task, warm, reward_fn)  # one-time costs (imports, MuJoCo, torch) out

    true_fps: list[float] = []
    learned_fps: list[float] = []
    benchmark.pedantic(
        lambda: learned_fps.append(_ppo_fps(task, config, reward_fn)),
        setup=lambda: true_fps.append(_ppo_fps(task, config, None)),
        rounds=ROUNDS,
        iterations=1,
    )
    ratio = statistics.median(learned_fps) / statistics.median(true_fps)
    benchmark.extra_info.update({
        "task": TASK,
        "n_envs": n_envs,
        "normalize_observations": normalize_observations,
        "env_steps_per_run": config.timesteps,
        "ppo": dataclasses.asdict(config.ppo),
        "reward_net": "mlp 3x256",
        "torch_threads": torch.get_num_threads(),
        "true_reward_fps": [round(f, 1) for f in true_fps],
        "learned_reward_fps": [round(f, 1) for f in learned_fps],
        "true_reward_fps_median": round(statistics.median(true_fps), 1),
        "learned_reward_fps_median": round(statistics.median(learned_fps), 1),
        "fps_ratio": round(ratio, 3),
        "target_ratio": TARGET,
        "meets_target": ratio >= TARGET,
    })
    print(f"\nPPO on {TASK}, {n_envs} env(s), obs normalisation {normalize_observations}, {config.timesteps} steps x {ROUNDS} rounds: true reward "
          f"{statistics.median(true_fps):,.0f} env-steps/s, learned reward {statistics.median(learned_fps):,.0f} "
          f"env-steps/s, ratio {ratio:.3f} (target >= {TARGET})")
    if os.environ.get("GENIL_BENCH_STRICT"):
        assert ratio >= TARGET, f"learned-reward PPO at {ratio:.3f}x the true-reward env-steps/s"


def _step_fps(venv, n_steps: int, rng: np.random.Generator) -> float:
    """Env steps/s of stepping ``venv`` with random actions; a learned-reward env is relabelled every rollout."""
    venv.reset()
    actions = rng.uniform(-1, 1, size=(n_steps, venv.num_envs, *venv.action_space.shape)).astype(np.float32)
    relabel = isinstance(venv, LearnedRewardVecEnv)
    started = time.perf_counter()
    for t, action in enumerate(actions, start=1):
        venv.step(action)
        if relabel and t % ROLLOUT_STEPS == 0:
            venv.pop_rewards()
    if relabel:
        venv.pop_rewards()
    return n_steps * venv.num_envs / (time.perf_counter() - started)


def test_raw_vecenv_stepping_with_and_without_the_learned_reward(benchmark):
    torch.set_num_threads(1)
    task = get_task(TASK)
    model = _reward_model(task.observation_shape)
    n_steps = 4000
    true_fps: list[float] = []
    learned_fps: list[float] = []

    def learned() -> None:
        venv = LearnedRewardVecEnv(task.make_vec_env(1, seed=0), model.per_step_rewards)
        learned_fps.append(_step_fps(venv, n_steps, np.random.default_rng(0)))
        venv.close()

    def true() -> None:
        venv = task.make_vec_env(1, seed=0)
        true_fps.append(_step_fps(venv, n_steps, np.random.default_rng(0)))
        venv.close()

    true(), learned()  # warm-up
    true_fps.clear(), learned_fps.clear()
    benchmark.pedantic(learned, setup=true, rounds=ROUNDS, iterations=1)
    ratio = statistics.median(learned_fps) / statistics.median(true_fps)
    benchmark.extra_info.update({
        "true_reward_fps_median": round(statistics.median(true_fps), 1),
        "learned_reward_fps_median": round(statistics.median(learned_fps), 1),
        "fps_ratio": round(ratio, 3),
    })
    print(f"\nraw {TASK} stepping (random actions, 1 env): true {statistics.median(true_fps):,.0f} steps/s, "
          f"with learned reward {statistics.median(learned_fps):,.0f} steps/s, ratio {ratio:.3f}")
