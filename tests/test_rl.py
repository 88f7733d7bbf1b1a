import dataclasses

import numpy as np
import pytest
import torch
from stable_baselines3 import PPO
from stable_baselines3.common.vec_env import VecNormalize

import genil.rl.policy_training as rl
from genil.core.reward.config import RewardConfig
from genil.core.reward.model import RewardModel
from genil.core.tasks import get_task
from genil.infra.errors import ConfigError
from genil.methods.registry import preset
from genil.rl.learned_reward_env import LearnedRewardVecEnv, RelabelRollout
from genil.rl.policy_training import LATE_FRACTION, TrainedPolicy, evaluate
from genil.rl.ppo_numpy import NumpyPPO
from genil.rl.rollouts import record_episodes


def _step(wrapped, n_steps, action):
    return [wrapped.step(action) for _ in range(n_steps)]


def test_learned_reward_uses_the_arrival_state_and_keeps_the_true_reward():
    task = get_task("hopper")
    wrapped = LearnedRewardVecEnv(task.make_vec_env(2, seed=0, max_episode_steps=5),
                                  lambda states: states[:, 0] * 10.0, scaling="none")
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
                                  lambda s: calls.append(s.shape) or np.zeros(len(s)), scaling="none")
    wrapped.reset()
    _step(wrapped, 4, np.zeros((3, 6), dtype=np.float32))
    assert calls == [] and wrapped.recorded_steps == 4
    wrapped.pop_rewards()
    assert calls == [(12, 17)]
    wrapped.close()


def test_control_cost_is_subtracted_per_env():
    wrapped = LearnedRewardVecEnv(get_task("halfcheetah").make_vec_env(2, seed=0), lambda s: np.ones(len(s)),
                                  control_cost_weight=0.5, scaling="none")
    wrapped.reset()
    wrapped.step(np.array([[0.5] * 6, [0.0] * 6], dtype=np.float32))
    np.testing.assert_allclose(wrapped.pop_rewards(), [[1.0 - 0.5 * 6 * 0.25, 1.0]])
    wrapped.close()


def test_return_std_scaling_matches_a_step_by_step_running_std_and_control_cost_comes_after():
    """Scaled by the std of all discounted learned returns so far, updated in time order, across pop_rewards calls;
    the control cost and alive bonus are added after scaling, unscaled."""
    gamma, n_envs, weight, bonus = 0.9, 2, 0.3, 0.5
    rng = np.random.default_rng(0)
    states = []

    def reward_fn(s):
        states.append(np.asarray(s, dtype=np.float64).copy())
        return s[:, 0] * 3.0 + 1.0

    wrapped = LearnedRewardVecEnv(get_task("hopper").make_vec_env(n_envs, seed=0, max_episode_steps=7),
                                  reward_fn, gamma=gamma, control_cost_weight=weight, alive_bonus=bonus)
    wrapped.reset()
    got, dones, actions = [], [], []
    for chunk in (6, 11):
        for _ in range(chunk):
            actions.append(rng.uniform(-1, 1, size=(n_envs, 3)).astype(np.float32))
            dones.append(wrapped.step(actions[-1])[2])
        got.append(wrapped.pop_rewards())
    got = np.concatenate(got)
    raw = np.concatenate(states)[:, 0].reshape(len(got), n_envs) * 3.0 + 1.0
    cost = weight * np.square(np.stack(actions).astype(np.float64)).sum(axis=2)
    running, seen, expected = np.zeros(n_envs), [], []
    for t in range(len(raw)):
        running = running * gamma + raw[t]
        seen.extend(running)
        expected.append(raw[t] / np.sqrt(np.var(seen) + 1e-8) - cost[t] + bonus)
        running = np.where(dones[t], 0.0, running)
    assert any(d.any() for d in dones), "episodes end inside the window, so resets are exercised"
    np.testing.assert_allclose(got, np.array(expected), rtol=1e-5)
    np.testing.assert_allclose(wrapped.reward_per_step, [got[:6].mean(), got[6:].mean()], rtol=1e-5)
    wrapped.close()


@pytest.mark.parametrize(("levels", "expected"), [([], None), ([3.0], 3.0), ([1.0] * 8 + [2.0, 4.0], 3.0),
                                                  ([5.0] * 9 + [2.0, 3.0, 4.0], 3.0)])
