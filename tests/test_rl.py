import dataclasses

import numpy as np
import pytest
import torch

import genil.rl as rl
from genil.config import preset
from genil.demos import record_episodes
from genil.reward import RewardConfig, RewardModel
from genil.rl import LearnedRewardVecEnv, RelabelRollout, evaluate
from genil.tasks import get_task


def _step(wrapped, n_steps, action):
    return [wrapped.step(action) for _ in range(n_steps)]


def test_learned_reward_uses_the_arrival_state_and_keeps_the_true_reward():
    task = get_task("hopper")
    wrapped = LearnedRewardVecEnv(task.make_vec_env(2, seed=0, max_episode_steps=5),
                                  lambda states: states[:, 0] * 10.0, normalize=False)
    wrapped.reset()
    steps = _step(wrapped, 5, np.zeros((2, 3), dtype=np.float32))
    obs, placeholder, done, info = steps[-1]
    assert done.all(), "the 5-step time limit ends both episodes"
    assert not placeholder.any(), "PPO sees a zero placeholder until the rollout is relabelled"
    terminal = np.stack([i["terminal_observation"] for i in info])
    assert not np.allclose(obs, terminal)
    rewards = wrapped.pop_rewards()
    assert rewards.shape == (5, 2) and rewards.dtype == np.float32
    np.testing.assert_allclose(rewards[-1], terminal[:, 0] * 10.0, rtol=1e-6)  # not the reset observation
    np.testing.assert_allclose(rewards[0], steps[0][0][:, 0] * 10.0, rtol=1e-6)
    assert all("true_reward" in i for i in info)
    assert wrapped.recorded_steps == 0 and wrapped.pop_rewards().shape == (0, 2)
    wrapped.close()


def test_one_reward_call_per_rollout_for_all_envs_and_steps():
    calls = []
    wrapped = LearnedRewardVecEnv(get_task("halfcheetah").make_vec_env(3, seed=0),
                                  lambda s: calls.append(s.shape) or np.zeros(len(s)), normalize=False)
    wrapped.reset()
    _step(wrapped, 4, np.zeros((3, 6), dtype=np.float32))
    assert calls == [] and wrapped.recorded_steps == 4
    wrapped.pop_rewards()
    assert calls == [(12, 17)]
    wrapped.close()


def test_control_cost_is_subtracted_per_env():
    wrapped = LearnedRewardVecEnv(get_task("halfcheetah").make_vec_env(2, seed=0), lambda s: np.ones(len(s)),
                                  control_cost_weight=0.5, normalize=False)
    wrapped.reset()
    wrapped.step(np.array([[0.5] * 6, [0.0] * 6], dtype=np.float32))
    np.testing.assert_allclose(wrapped.pop_rewards(), [[1.0 - 0.5 * 6 * 0.25, 1.0]])
    wrapped.close()


def test_normalisation_matches_a_step_by_step_running_std():
    """Scaled by the std of all discounted returns so far, updated in time order, across pop_rewards calls."""
    gamma, n_envs = 0.9, 2
    rng = np.random.default_rng(0)
    states = []

    def reward_fn(s):
        states.append(np.asarray(s, dtype=np.float64).copy())
        return s[:, 0] * 3.0 + 1.0

    wrapped = LearnedRewardVecEnv(get_task("hopper").make_vec_env(n_envs, seed=0, max_episode_steps=7),
                                  reward_fn, gamma=gamma)
    wrapped.reset()
    got, dones = [], []
    for chunk in (6, 11):
        for _ in range(chunk):
            dones.append(wrapped.step(rng.uniform(-1, 1, size=(n_envs, 3)).astype(np.float32))[2])
        got.append(wrapped.pop_rewards())
    got = np.concatenate(got)
    raw = np.concatenate(states)[:, 0].reshape(len(got), n_envs) * 3.0 + 1.0
    running, seen, expected = np.zeros(n_envs), [], []
    for t in range(len(raw)):
        running = running * gamma + raw[t]
        seen.extend(running)
        expected.append(raw[t] / np.sqrt(np.var(seen) + 1e-8))
        running = np.where(dones[t], 0.0, running)
    assert any(d.any() for d in dones), "episodes end inside the window, so resets are exercised"
    np.testing.assert_allclose(got, np.array(expected), rtol=1e-5)
    assert (np.sign(got) == np.sign(raw)).all(), "no mean is subtracted: the reward's sign survives"
    wrapped.close()


