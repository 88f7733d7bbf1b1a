"""PPO env-steps/s on HalfCheetah by number of envs, at equal steps per update (the demonstrator's PPO).

Every case is the ``small`` MuJoCo demonstrator's PPO (SB3's defaults with
``VecNormalize`` on observations and rewards) with 2048 env steps per update
split over ``n_envs`` envs (``n_steps = 2048 / n_envs``), so one update sees
the same number of samples and does the same minibatch work in every case;
only how the samples are collected changes. Cases: ``DummyVecEnv`` with 1, 4
and 8 envs, and ``SubprocVecEnv`` (forkserver) with 4. One torch thread.
Goal: >= 1,600 env-steps/s per process (``extra_info["meets_goal"]``; set
``GENIL_BENCH_STRICT=1`` to fail below it).

Run: ``python -m pytest benchmarks/test_bench_ppo_envs.py --benchmark-only -s``.
"""

from __future__ import annotations

import dataclasses
import os
import time

import pytest
import torch

from genil.core.tasks import get_task
from genil.methods.registry import preset
from genil.rl.ppo import make_ppo

TASK = "halfcheetah"
STEPS_PER_UPDATE = 2048
UPDATES = 3
GOAL = 1600.0


def _venv(task, n_envs: int, subprocess: bool):
    from stable_baselines3.common.monitor import Monitor
    from stable_baselines3.common.vec_env import SubprocVecEnv, VecNormalize

    if subprocess:
        venv = SubprocVecEnv([lambda: Monitor(task.make_env(training=True)) for _ in range(n_envs)],
                             start_method="forkserver")
        venv.seed(0)
    else:
        venv = task.make_vec_env(n_envs, 0, training=True)
    return VecNormalize(venv, norm_obs=True, norm_reward=True)


def _fps(n_envs: int, subprocess: bool, updates: int) -> float:
    task = get_task(TASK)
    ppo = dataclasses.replace(preset("small", TASK).demos.ppo, n_steps=STEPS_PER_UPDATE // n_envs)
    venv = _venv(task, n_envs, subprocess)
    model = make_ppo(task, venv, ppo, seed=0)
    started = time.perf_counter()
    model.learn(total_timesteps=updates * STEPS_PER_UPDATE)
    seconds = time.perf_counter() - started
    venv.close()
    return updates * STEPS_PER_UPDATE / seconds


@pytest.mark.parametrize(("n_envs", "subprocess"), [(1, False), (4, False), (8, False), (4, True)],
                         ids=["dummy-1env", "dummy-4envs", "dummy-8envs", "subproc-4envs"])
def test_ppo_env_steps_per_second_by_env_count(benchmark, n_envs, subprocess):
    torch.set_num_threads(1)
    _fps(n_envs, subprocess, updates=1)  # one-time costs (imports, MuJoCo, worker start-up) out
    rates: list[float] = []
    benchmark.pedantic(lambda: rates.append(_fps(n_envs, subprocess, UPDATES)), rounds=2, iterations=1)
    best = max(rates)
    benchmark.extra_info.update({
        "task": TASK, "n_envs": n_envs, "vec_env": "SubprocVecEnv" if subprocess else "DummyVecEnv",
        "steps_per_update": STEPS_PER_UPDATE, "updates": UPDATES, "env_steps_per_s": [round(r, 1) for r in rates],
        "goal": GOAL, "meets_goal": best >= GOAL,
    })
    print(f"\nPPO {TASK}, {'SubprocVecEnv' if subprocess else 'DummyVecEnv'} x {n_envs}, "
          f"{STEPS_PER_UPDATE} steps/update: {', '.join(f'{r:,.0f}' for r in rates)} env-steps/s")
    if os.environ.get("GENIL_BENCH_STRICT"):
        assert best >= GOAL, f"{best:,.0f} env-steps/s, below the goal of {GOAL:,.0f}"