def test_a_runs_ppo_reward_level_is_the_mean_over_the_last_fifth_of_its_rollouts(levels, expected):
    """LATE_FRACTION = 0.2 of the rollouts, rounded up, at least one; None when PPO trained on the true reward."""
    assert LATE_FRACTION == 0.2
    trained = TrainedPolicy(model=None, reward_per_step=levels)
    assert trained.late_reward_per_step() == (None if expected is None else pytest.approx(expected))


def test_return_std_scaling_keeps_the_sign():
    wrapped = LearnedRewardVecEnv(get_task("hopper").make_vec_env(1, seed=0), lambda s: s[:, 1] * 5.0 - 0.1)
    wrapped.reset()
    for _ in range(20):
        wrapped.step(np.full((1, 3), 0.5, dtype=np.float32))
    raw = np.concatenate(wrapped._arrived)[:, 1] * 5.0 - 0.1
    got = wrapped.pop_rewards()[:, 0]
    assert (np.sign(got) == np.sign(raw)).all() and (raw < 0).any(), "no mean is subtracted: the reward's sign survives"
    wrapped.close()


def _rms_var(batch, count=1e-4, mean=0.0, var=1.0):
    """SB3 RunningMeanStd's variance after one update with ``batch``, written out (parallel-variance formula)."""
    n, batch_mean, batch_var = len(batch), np.mean(batch), np.var(batch)
    delta, total = batch_mean - mean, count + n
    return (var * count + batch_var * n + delta**2 * count * n / total) / total


def test_step_std_clip_on_a_hand_computed_three_step_rollout():
    """Two members, one env, three steps: member A is scaled by its own std, member B's tiny spread makes every
    scaled reward exceed the clip; the control cost and alive bonus are added after scaling and clipping."""
    member_a, member_b = np.array([1.0, 2.0, 3.0]), np.array([-5.0, -5.1, -5.2])
    actions = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 0.0], [1.0, 1.0, 0.0]], dtype=np.float32)  # ||a||^2 = 1, 0, 2
    weight, bonus = 0.5, 1.0

    def reward_fn(states):
        assert states.shape == (3, 11)
        return np.stack([member_a, member_b])

    wrapped = LearnedRewardVecEnv(get_task("hopper").make_vec_env(1, seed=0), reward_fn, scaling="step_std_clip",
                                  control_cost_weight=weight, alive_bonus=bonus)
    wrapped.reset()
    for action in actions:
        wrapped.step(action[None])
    got = wrapped.pop_rewards()[:, 0]
    # A: var after one update with [1, 2, 3] is (1e-4 + 3 * 2/3 + 2^2 * 1e-4 * 3 / 3.0001) / 3.0001 = 0.666811...
    std_a = np.sqrt((1e-4 + 2.0 + 4.0 * 1e-4 * 3 / 3.0001) / 3.0001 + 1e-8)
    assert std_a == pytest.approx(0.816585, abs=1e-6) and std_a == pytest.approx(np.sqrt(_rms_var(member_a) + 1e-8))
    # B: std ~0.087, so -5 / 0.087 ~ -57: clipped to -10 at every step.
    assert (member_b / np.sqrt(_rms_var(member_b) + 1e-8) < -10).all()
    expected = (member_a / std_a + -10.0) / 2 - weight * np.array([1.0, 0.0, 2.0]) + bonus
    np.testing.assert_allclose(got, expected, rtol=1e-6)
    # The old order (cost subtracted before scaling) would give another answer.
    assert not np.allclose(got, (member_a - weight * np.array([1.0, 0.0, 2.0])) / std_a / 2 - 5.0 + bonus)
    wrapped.close()


def test_step_std_clip_statistics_persist_across_rollouts():
    outputs = iter([np.array([[1.0, 2.0]]), np.array([[4.0, 8.0]])])
    wrapped = LearnedRewardVecEnv(get_task("hopper").make_vec_env(1, seed=0), lambda s: next(outputs),
                                  scaling="step_std_clip")
    wrapped.reset()
    got = []
    for _ in range(2):
        for _ in range(2):
            wrapped.step(np.zeros((1, 3), dtype=np.float32))
        got.append(wrapped.pop_rewards()[:, 0])
    first_var = _rms_var([1.0, 2.0])
    first_mean = (1.0 + 2.0) / (2 + 1e-4)
    second_var = _rms_var([4.0, 8.0], count=2 + 1e-4, mean=first_mean, var=first_var)
    np.testing.assert_allclose(got[0], np.clip(np.array([1.0, 2.0]) / np.sqrt(first_var + 1e-8), -10, 10), rtol=1e-6)
    np.testing.assert_allclose(got[1], np.clip(np.array([4.0, 8.0]) / np.sqrt(second_var + 1e-8), -10, 10), rtol=1e-6)
    wrapped.close()


