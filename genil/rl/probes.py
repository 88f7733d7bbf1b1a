"""Reward probes: the learned return of simple scripted rollouts, beside the demos' learned returns.

Cheap (no PPO) and part of the extrapolation stage. Each task has a fixed set
of probe policies, rolled out once per (task, seed) with seeds derived from
both, so every method of a seed scores the same rollouts:

* MuJoCo: ``zero`` (all-zero actions: stand still), ``random`` (uniform in the
  action box) and ``alternating`` (every action dimension at its bound, the
  sign flipping every step: maximal-magnitude flailing);
* MuJoCo tasks that end when the body falls (Hopper) add ``fallen``: the
  ``random`` actions in the same env with termination off, so after its fall
  the body lies (or flails) on the ground for the whole horizon. There the
  ``random`` probe is the *early end*: its episode terminates within tens of
  steps. Together they show the learned reward's per-step level: a reward
  that rates ``fallen`` near or above the good demo pays for lying down, and
  one that rates the early end above the bad demo pays for falling sooner;
* Atari: ``noop`` (action 0) and ``random`` (uniform over the actions).

Each probe is one episode, cut at the longer demo's length, so a probe and the
demos are scored over comparable horizons (and an Atari no-op episode ends).

Rows per probe (stage ``extrapolation``): ``probe_<name>_vs_good`` =
``(L(probe) - L(bad)) / (L(good) - L(bad))`` with ``L`` the learned return
(sum of the learned per-state reward): 0 means the learned reward rates the
probe like the bad demo, 1 like the good demo, above 1 it prefers the probe to
the good demo (a reward PPO can satisfy by doing that); NaN when the two demos
get the same learned return. Also ``probe_<name>_learned_return`` and
``probe_<name>_true_return``. Figure 3 draws the probes as extra points.
"""

from __future__ import annotations

import itertools
from collections.abc import Callable

import numpy as np
from gymnasium import spaces

from genil.core.data import DemoSet, Trajectory
from genil.core.tasks import Task
from genil.infra.seeding import derive_seed, make_rng
from genil.rl.rollouts import Act, record_episodes

MUJOCO_PROBES = ("zero", "random", "alternating")
FALLING_PROBES = ("fallen",)
"""Added on tasks that terminate when unhealthy: actions as ``random``, with termination off."""
ATARI_PROBES = ("noop", "random")
ROLE_PREFIX = "probe_"
"""Probe points in ``extrapolation_points`` have role ``probe_<name>``."""

RewardFn = Callable[[np.ndarray], np.ndarray]


def probe_names(task: Task) -> tuple[str, ...]:
    if task.domain == "atari":
        return ATARI_PROBES
    return MUJOCO_PROBES + FALLING_PROBES if task.terminates_when_unhealthy else MUJOCO_PROBES


def probe_policy(name: str, action_space: spaces.Space, rng: np.random.Generator) -> Act:
    """The probe ``name`` for one env: obs (1, *obs_shape) -> action (1, *action_shape)."""
    if isinstance(action_space, spaces.Discrete):
        if name == "noop":
            return lambda obs: np.zeros(1, dtype=np.int64)
        if name == "random":
            return lambda obs: rng.integers(action_space.n, size=1)
    elif isinstance(action_space, spaces.Box):
        low, high = action_space.low[None], action_space.high[None]
        if name == "zero":
            return lambda obs: np.zeros_like(low)
        if name in ("random", *FALLING_PROBES):
            return lambda obs: rng.uniform(low, high).astype(low.dtype)
        if name == "alternating":
            steps = itertools.count()
            return lambda obs: high.copy() if next(steps) % 2 == 0 else low.copy()
    raise ValueError(f"no probe {name!r} for action space {action_space}")


def probe_rollouts(task: Task, seed: int, horizon: int) -> dict[str, Trajectory]:
    """One episode per probe of ``task``, at most ``horizon`` steps; the same for the same (task, seed)."""
    rollouts = {}
    for name in probe_names(task):
        env_seed = derive_seed("probe", task.name, seed, name)
        venv = task.make_vec_env(1, env_seed, max_episode_steps=horizon, terminate=name not in FALLING_PROBES)
        try:
            act = probe_policy(name, venv.action_space, make_rng("probe", task.name, seed, name))
            rollouts[name] = record_episodes(venv, act, 1, seed=env_seed, label=f"probe {name}")[0]
        finally:
            venv.close()
    return rollouts


def probe_metrics(reward_fn: RewardFn, probes: dict[str, Trajectory], bad: Trajectory, good: Trajectory) -> dict[str, float]:
    """The tidy metrics of the probes under ``reward_fn``: (T, *obs_shape) -> (T,) per-state learned reward."""

    def learned(trajectory: Trajectory) -> float:
        return float(np.asarray(reward_fn(trajectory.observations), dtype=np.float64).sum())

    low, high = learned(bad), learned(good)
    metrics = {}
    for name, trajectory in probes.items():
        value = learned(trajectory)
        metrics[f"probe_{name}_vs_good"] = (value - low) / (high - low) if high != low else float("nan")
        metrics[f"probe_{name}_learned_return"] = value
        metrics[f"probe_{name}_true_return"] = trajectory.episode_return
    return metrics


def _scale(x: float, reference: np.ndarray) -> float:
    """``x`` on the [1, 2] scale of ``reference`` (Figure 3's), without widening it: may fall outside."""
    low, high = float(np.min(reference)), float(np.max(reference))
    return 1.0 + (x - low) / (high - low) if high != low else float("nan")


def probe_results(task: Task, reward_fn: RewardFn, demo_set: DemoSet, seed: int,
                  reference_true: np.ndarray, reference_predicted: np.ndarray) -> tuple[dict[str, float], list[dict]]:
    """Metrics and Figure 3 points of the task's probes for one learned reward.

    ``reference_true`` / ``reference_predicted``: (n,) true and learned returns
    of the demos and unseen trajectories, whose range scales the points.
    """
    bad, good = demo_set.trajectories[demo_set.bad], demo_set.trajectories[demo_set.good]
    probes = probe_rollouts(task, seed, max(len(bad), len(good)))
    metrics = probe_metrics(reward_fn, probes, bad, good)
    points = []
    for name, trajectory in probes.items():
        true, predicted = trajectory.episode_return, metrics[f"probe_{name}_learned_return"]
        points.append({
            "role": f"{ROLE_PREFIX}{name}", "checkpoint": -1, "episode": 0, "length": len(trajectory),
            "true_return": true, "predicted_return": predicted,
            "true_norm": _scale(true, reference_true), "predicted_norm": _scale(predicted, reference_predicted),
        })
    return metrics, points