def test_ppo_rollout_is_relabelled_with_the_learned_reward(monkeypatch):
    """After a rollout, the buffer holds learned rewards and returns/advantages recomputed from them."""
    task = get_task("hopper")
    config = dataclasses.replace(preset("smoke", "hopper").policy, normalize_reward=False, control_cost_weight=0.0)
    model = RewardModel("mlp", task.observation_shape, None, RewardConfig(hidden_size=8))
    seen = {}

    class Inspect(RelabelRollout):
        def _on_rollout_end(self):
            super()._on_rollout_end()
            buffer = self.model.rollout_buffer
            seen["rewards"], seen["returns"] = buffer.rewards.copy(), buffer.returns.copy()
            seen["advantages"], seen["values"] = buffer.advantages.copy(), buffer.values.copy()

    monkeypatch.setattr(rl, "RelabelRollout", Inspect)
    rl.train_policy(task, config, seed=0, log=lambda _m: None, reward_fn=model.per_step_rewards)
    assert seen, "the relabelling callback ran"
    assert np.abs(seen["rewards"]).max() > 0
    np.testing.assert_allclose(seen["returns"], seen["advantages"] + seen["values"], rtol=1e-5, atol=1e-6)
    assert not np.allclose(seen["advantages"], 0.0)


def test_a_recorded_step_count_that_does_not_match_the_rollout_is_an_error():
    wrapped = LearnedRewardVecEnv(get_task("hopper").make_vec_env(1, seed=0), lambda s: np.zeros(len(s)))
    callback = RelabelRollout(wrapped)

    class FakePPO:
        class rollout_buffer:
            buffer_size = 3

    callback.model = FakePPO()
    wrapped.reset()
    wrapped.step(np.zeros((1, 3), dtype=np.float32))
    with pytest.raises(RuntimeError, match="recorded 1 env steps for a rollout of 3"):
        callback._on_rollout_end()
    wrapped.close()


def test_evaluate_reports_the_sum_of_true_rewards():
    task = get_task("hopper")
    evaluation = evaluate(task, lambda obs: np.zeros((1, 3), dtype=np.float32), 2, seed=3, max_episode_steps=30)
    assert evaluation.returns.shape == (2,) and (evaluation.lengths <= 30).all()
    # Hopper's reward is ~1 alive bonus per step: the return is close to the episode length, not a position.
    assert np.all(np.abs(evaluation.returns - evaluation.lengths) < 0.5 * evaluation.lengths)


def test_evaluate_and_recorded_episodes_see_the_same_episodes():
    task, seed = get_task("hopper"), 4
    zero_action = lambda obs: np.zeros((1, 3), dtype=np.float32)  # noqa: E731 - a deterministic policy
    evaluation = evaluate(task, zero_action, 3, seed=seed, max_episode_steps=25)
    venv = task.make_vec_env(1, seed, max_episode_steps=25)
    recorded = record_episodes(venv, zero_action, 3, seed=seed)
    venv.close()
    np.testing.assert_array_equal(evaluation.lengths, [len(t) for t in recorded])
    np.testing.assert_allclose(evaluation.returns, [t.episode_return for t in recorded], rtol=1e-12)
    # Step 0 records the reset observation: the one the first action was chosen on.
    fresh = task.make_vec_env(1, seed, max_episode_steps=25)
    np.testing.assert_array_equal(recorded[0].observations[0], fresh.reset()[0].astype(np.float32))
    fresh.close()


def test_episodes_need_a_single_env_vec_env():
    venv = get_task("hopper").make_vec_env(2, 0)
    with pytest.raises(ValueError, match="one env, got 2"):
        record_episodes(venv, lambda obs: np.zeros((2, 3), dtype=np.float32), 1)
    venv.close()


@pytest.mark.parametrize("ensemble_size", [1, 3])
def test_the_reward_fn_given_to_ppo_is_the_ensemble_mean(ensemble_size):
    model = RewardModel("mlp", (17,), None, RewardConfig(hidden_size=32, ensemble_size=ensemble_size))
    states = np.random.default_rng(0).normal(size=(6, 17)).astype(np.float32)
    members = np.stack([model.members[k](torch.as_tensor(states)).detach().numpy() for k in range(ensemble_size)])
    np.testing.assert_allclose(model.per_step_rewards(states), members.mean(axis=0), rtol=1e-5, atol=1e-6)