def test_unknown_reward_scaling_is_refused():
    with pytest.raises(ConfigError, match="policy.reward_scaling must be one of return_std, step_std_clip, none"):
        dataclasses.replace(preset("smoke", "hopper").policy, reward_scaling="zscore")


@pytest.mark.parametrize("backend", ["sb3", "numpy"])
def test_ppo_rollout_is_relabelled_with_the_learned_reward(monkeypatch, backend):
    """After a rollout, the buffer holds learned rewards and returns/advantages recomputed from them."""
    task = get_task("hopper")
    config = preset("smoke", "hopper").policy
    config = dataclasses.replace(config, reward_scaling="none", control_cost_weight=0.0,
                                 ppo=dataclasses.replace(config.ppo, backend=backend))
    model = RewardModel("mlp", task.observation_shape, None, RewardConfig(hidden_size=8))
    seen = {}

    class Inspect(RelabelRollout):
        def _on_rollout_end(self):
            super()._on_rollout_end()
            buffer = self.model.rollout_buffer
            seen["rewards"], seen["returns"] = buffer.rewards.copy(), buffer.returns.copy()
            seen["advantages"], seen["values"] = buffer.advantages.copy(), buffer.values.copy()

    monkeypatch.setattr(rl, "RelabelRollout", Inspect)
    rl.train_policy(task, config, seed=0, log=lambda _m: None, reward_fn=model.member_rewards)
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
    # Chunks of 4 and 2 states against one batch of 6: BLAS may pick another float32 kernel per batch shape
    # (seen: 1.5e-10 apart on AMD EPYC), so equal to float32 round-off, not bit for bit.
    np.testing.assert_allclose(model.member_rewards(states, chunk_size=4), members, rtol=1e-5, atol=1e-6)
    np.testing.assert_array_equal(model.member_rewards(states), members)  # one batch of 6, as above: same kernel
    wrapped = LearnedRewardVecEnv(get_task("halfcheetah").make_vec_env(1, seed=0), model.member_rewards, scaling="none")
    wrapped.reset()
    wrapped.step(np.zeros((1, 6), dtype=np.float32))
    arrived = np.concatenate(wrapped._arrived)
    np.testing.assert_allclose(wrapped.pop_rewards()[:, 0], model.per_step_rewards(arrived), rtol=1e-5, atol=1e-6)
    wrapped.close()


def _normalised_config(backend: str = "sb3", **changes):
    config = preset("smoke", "hopper").policy
    return dataclasses.replace(config, updates=2, normalize_observations=True,
                               ppo=dataclasses.replace(config.ppo, backend=backend), **changes)


BACKENDS = {"sb3": PPO, "numpy": NumpyPPO}


@pytest.mark.parametrize("backend", list(BACKENDS))
def test_observation_normalisation_is_outside_the_reward_wrapper(backend):
    """The policy sees VecNormalize's observations; the reward net sees the raw states underneath."""
    task, config = get_task("hopper"), _normalised_config(backend)
    seen = []

    def reward_fn(states):
        seen.append(np.array(states, dtype=np.float64))
        return np.zeros(len(states))

    trained = rl.train_policy(task, config, seed=0, log=lambda _m: None, reward_fn=reward_fn)
    assert type(trained.model) is BACKENDS[backend]
    normalizer = trained.obs_normalizer
    assert isinstance(normalizer, VecNormalize) and isinstance(normalizer.venv, LearnedRewardVecEnv)
    assert normalizer.norm_obs and not normalizer.norm_reward and not normalizer.training
    states = np.concatenate(seen)
    assert len(states) == config.timesteps
    # Raw states average to the normaliser's running mean (Hopper's torso height ~1.2); normalised ones to ~0.
    assert states[:, 0].mean() > 1.0 and normalizer.obs_rms.mean[0] > 1.0
    gap = np.abs(states.mean(axis=0) - normalizer.obs_rms.mean)
    assert (gap < 0.05 + 0.2 * np.sqrt(normalizer.obs_rms.var)).all(), gap


