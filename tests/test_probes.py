"""Reward probes: scripted rollouts scored by the learned reward beside the demos."""

from __future__ import annotations

import numpy as np
import pytest

from genil.core.data import DemoSet, Trajectory
from genil.core.tasks import get_task
from genil.rl.probes import probe_metrics, probe_names, probe_results, probe_rollouts


def _constant(value: float, length: int = 10, reward: float = 0.5) -> Trajectory:
    """A trajectory whose every state is ``value`` (obs (length, 2)) and whose true reward is ``reward`` per step."""
    return Trajectory(np.full((length, 2), value, dtype=np.float32), np.zeros((length, 1)), np.full(length, reward))


def test_probe_scores_on_a_constructed_reward():
    """Reward = first state component: learned returns 10 (bad), 30 (good), 50 and 20 (probes): known ratios."""
    probes = {"zero": _constant(5.0, reward=1.0), "random": _constant(2.0, length=10, reward=-0.25)}
    metrics = probe_metrics(lambda obs: obs[:, 0], probes, bad=_constant(1.0), good=_constant(3.0))
    assert metrics == pytest.approx({
        "probe_zero_vs_good": 2.0,  # (50 - 10) / (30 - 10): prefers the probe to the good demo
        "probe_zero_learned_return": 50.0,
        "probe_zero_true_return": 10.0,
        "probe_random_vs_good": 0.5,  # (20 - 10) / (30 - 10): halfway between the demos
        "probe_random_learned_return": 20.0,
        "probe_random_true_return": -2.5,
    })


def test_demos_with_equal_learned_returns_leave_the_ratio_undefined():
    metrics = probe_metrics(lambda obs: obs[:, 0], {"zero": _constant(5.0)}, bad=_constant(1.0), good=_constant(1.0))
    assert np.isnan(metrics["probe_zero_vs_good"]) and metrics["probe_zero_learned_return"] == 50.0


def test_mujoco_probe_rollouts_are_the_scripted_policies_and_fixed_per_seed():
    task = get_task("halfcheetah")
    rollouts = probe_rollouts(task, seed=3, horizon=40)
    assert set(rollouts) == {"zero", "random", "alternating"}
    assert all(len(t) == 40 for t in rollouts.values()), "HalfCheetah never terminates: cut at the horizon"
    assert not rollouts["zero"].actions.any()
    alternating = rollouts["alternating"].actions
    np.testing.assert_array_equal(alternating[0::2], 1.0)
    np.testing.assert_array_equal(alternating[1::2], -1.0)
    random = rollouts["random"].actions
    assert (np.abs(random) <= 1.0).all() and random.std() > 0.3
    again = probe_rollouts(task, seed=3, horizon=40)
    for name, trajectory in rollouts.items():
        np.testing.assert_array_equal(again[name].observations, trajectory.observations)
    other = probe_rollouts(task, seed=4, horizon=40)
    assert not np.array_equal(other["random"].actions, random)


def test_hopper_adds_a_fallen_probe_that_lies_on_the_ground_for_the_whole_horizon():
    """Hopper terminates when it falls: ``random`` is its early end, ``fallen`` the same actions with termination
    off, so the learned reward is scored on lying down as well; HalfCheetah, which never terminates, has no
    ``fallen``."""
    hopper = get_task("hopper")
    assert hopper.terminates_when_unhealthy and not get_task("halfcheetah").terminates_when_unhealthy
    assert probe_names(hopper) == ("zero", "random", "alternating", "fallen")
    rollouts = probe_rollouts(hopper, seed=0, horizon=300)
    assert rollouts["random"].terminated and len(rollouts["random"]) < 100, "the early end"
    fallen = rollouts["fallen"]
    assert not fallen.terminated and len(fallen) == 300
    height = fallen.observations[:, 0]  # Hopper-v5's first observation: the torso's height
    assert (height[-100:] < 0.7).all(), "below Hopper's healthy height: lying, not hopping"
    scores = probe_metrics(lambda states: np.ones(len(states)), rollouts, rollouts["random"], rollouts["zero"])
    assert scores["probe_fallen_learned_return"] == 300.0


def test_atari_probes_are_noop_and_random():
    rollouts = probe_rollouts(get_task("breakout"), seed=0, horizon=30)
    assert set(rollouts) == {"noop", "random"}
    assert not rollouts["noop"].actions.any() and len(rollouts["noop"]) <= 30
    assert rollouts["noop"].observations.shape[1:] == (84, 84, 4)
    assert len(set(rollouts["random"].actions.tolist())) > 1


def test_probe_points_share_the_demos_scale_without_widening_it():
    task = get_task("halfcheetah")
    demo_set = DemoSet("halfcheetah", tuple(Trajectory(np.full((20, 17), v, dtype=np.float32), np.zeros((20, 6)),
                                                       np.full(20, v)) for v in (0.0, 1.0, 0.5, 0.25, 0.75)),
                       bad=0, good=1, unseen=(2, 3, 4))
    reward_fn = lambda obs: np.full(len(obs), 0.1)  # noqa: E731 - every state the same: a probe of 20 steps scores 2
    true = np.array([t.episode_return for t in demo_set.trajectories])
    predicted = np.array([0.0, 4.0, 1.0, 2.0, 3.0])  # the demos' and unseen learned returns, span 0..4
    metrics, points = probe_results(task, reward_fn, demo_set, 0, true, predicted)
    assert [p["role"] for p in points] == ["probe_zero", "probe_random", "probe_alternating"]
    for point in points:
        assert point["length"] == 20 and point["predicted_return"] == pytest.approx(2.0)
        assert point["predicted_norm"] == pytest.approx(1.5)  # 2 on the 0..4 scale
        assert point["true_norm"] == pytest.approx(1.0 + point["true_return"] / 20.0)  # true span 0..20, may leave [1, 2]
    assert np.isnan(metrics["probe_zero_vs_good"]), "the constant reward rates both demos alike"
