"""Atari on the CPU: the CNN PPO update by memory format, and ALE's C++ vector env against the Python pipeline.

``test_cnn_ppo_env_steps_per_cpu_second``: PPO on Breakout at the ``small`` Atari demonstrator's settings
(8 envs x 128 steps, 4 epochs of minibatch 256, Nature CNN), ``ppo.channels_last`` off and on, rounds
alternating, env-steps per CPU-second of the whole ``learn`` (rollouts and update) with one torch thread, and
the CPU seconds per update spent outside the rollouts (the minibatch update).

``test_atari_env_steps_per_cpu_second``: random-action stepping of 8 Breakout envs in training mode (sticky
actions 0.25, life loss ends an episode, clipped rewards), the harness's pipeline (``Task.make_vec_env``:
gymnasium's ALE env, SB3's ``AtariWrapper``, ``VecFrameStack``) against ``ale_py.vector_env.AtariVectorEnv``
with one stepping thread, rounds alternating. CPU time counts every thread of the process. ``extra_info``
also holds the frame parity of the two pipelines' preprocessing on each game: the same actions from the
same ALE state, without sticky actions, no-op or fire resets, compared frame by frame (max |difference| in
grey levels, most pixels differing in one frame).

Run: ``python -m pytest benchmarks/test_bench_atari.py --benchmark-only -s``.
"""

from __future__ import annotations

import dataclasses
import time

import numpy as np
import pytest
import torch

from genil.core.tasks import ATARI_FRAME_SKIP, ATARI_SCREEN, get_task
from genil.methods.registry import preset
from genil.rl.ppo import make_ppo

ROUNDS = 3
ENV_STEPS = 2000  # per stepping round, over 8 envs
ALE_GAMES = {"breakout": "breakout", "beamrider": "beam_rider", "spaceinvaders": "space_invaders"}


def _cpu_rate(run, steps: int) -> float:
    started = time.process_time()
    run()
    return steps / (time.process_time() - started)


def _ppo_rate(channels_last: bool, updates: int) -> tuple[float, float]:
    """(env-steps per CPU-second of ``learn``, CPU seconds per PPO update spent outside the rollouts)."""
    from stable_baselines3.common.callbacks import BaseCallback

    class RolloutClock(BaseCallback):
        seconds = 0.0

        def _on_rollout_start(self) -> None:
            self.started = time.process_time()

        def _on_rollout_end(self) -> None:
            self.seconds += time.process_time() - self.started

        def _on_step(self) -> bool:
            return True

    task = get_task("breakout")
    demos = preset("small", "breakout").demos
    ppo = dataclasses.replace(demos.ppo, channels_last=channels_last)
    model = make_ppo(task, task.make_vec_env(demos.n_envs, 0, training=True), ppo, seed=0)
    steps = updates * demos.n_envs * ppo.n_steps
    clock = RolloutClock()
    started = time.process_time()
    model.learn(total_timesteps=steps, callback=clock)
    seconds = time.process_time() - started
    return steps / seconds, (seconds - clock.seconds) / updates


def test_cnn_ppo_env_steps_per_cpu_second(benchmark):
    torch.set_num_threads(1)
    _ppo_rate(True, updates=1)  # imports and first-call costs out
    rates: dict[bool, list[float]] = {False: [], True: []}
    update_seconds: dict[bool, list[float]] = {False: [], True: []}

    def one_round():
        for channels_last in (False, True):
            rate, seconds = _ppo_rate(channels_last, updates=2)
            rates[channels_last].append(rate)
            update_seconds[channels_last].append(seconds)

    benchmark.pedantic(one_round, rounds=ROUNDS, iterations=1)
    medians = {k: float(np.median(v)) for k, v in rates.items()}
    update = {k: float(np.median(v)) for k, v in update_seconds.items()}
    for channels_last, name in ((False, "contiguous"), (True, "channels_last")):
        benchmark.extra_info[f"{name}_env_steps_per_cpu_s"] = [round(r, 1) for r in rates[channels_last]]
        benchmark.extra_info[f"{name}_update_cpu_s"] = [round(r, 2) for r in update_seconds[channels_last]]
    benchmark.extra_info["ratio_channels_last"] = round(medians[True] / medians[False], 3)
    print(f"\nBreakout CNN PPO, env-steps per CPU-second: contiguous {medians[False]:,.0f}, "
          f"channels-last {medians[True]:,.0f} ({medians[True] / medians[False]:.2f}x); CPU seconds per "
          f"minibatch update: {update[False]:.2f} and {update[True]:.2f}")