@pytest.mark.parametrize("backend", list(BACKENDS))
def test_a_reloaded_model_and_its_statistics_evaluate_like_the_trained_one(tmp_path, backend):
    task = get_task("hopper")
    trained = rl.train_policy(task, _normalised_config(backend), seed=1, log=lambda _m: None)
    trained.save(tmp_path, 3)
    assert {p.name for p in tmp_path.iterdir()} == {"ppo_3.zip", "vecnormalize_3.pkl", "curve_3.json"}
    loaded = TrainedPolicy.load(tmp_path, 3)
    assert not loaded.obs_normalizer.training
    np.testing.assert_array_equal(loaded.obs_normalizer.obs_rms.mean, trained.obs_normalizer.obs_rms.mean)
    in_memory = evaluate(task, trained.act(deterministic=True), 2, seed=5, max_episode_steps=100)
    reloaded = evaluate(task, loaded.act(deterministic=True), 2, seed=5, max_episode_steps=100)
    np.testing.assert_array_equal(reloaded.returns, in_memory.returns)
    np.testing.assert_array_equal(reloaded.lengths, in_memory.lengths)
    raw = evaluate(task, TrainedPolicy(loaded.model).act(deterministic=True), 2, seed=5, max_episode_steps=100)
    assert not np.array_equal(raw.returns, in_memory.returns), "evaluation uses the saved statistics"


def test_observation_normalisation_is_refused_on_atari():
    from genil.methods.registry import resolve_config

    with pytest.raises(ConfigError, match="policy.normalize_observations is for MuJoCo"):
        resolve_config("smoke", "breakout", ["policy.normalize_observations=true"])


def test_training_curve_logs_every_finished_episode_with_the_monitor_return():
    """Constant learned reward 1: each episode's learned return is its length, whatever env and rollout it ends in."""
    task = get_task("hopper")
    config = dataclasses.replace(preset("smoke", "hopper").policy, updates=3, n_envs=2, reward_scaling="none")
    trained = rl.train_policy(task, config, seed=0, log=lambda _m: None, reward_fn=lambda s: np.ones(len(s)))
    episodes = trained.episodes
    monitors = trained.model.env.unwrapped.envs
    from_monitors = sorted((round(r, 6), n) for m in monitors  # the Monitor's infos carry r rounded to 6 places
                           for r, n in zip(m.get_episode_rewards(), m.get_episode_lengths(), strict=True))
    assert len(episodes) > 10 and sorted((e["true_return"], e["length"]) for e in episodes) == from_monitors
    assert [e["learned_return"] for e in episodes] == [float(e["length"]) for e in episodes]
    steps = [e["env_step"] for e in episodes]
    assert steps == sorted(steps) and steps[-1] <= config.timesteps
    assert {e["update"] for e in episodes} == {0, 1, 2}
    for episode in episodes:  # an episode ending in update k ended within that update's env steps
        assert episode["update"] * config.steps_per_update < episode["env_step"] <= (episode["update"] + 1) * config.steps_per_update


def test_training_curve_on_the_true_reward_has_no_learned_return():
    config = dataclasses.replace(preset("smoke", "hopper").policy, updates=1)
    episodes = rl.train_policy(get_task("hopper"), config, seed=0, log=lambda _m: None).episodes
    assert episodes and all(e["learned_return"] is None for e in episodes)


@pytest.mark.parametrize("normalize_observations", [False, True])
def test_a_scaled_true_reward_reaches_ppo_scaled_while_the_curve_keeps_true_returns(monkeypatch, normalize_observations):
    """policy.scale_true_reward: PPO's rollout rewards are the true ones over VecNormalize's return std."""
    task = get_task("hopper")
    config = dataclasses.replace(preset("smoke", "hopper").policy, updates=2, scale_true_reward=True,
                                 normalize_observations=normalize_observations)
    seen = {}

    class Inspect(rl.EpisodeCurve):
        def _on_rollout_end(self):
            super()._on_rollout_end()
            seen["rewards"] = self.model.rollout_buffer.rewards.copy()

    monkeypatch.setattr(rl, "EpisodeCurve", Inspect)
    trained = rl.train_policy(task, config, seed=0, log=lambda _m: None)
    normalizer = trained.obs_normalizer
    assert normalizer.norm_reward and normalizer.norm_obs is normalize_observations
    expected = normalizer.ret_rms.var ** 0.5
    monitor_rewards = [round(r, 6) for m in trained.model.env.unwrapped.envs for r in m.get_episode_rewards()]
    assert trained.episodes and sorted(e["true_return"] for e in trained.episodes) == sorted(monitor_rewards)
    # Hopper's true step reward is ~1 (alive bonus) early on; scaled by a return std of several, it is far smaller.
    assert expected > 2 and np.abs(seen["rewards"]).mean() < 0.5


