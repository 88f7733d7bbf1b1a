"""``ppo.backend=numpy``: NumpyPPO's update against SB3's, its early stop, its refusals, its device, the cache keys.

That a saved NumpyPPO resumes bit for bit is tested on the demonstrator path
(tests/test_demonstrators.py, parametrised over the backend); that the policy stage runs it with a learned reward
and observation normalisation, in tests/test_rl.py.
"""

from __future__ import annotations

import copy
import dataclasses
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
import pytest
import torch
from stable_baselines3 import PPO
from stable_baselines3.common.logger import configure

from genil.configuration.config import PPOConfig
from genil.core.tasks import get_task
from genil.demos import demonstrator_table
from genil.demos.training import demos_key
from genil.infra.devices import DEVICE_VARIABLE
from genil.infra.errors import ConfigError, GenilError
from genil.methods.registry import preset, resolve_config
from genil.rl.ppo import make_ppo, ppo_device
from genil.rl.ppo_numpy import NumpyPPO
from genil.runs.run_spec import RunSpec, resolve_run

ROOT = Path(__file__).resolve().parent.parent
SIZES = {"n_steps": 64, "batch_size": 32, "n_epochs": 2}
"""2 Hopper envs x 64 steps: 4 minibatches of 32 per epoch, 8 Adam steps per update."""


class Update(NamedTuple):
    """One SB3 ``train()``: what it started from (policy, Adam, un-flattened buffer, NumPy RNG, epoch count) and
    what it left."""

    policy: dict[str, torch.Tensor]
    optimizer: dict[str, Any]
    buffer: Any
    rng: tuple
    n_updates: int
    parameters_after: list[torch.Tensor]
    optimizer_after: dict[str, Any]
    logged: dict[str, Any]
    n_updates_after: int
    progress_remaining: float


def _ppo(cls: type[PPO], settings: dict[str, Any]) -> PPO:
    return cls("MlpPolicy", get_task("hopper").make_vec_env(2, 0), seed=0, device="cpu", **{**SIZES, **settings})


def _sb3_updates(n_updates: int, settings: dict[str, Any]) -> list[Update]:
    """SB3's PPO on Hopper for ``n_updates`` updates, each one recorded (its train() flattens the buffer in place,
    so the buffer is copied before it runs)."""
    model = _ppo(PPO, settings)
    sb3_train, updates = model.train, []

    def recorded_train() -> None:
        before = (copy.deepcopy(model.policy.state_dict()), copy.deepcopy(model.policy.optimizer.state_dict()),
                  copy.deepcopy(model.rollout_buffer), np.random.get_state(), model._n_updates)
        sb3_train()
        updates.append(Update(*before, [p.detach().clone() for p in model.policy.parameters()],
                              copy.deepcopy(model.policy.optimizer.state_dict()), dict(model.logger.name_to_value),
                              model._n_updates, model._current_progress_remaining))

    model.train = recorded_train
    model.learn(n_updates * 2 * SIZES["n_steps"])
    model.env.close()
    return updates


def _numpy_ppo_from(update: Update, settings: dict[str, Any]) -> NumpyPPO:
    """A NumpyPPO in the state SB3's PPO was in when ``update`` started (its Adam state deep-copied: loading a
    state dict shares its tensors)."""
    model = _ppo(NumpyPPO, settings)
    model.set_logger(configure(None, []))
    model.policy.load_state_dict(update.policy)
    model.policy.optimizer.load_state_dict(copy.deepcopy(update.optimizer))
    model._n_updates = update.n_updates
    return model


def _train_on(model: NumpyPPO, update: Update) -> None:
    """One NumpyPPO update on SB3's rollouts, drawing SB3's minibatch permutations (NumPy's global RNG, restored after)."""
    model.rollout_buffer = copy.deepcopy(update.buffer)
    model._current_progress_remaining = update.progress_remaining
    saved = np.random.get_state()
    np.random.set_state(update.rng)
    try:
        model.train()
    finally:
        np.random.set_state(saved)


def _adam_steps(optimizer_state: dict[str, Any]) -> list[float]:
    return [float(state["step"]) for state in optimizer_state["state"].values()]


def _assert_same_state(model: NumpyPPO, update: Update) -> None:
    """Parameters and Adam state equal to float32 round-off.

    The two backends sum the minibatch gradients in different orders (BLAS matmuls against autograd's), so
    gradients differ in the last bits, ~1e-7 relative; Adam divides by sqrt(exp_avg_sq), so the parameters move
    by ~lr per step whatever the gradient's size, and a rounding difference stays ~1e-8 in them (measured: 6e-8
    after 3 updates). exp_avg_sq, the square of small gradients, differs by up to ~4e-5 relative (measured).
    The tolerances leave ~15x room for other CPUs; a wrong gradient or Adam step moves parameters by ~1e-4.
    """
    state, reference = model.policy.optimizer.state_dict()["state"], update.optimizer_after["state"]
    assert _adam_steps(model.policy.optimizer.state_dict()) == _adam_steps(update.optimizer_after)
    for index, (parameter, expected) in enumerate(zip(model.policy.parameters(), update.parameters_after,
                                                      strict=True)):
        np.testing.assert_allclose(parameter.detach().numpy(), expected.numpy(), rtol=0, atol=1e-6)
        np.testing.assert_allclose(state[index]["exp_avg"], reference[index]["exp_avg"], rtol=1e-4, atol=1e-7)
        np.testing.assert_allclose(state[index]["exp_avg_sq"], reference[index]["exp_avg_sq"], rtol=1e-3, atol=1e-12)
    assert model._n_updates == update.n_updates_after