def _frame_parity(name: str, steps: int = 1000) -> tuple[int, int]:
    """(max |grey difference|, most pixels differing in one frame) of the two preprocessings on one action stream."""
    import gymnasium as gym
    from ale_py.vector_env import AtariVectorEnv
    from stable_baselines3.common.atari_wrappers import MaxAndSkipEnv, WarpFrame

    task = get_task(name)
    python = WarpFrame(MaxAndSkipEnv(gym.make(task.env_id, frameskip=1, repeat_action_probability=0.0),
                                     skip=ATARI_FRAME_SKIP), ATARI_SCREEN, ATARI_SCREEN)
    vector = AtariVectorEnv(ALE_GAMES[name], 1, repeat_action_probability=0.0, noop_max=0, stack_num=1,
                            frameskip=ATARI_FRAME_SKIP, episodic_life=False, reward_clipping=False,
                            use_fire_reset=False, num_threads=1)
    first, _ = python.reset(seed=0)
    other, _ = vector.reset(seed=0)
    pairs = [(first, other)]
    rng = np.random.default_rng(0)
    for _ in range(steps):
        action = int(rng.integers(python.action_space.n))
        first, reward, terminated, truncated, _ = python.step(action)
        other, other_reward, other_terminated, _, _ = vector.step(np.array([action]))
        assert reward == other_reward[0] and terminated == other_terminated[0], "the games diverged"
        pairs.append((first, other))
        if terminated or truncated:
            break
    python.close()
    vector.close()
    gaps = [np.abs(a[..., 0].astype(int) - b[0, 0].astype(int)) for a, b in pairs]
    return int(max(g.max() for g in gaps)), int(max((g > 0).sum() for g in gaps))


def test_atari_env_steps_per_cpu_second(benchmark):
    pytest.importorskip("ale_py.vector_env")
    from ale_py.vector_env import AtariVectorEnv

    task = get_task("breakout")
    python = task.make_vec_env(8, 0, training=True)
    vector = AtariVectorEnv("breakout", 8, repeat_action_probability=task.sticky_action_probability,
                            frameskip=ATARI_FRAME_SKIP, episodic_life=True, reward_clipping=True, num_threads=1)
    python.reset()
    vector.reset(seed=0)
    rng = np.random.default_rng(0)
    rates: dict[str, list[float]] = {"python": [], "ale_vector": []}

    def stepping(step):
        for _ in range(ENV_STEPS // 8):
            step(rng.integers(4, size=8))

    def one_round():
        rates["python"].append(_cpu_rate(lambda: stepping(python.step), ENV_STEPS))
        rates["ale_vector"].append(_cpu_rate(lambda: stepping(vector.step), ENV_STEPS))

    benchmark.pedantic(one_round, rounds=ROUNDS, iterations=1)
    python.close()
    vector.close()
    medians = {k: float(np.median(v)) for k, v in rates.items()}
    parity = {name: _frame_parity(name) for name in ALE_GAMES}
    benchmark.extra_info.update({
        **{f"{k}_env_steps_per_cpu_s": [round(r, 1) for r in v] for k, v in rates.items()},
        "ratio_ale_vector": round(medians["ale_vector"] / medians["python"], 3),
        "frame_parity_max_grey_diff_and_pixels": parity,
    })
    print(f"\nBreakout stepping, env-steps per CPU-second: python pipeline {medians['python']:,.0f}, "
          f"ALE vector env {medians['ale_vector']:,.0f} ({medians['ale_vector'] / medians['python']:.2f}x); "
          f"frame parity (max grey difference, pixels): {parity}")
