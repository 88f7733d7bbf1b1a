"""PPO env-steps per CPU-second by ``ppo.backend``, two processes at once (one per core), as the grid runs.

Each round starts two fresh processes with the same backend at the same time,
each training PPO at the ``small`` demonstrator's settings (SB3's defaults,
4 envs x 512 steps per update, ``VecNormalize`` on observations and rewards)
for ``UPDATES`` updates on one torch thread. A process's time runs from just
before its PPO is built to the end of training, so construction and the first
update's one-time costs are in it. Rounds alternate the backends, so load from
outside hits both alike. Reported per backend: env-steps per CPU-second of
each process (the figure that counts when every core runs a job) and per
wall-second; ``extra_info["ratio_per_cpu_second"]`` is numpy's median over
sb3's. Target: >= 1.5 (``meets_target``; ``GENIL_BENCH_STRICT=1`` fails below).

Run: ``python -m pytest benchmarks/test_bench_ppo_backends.py --benchmark-only -s``.
"""

from __future__ import annotations

import dataclasses
import multiprocessing
import os
import statistics

import pytest

TASKS = ("halfcheetah", "hopper")
BACKENDS = ("sb3", "numpy")
UPDATES = 6
ROUNDS = 3
TARGET = 1.5


def _train(task_name: str, backend: str, queue) -> None:
    import time

    import torch
    from stable_baselines3.common.vec_env import VecNormalize

    from genil.core.tasks import get_task
    from genil.methods.registry import preset
    from genil.rl.ppo import make_ppo

    torch.set_num_threads(1)
    task = get_task(task_name)
    demos = preset("small", task_name).demos
    venv = VecNormalize(task.make_vec_env(demos.n_envs, 0, training=True), norm_obs=True, norm_reward=True)
    wall, cpu = time.perf_counter(), time.process_time()
    model = make_ppo(task, venv, dataclasses.replace(demos.ppo, backend=backend), seed=0)
    model.learn(total_timesteps=UPDATES * demos.steps_per_update)
    steps = UPDATES * demos.steps_per_update
    queue.put((steps / (time.process_time() - cpu), steps / (time.perf_counter() - wall)))


def _round(task_name: str, backend: str) -> list[tuple[float, float]]:
    """Two processes of ``backend`` at once; their (env-steps per CPU-second, per wall-second)."""
    context = multiprocessing.get_context("spawn")
    queue = context.Queue()
    processes = [context.Process(target=_train, args=(task_name, backend, queue)) for _ in range(2)]
    for process in processes:
        process.start()
    rates = [queue.get() for _ in processes]
    for process in processes:
        process.join()
        assert process.exitcode == 0, f"a {backend} PPO process on {task_name} exited with {process.exitcode}"
    return rates


@pytest.mark.parametrize("task_name", TASKS)
def test_ppo_backends_env_steps_per_cpu_second(benchmark, task_name):
    rates: dict[str, list[tuple[float, float]]] = {backend: [] for backend in BACKENDS}

    def rounds() -> None:
        for _ in range(ROUNDS):
            for backend in BACKENDS:
                rates[backend].extend(_round(task_name, backend))

    benchmark.pedantic(rounds, rounds=1, iterations=1)
    per_cpu = {b: statistics.median(r[0] for r in rates[b]) for b in BACKENDS}
    per_wall = {b: statistics.median(r[1] for r in rates[b]) for b in BACKENDS}
    ratio = per_cpu["numpy"] / per_cpu["sb3"]
    benchmark.extra_info.update({
        "task": task_name, "updates": UPDATES, "rounds": ROUNDS, "processes_at_once": 2,
        **{f"{b}_env_steps_per_cpu_s": [round(r[0]) for r in rates[b]] for b in BACKENDS},
        **{f"{b}_env_steps_per_wall_s": [round(r[1]) for r in rates[b]] for b in BACKENDS},
        "ratio_per_cpu_second": round(ratio, 3),
        "ratio_per_wall_second": round(per_wall["numpy"] / per_wall["sb3"], 3),
        "target": TARGET, "meets_target": ratio >= TARGET,
    })
    print(f"\nPPO {task_name}, 2 processes at once, median env-steps per CPU-second: "
          + ", ".join(f"{b} {per_cpu[b]:,.0f}" for b in BACKENDS) + f" (ratio {ratio:.2f}); per wall-second: "
          + ", ".join(f"{b} {per_wall[b]:,.0f}" for b in BACKENDS))
    if os.environ.get("GENIL_BENCH_STRICT"):
        assert ratio >= TARGET, f"numpy/sb3 = {ratio:.2f} env-steps per CPU-second, below the target {TARGET}"