LOGGED = ("train/policy_gradient_loss", "train/value_loss", "train/entropy_loss", "train/approx_kl", "train/loss",
          "train/std", "train/explained_variance", "train/clip_range")


@pytest.mark.parametrize("settings", [
    pytest.param({}, id="sb3-defaults"),
    pytest.param({"ent_coef": 0.01, "clip_range": 0.02, "learning_rate": 1e-3}, id="entropy-and-clipping"),
    pytest.param({"clip_range": 0.02, "learning_rate": 1e-3, "normalize_advantage": False}, id="raw-advantages"),
])
def test_numpy_updates_equal_sb3s_from_the_same_state_and_rollouts(settings):
    updates = _sb3_updates(4, settings)
    model = _numpy_ppo_from(updates[1], settings)  # after SB3's first update: Adam's state is not empty
    for update in updates[1:]:
        _train_on(model, update)
        _assert_same_state(model, update)
        logged = model.logger.name_to_value
        for key in LOGGED:
            assert logged[key] == pytest.approx(update.logged[key], rel=1e-3, abs=1e-7), key
        # A ratio within round-off of the clip range's edge may count on one side in one backend: 1/32 of a batch.
        assert logged["train/clip_fraction"] == pytest.approx(update.logged["train/clip_fraction"], abs=0.01)
        if "clip_range" in settings:
            assert logged["train/clip_fraction"] > 0.05, "the clipped branch of the surrogate is exercised"


def _linear(start: float):
    """A schedule falling linearly from ``start`` to ``start / 4`` (at 0 the clip range would clip every ratio, and
    which side of a zero-width clip a ratio falls on is round-off)."""
    return lambda progress_remaining: start * (0.25 + 0.75 * progress_remaining)


@pytest.mark.parametrize("settings,first", [
    pytest.param({}, 0, id="from-an-empty-adam-state"),
    pytest.param({"batch_size": 48}, 1, id="partial-last-minibatch"),
    pytest.param({"learning_rate": _linear(1e-3), "clip_range": _linear(0.05)}, 1, id="linear-schedules"),
    pytest.param({"n_epochs": 10, "batch_size": 16}, 1, id="80-adam-steps-per-update"),
])
@pytest.mark.filterwarnings("ignore:You have specified a mini-batch size of 48")
def test_numpy_updates_equal_sb3s_in_the_other_regimes(settings, first):
    """From update ``first`` on (0: Adam's state still empty), each NumPy update equals SB3's: 128 samples in
    minibatches of 48 leave a last one of 32; learning rate and clip range follow schedules of the progress left;
    10 epochs of 16-sample minibatches make 80 Adam steps per update, 240 over the three compared."""
    updates = _sb3_updates(4, settings)
    model = _numpy_ppo_from(updates[first], settings)
    for update in updates[first:]:
        _train_on(model, update)
        _assert_same_state(model, update)
        for key in ("train/policy_gradient_loss", "train/value_loss", "train/clip_range"):
            assert model.logger.name_to_value[key] == pytest.approx(update.logged[key], rel=1e-3, abs=1e-7), key
    if "learning_rate" in settings:
        rates = [u.optimizer_after["param_groups"][0]["lr"] for u in updates[first:]]
        assert rates == sorted(rates, reverse=True) and rates[0] > rates[-1], "the schedule moved the learning rate"
        assert model.policy.optimizer.param_groups[0]["lr"] == pytest.approx(rates[-1])


@pytest.mark.parametrize("settings,reason", [
    pytest.param({"use_sde": True}, "it needs a diagonal Gaussian policy", id="gsde"),
    pytest.param({"policy_kwargs": {"activation_fn": torch.nn.ReLU}}, "tanh activations", id="relu"),
    pytest.param({"clip_range_vf": 0.2}, "clip_range_vf", id="value-clipping"),
    pytest.param({"policy_kwargs": {"optimizer_kwargs": {"weight_decay": 1e-4}}}, "implements plain Adam", id="weight-decay"),
    pytest.param({"policy_kwargs": {"optimizer_kwargs": {"amsgrad": True}}}, "implements plain Adam", id="amsgrad"),
])
def test_what_the_numpy_update_does_not_cover_is_refused_with_the_fix(settings, reason):
    """Refused when built (gSDE, activations, value clipping) or at the first update (the optimiser's settings)."""
    with pytest.raises(ConfigError, match=rf"^ppo\.backend=numpy.*{reason}.*use ppo\.backend=sb3"):
        model = _ppo(NumpyPPO, settings)
        model.set_logger(configure(None, []))
        model.learn(2 * SIZES["n_steps"])


