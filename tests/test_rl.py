import numpy as np
import pytest
import torch

from genil.rl import LearnedRewardVecEnv, evaluate
from genil.tasks import get_task


def test_learned_reward_uses_the_arrival_state_and_keeps_the_true_reward():
    task = get_task("hopper")
    venv = task.make_vec_env(2, seed=0, max_episode_steps=5)
    seen = []

    def reward_fn(states):
        seen.append(states.copy())
        return states[:, 0] * 10.0

    wrapped = LearnedRewardVecEnv(venv, reward_fn, normalize=False)
    wrapped.reset()
    for _step in range(5):
        obs, reward, done, info = wrapped.step(np.zeros((2, 3), dtype=np.float32))
    assert done.all(), "the 5-step time limit ends both episodes"
    terminal = np.stack([i["terminal_observation"] for i in info])
    np.testing.assert_allclose(seen[-1], terminal)  # not the reset observation in obs
    assert not np.allclose(obs, terminal)
    np.testing.assert_allclose(reward, terminal[:, 0] * 10.0, rtol=1e-6)
    assert all("true_reward" in i for i in info)
    wrapped.close()


def test_one_batched_reward_call_per_step_for_all_envs():
    calls = []
    venv = get_task("halfcheetah").make_vec_env(3, seed=0)
    wrapped = LearnedRewardVecEnv(venv, lambda s: calls.append(s.shape) or np.zeros(len(s)), normalize=False)
    wrapped.reset()
    for _ in range(4):
        wrapped.step(np.zeros((3, 6), dtype=np.float32))
    assert calls == [(3, 17)] * 4
    wrapped.close()


def test_control_cost_and_normalisation():
    venv = get_task("halfcheetah").make_vec_env(1, seed=0)
    wrapped = LearnedRewardVecEnv(venv, lambda s: np.ones(len(s)), control_cost_weight=0.5, normalize=False)
    wrapped.reset()
    _, reward, *_ = wrapped.step(np.full((1, 6), 0.5, dtype=np.float32))
    assert reward[0] == pytest.approx(1.0 - 0.5 * 6 * 0.25)
    normalized = LearnedRewardVecEnv(get_task("halfcheetah").make_vec_env(1, seed=0), lambda s: np.full(len(s), 100.0))
    normalized.reset()
    rewards = [normalized.step(np.zeros((1, 6), dtype=np.float32))[1][0] for _ in range(200)]
    assert 0 < rewards[-1] < 1.0, "scaled by the running std of the discounted return, sign kept"


def test_evaluate_reports_the_sum_of_true_rewards():
    task = get_task("hopper")
    evaluation = evaluate(task, lambda obs: np.zeros((1, 3), dtype=np.float32), 2, seed=3, max_episode_steps=30)
    assert evaluation.returns.shape == (2,) and (evaluation.lengths <= 30).all()
    # Hopper's reward is ~1 alive bonus per step: the return is close to the episode length, not a position.
    assert np.all(np.abs(evaluation.returns - evaluation.lengths) < 0.5 * evaluation.lengths)


@pytest.mark.parametrize("ensemble_size", [1, 3])
def test_batched_reward_is_the_ensemble_mean(ensemble_size):
    from genil.reward import RewardConfig, RewardModel
    from genil.rl import batched_reward

    model = RewardModel("mlp", (17,), None, RewardConfig(hidden_size=32, ensemble_size=ensemble_size))
    states = np.random.default_rng(0).normal(size=(6, 17))
    members = np.stack([model.members[k](torch.as_tensor(states, dtype=torch.float32)).detach().numpy()
                        for k in range(ensemble_size)])
    np.testing.assert_allclose(batched_reward(model)(states), members.mean(axis=0), rtol=1e-5, atol=1e-6)