def test_the_true_reward_is_unscaled_by_default():
    config = dataclasses.replace(preset("smoke", "hopper").policy, updates=1)
    assert not config.scale_true_reward
    trained = rl.train_policy(get_task("hopper"), config, seed=0, log=lambda _m: None)
    assert trained.obs_normalizer is None  # no VecNormalize: the rewards go to PPO as the env gives them


@pytest.mark.parametrize("task_name", ["hopper", "halfcheetah"])
def test_fixed_horizon_training_lets_no_fall_end_a_training_episode(task_name):
    """policy.fixed_horizon_training: every training episode lasts the horizon; off, Hopper's early PPO falls."""
    horizon = 60
    config = dataclasses.replace(preset("smoke", task_name).policy, updates=2, max_episode_steps=horizon,
                                 reward_scaling="none")
    task = get_task(task_name)
    lengths = {}
    for fixed in (False, True):
        trained = rl.train_policy(task, dataclasses.replace(config, fixed_horizon_training=fixed), seed=0,
                                  log=lambda _m: None, reward_fn=lambda s: np.ones(len(s)))
        lengths[fixed] = [e["length"] for e in trained.episodes]
    assert lengths[True] and set(lengths[True]) == {horizon}
    if task.terminates_when_unhealthy:
        assert min(lengths[False]) < horizon, "the standard env ends an episode at a fall"
    else:
        assert lengths[False] == lengths[True], "a task that never falls is unchanged"


def test_fixed_horizon_training_is_left_out_of_keys_at_its_default():
    from genil.configuration.config import key_data

    config = preset("small", "hopper")
    assert "fixed_horizon_training" not in key_data(config)["policy"]
    changed = dataclasses.replace(config, policy=dataclasses.replace(config.policy, fixed_horizon_training=True))
    assert key_data(changed)["policy"]["fixed_horizon_training"] is True


def _atari_ppo_and_batch(channels_last: bool):
    from genil.rl.ppo import make_ppo

    task = get_task("breakout")
    ppo = dataclasses.replace(preset("smoke", "breakout").demos.ppo, channels_last=channels_last)
    model = make_ppo(task, task.make_vec_env(2, 0, training=True), ppo, seed=0)
    rng = np.random.default_rng(0)
    frames = [model.env.reset()]
    for _ in range(15):
        frames.append(model.env.step(rng.integers(model.action_space.n, size=2))[0])
    obs, _ = model.policy.obs_to_tensor(np.concatenate(frames))
    return model, obs, torch.as_tensor(rng.integers(model.action_space.n, size=len(obs)))


def test_a_channels_last_cnn_computes_the_update_of_the_contiguous_one_within_float_tolerance():
    """ppo.channels_last changes where the CNN's weights lie in memory, not what PPO computes from them."""
    outputs = {}
    for channels_last in (False, True):
        model, obs, actions = _atari_ppo_and_batch(channels_last)
        policy = model.policy
        conv = policy.features_extractor.cnn[0].weight
        assert conv.is_contiguous(memory_format=torch.channels_last) is channels_last
        assert not conv.is_contiguous() if channels_last else conv.is_contiguous()
        assert all(p is q for p, q in zip(policy.optimizer.param_groups[0]["params"], policy.parameters(), strict=True))
        values, log_prob, entropy = policy.evaluate_actions(obs, actions)
        policy.optimizer.zero_grad()
        (log_prob.sum() + values.square().sum() + entropy.sum()).backward()
        outputs[channels_last] = [log_prob.detach(), values.detach(), *(p.grad.clone() for p in policy.parameters())]
    for contiguous, channels_last in zip(outputs[False], outputs[True], strict=True):
        scale = float(contiguous.abs().max()) or 1.0
        np.testing.assert_allclose(channels_last.numpy(), contiguous.numpy(), rtol=0, atol=1e-5 * scale)


def test_a_channels_last_cnn_stays_channels_last_through_training():
    model, _obs, _actions = _atari_ppo_and_batch(True)
    model.learn(total_timesteps=2 * model.n_steps)
    assert model.policy.features_extractor.cnn[0].weight.is_contiguous(memory_format=torch.channels_last)


def test_channels_last_is_refused_on_a_mujoco_task():
    from genil.methods.registry import resolve_config

    with pytest.raises(ConfigError, match="demos.ppo.channels_last is for Atari's CNN"):
        resolve_config("smoke", "hopper", ["demos.ppo.channels_last=true"])