def test_a_tiny_target_kl_stops_both_backends_at_the_same_minibatch():
    """The first minibatch's KL is ~0 (the policy that collected the rollout); after one Adam step it is above
    1.5 * 1e-6, so both stop before the second step, in epoch 1 of 2."""
    settings = {"target_kl": 1e-6}
    updates = _sb3_updates(4, settings)
    model = _numpy_ppo_from(updates[1], settings)
    for update in updates[1:]:
        steps_before = _adam_steps(model.policy.optimizer.state_dict())[0]
        _train_on(model, update)
        assert _adam_steps(update.optimizer_after)[0] - _adam_steps(update.optimizer)[0] == 1
        assert _adam_steps(model.policy.optimizer.state_dict())[0] - steps_before == 1
        _assert_same_state(model, update)  # the epoch counter, and the permutations drawn by the next update


@pytest.mark.parametrize("section", ["demos", "policy"])
def test_the_numpy_backend_is_refused_on_atari(section):
    with pytest.raises(ConfigError) as refused:
        resolve_config("smoke", "breakout", [f"{section}.ppo.backend=numpy"])
    assert str(refused.value) == (f"{section}.ppo.backend numpy covers MLP policies on state vectors, not Atari's "
                                  "CNN; set it to sb3")


def test_an_unknown_backend_is_refused():
    with pytest.raises(ConfigError, match=r"^config\.policy\.ppo\.backend must be one of \['sb3', 'numpy'\], "
                                          r"got 'jax'$"):
        resolve_config("smoke", "hopper", ["policy.ppo.backend=jax"])


def test_a_numpy_ppo_on_discrete_actions_is_refused_with_the_fix():
    with pytest.raises(ConfigError, match=r"^ppo\.backend=numpy: it needs a diagonal Gaussian policy on a Box "
                                          r"action space .*; use ppo\.backend=sb3$"):
        NumpyPPO("MlpPolicy", "CartPole-v1", device="cpu")


def test_the_numpy_backend_computes_on_the_cpu_whatever_device_is_selected(monkeypatch):
    monkeypatch.setenv(DEVICE_VARIABLE, "cuda")
    numpy_ppo = PPOConfig(n_steps=64, batch_size=32, backend="numpy")
    assert ppo_device(numpy_ppo) == "cpu"
    venv = get_task("hopper").make_vec_env(1, 0)
    assert make_ppo(get_task("hopper"), venv, numpy_ppo, seed=0).device.type == "cpu"
    venv.close()
    sb3_ppo = dataclasses.replace(numpy_ppo, backend="sb3")  # follows the setting: the GPU, or an error without one
    if torch.cuda.is_available():
        assert ppo_device(sb3_ppo) == "cuda"
    else:
        with pytest.raises(GenilError, match="sees no CUDA GPU"):
            ppo_device(sb3_ppo)


@pytest.mark.parametrize("task", ["halfcheetah", "hopper"])
def test_demonstrator_keys_are_those_of_the_committed_small_demonstrators(task):
    """The committed demonstrators were keyed before ``ppo.backend`` existed: its default (sb3) leaves keys as
    they were, so the cached demonstrators are still found."""
    config = preset("small", task).demos
    assert config.ppo.backend == "sb3"
    table = demonstrator_table.load(ROOT / "results", "small")
    committed = set(table.loc[(table["task"] == task) & (table["demonstrator"] == 0), "demos_key"])
    assert committed == {demos_key(get_task(task), config, 0)}


def test_the_backend_is_part_of_the_run_key(tmp_path):
    def key(*overrides: str) -> str:
        return resolve_run(RunSpec("hopper", "genil", 0, "smoke", overrides), tmp_path).key

    assert preset("smoke", "hopper").policy.ppo.backend == "sb3"  # Hopper's policy stage keeps SB3 (parity report)
    assert key("policy.ppo.backend=numpy") != key("policy.ppo.backend=sb3") == key()


CHECKED_SB3 = "2.9"
"""The SB3 minor version whose private API (``_setup_model``, ``_update_learning_rate``, ``_n_updates``, Adam's state
layout) the numpy backend was read against; pyproject.toml pins stable-baselines3 to it."""


def test_stable_baselines3_is_the_minor_version_the_numpy_backend_was_checked_against():
    import tomllib

    import stable_baselines3

    root = Path(__file__).resolve().parent.parent
    dependencies = tomllib.loads((root / "pyproject.toml").read_text())["project"]["dependencies"]
    pin = next(d for d in dependencies if d.startswith("stable-baselines3"))
    major, minor = CHECKED_SB3.split(".")
    assert pin == f"stable-baselines3>={CHECKED_SB3},<{major}.{int(minor) + 1}", pin
    installed = stable_baselines3.__version__
    assert installed.split(".")[:2] == [major, minor], (
        f"stable-baselines3 {installed} is installed, but genil/rl/ppo_numpy.py subclasses SB3's private API as "
        f"of {CHECKED_SB3}: read its calls against {installed}, rerun benchmarks/ppo_parity.py, then move the pin in "
        "pyproject.toml and CHECKED_SB3 here")
