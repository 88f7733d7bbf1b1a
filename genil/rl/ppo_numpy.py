"""``ppo.backend = "numpy"``: SB3's PPO with its minibatch update computed in NumPy, by hand-derived gradients.

At the MuJoCo settings (64-sample minibatches, a 64x64 MLP) SB3's ``PPO.train``
spends most of its time in per-call overhead: module calls, autograd, the
optimiser's and gradient clipping's bookkeeping, four host syncs per
minibatch. :class:`NumpyPPO` is SB3's ``PPO`` with only ``train`` replaced:
the same loss (clipped surrogate, value MSE with ``vf_coef``, entropy with
``ent_coef``, advantages normalised per minibatch), the same gradient norm
clipping and Adam (SB3's eps 1e-5), and the same minibatches, drawn from the
same global NumPy permutation per epoch, as SB3's rollout buffer draws them.
What differs is float32 rounding (other summation orders), so runs agree with
SB3's closely at first and then drift apart as any two float paths do;
``benchmarks/ppo_parity.md`` measures that they learn alike.

Everything else is SB3's: rollouts, the buffer and GAE, callbacks, saving and
loading. The parameters and Adam's state stay in the policy's torch tensors
(copied in at the start of an update and back at its end), so a saved model,
its optimiser state and a resumed run are SB3's own format.

Scope: SB3's ``MlpPolicy`` on a Box action space (diagonal Gaussian with a
state-independent log-std, no gSDE, no squashing), separate policy and value
MLPs with tanh activations, no value clipping, on the CPU. Anything else is
refused with a :class:`~genil.infra.errors.ConfigError`; ``ppo.backend=sb3``
runs it.
"""

from __future__ import annotations

import math

import numpy as np
import torch as th
from stable_baselines3 import PPO
from stable_baselines3.common.distributions import DiagGaussianDistribution
from stable_baselines3.common.torch_layers import FlattenExtractor
from stable_baselines3.common.utils import explained_variance

from genil.infra.errors import ConfigError

LOG_SQRT_2PI = 0.5 * math.log(2 * math.pi)


def unsupported_reason(model: PPO) -> str | None:
    """Why ``model`` is outside :class:`NumpyPPO`'s scope (None: it is inside)."""
    policy = model.policy
    if model.device.type != "cpu":
        return f"it computes on the CPU, and this PPO is on {model.device}"
    if not isinstance(policy.action_dist, DiagGaussianDistribution) or policy.use_sde or policy.squash_output:
        return "it needs a diagonal Gaussian policy on a Box action space (no gSDE, no squashing)"
    if not isinstance(policy.features_extractor, FlattenExtractor) or policy.activation_fn is not th.nn.Tanh:
        return "it needs MlpPolicy's flatten extractor and tanh activations"
    if model.clip_range_vf is not None:
        return "it does not clip the value function (clip_range_vf)"
    return None


class _Mlp:
    """Views of one tanh MLP's weights and biases (and of its gradients) in a flat float32 vector."""

    def __init__(self, layers: list[th.nn.Linear], flat: np.ndarray, grads: np.ndarray, offset: int):
        self.weights, self.biases, self.weight_grads, self.bias_grads = [], [], [], []
        for layer in layers:
            for tensor, values, gradients in ((layer.weight, self.weights, self.weight_grads),
                                              (layer.bias, self.biases, self.bias_grads)):
                size = tensor.numel()
                values.append(flat[offset:offset + size].reshape(tensor.shape))
                gradients.append(grads[offset:offset + size].reshape(tensor.shape))
                offset += size
        self.end = offset

    def forward(self, x: np.ndarray) -> list[np.ndarray]:
        """The inputs of every layer and the output: [x, h1, ..., out]; tanh after every layer but the last."""
        activations = [x]
        for i, (weight, bias) in enumerate(zip(self.weights, self.biases, strict=True)):
            pre = activations[-1] @ weight.T + bias
            activations.append(pre if i == len(self.weights) - 1 else np.tanh(pre))
        return activations

    def backward(self, activations: list[np.ndarray], grad_out: np.ndarray) -> None:
        """Writes the gradients of the weights and biases, given d loss / d output ``grad_out`` (batch, out)."""
        grad = grad_out
        for i in range(len(self.weights) - 1, -1, -1):
            np.matmul(grad.T, activations[i], out=self.weight_grads[i])
            grad.sum(axis=0, out=self.bias_grads[i])
            if i:
                hidden = activations[i]
                grad = (grad @ self.weights[i]) * (1.0 - hidden * hidden)


def _linear_layers(*modules: th.nn.Module) -> list[th.nn.Linear]:
    return [layer for module in modules for layer in module.modules() if isinstance(layer, th.nn.Linear)]


class _Parameters:
    """The policy's parameters and Adam state as flat float32 vectors, with the two MLPs as views into them."""

    def __init__(self, model: PPO):
        policy = model.policy
        self.tensors = [policy.log_std, *(p for m in _linear_layers(policy.mlp_extractor.policy_net, policy.action_net,
                                                                     policy.mlp_extractor.value_net, policy.value_net)
                                          for p in (m.weight, m.bias))]
        if {id(p) for p in self.tensors} != {id(p) for p in policy.parameters()}:
            raise ConfigError("ppo.backend=numpy: the policy has parameters outside its two MLPs and log-std; "
                              "use ppo.backend=sb3")
        self.flat = np.concatenate([p.detach().numpy().ravel() for p in self.tensors]).astype(np.float32)
        self.grads = np.zeros_like(self.flat)
        n_actions = policy.log_std.numel()
        self.log_std, self.log_std_grad = self.flat[:n_actions], self.grads[:n_actions]
        self.pi = _Mlp(_linear_layers(policy.mlp_extractor.policy_net, policy.action_net), self.flat, self.grads, n_actions)
        self.vf = _Mlp(_linear_layers(policy.mlp_extractor.value_net, policy.value_net), self.flat, self.grads, self.pi.end)
        self.optimizer = policy.optimizer
        group = self.optimizer.param_groups[0]
        self.lr, (self.beta1, self.beta2), self.eps = group["lr"], group["betas"], group["eps"]
        if group["weight_decay"] or group["amsgrad"] or group["maximize"]:
            raise ConfigError("ppo.backend=numpy implements plain Adam; use ppo.backend=sb3 for this optimiser")
        states = [self.optimizer.state.get(p, {}) for p in self.tensors]
        self.step = float(states[0]["step"]) if states[0] else 0.0
        self.exp_avg, self.exp_avg_sq = (
            np.concatenate([s[key].numpy().ravel() if s else np.zeros(p.numel(), np.float32)
                            for s, p in zip(states, self.tensors, strict=True)]).astype(np.float32)
            for key in ("exp_avg", "exp_avg_sq"))

    def adam_step(self) -> None:
        """One Adam step on ``grads``, as torch's single-tensor Adam computes it."""
        self.step += 1
        self.exp_avg += (1 - self.beta1) * (self.grads - self.exp_avg)
        self.exp_avg_sq *= self.beta2
        self.exp_avg_sq += (1 - self.beta2) * self.grads * self.grads
        step_size = self.lr / (1 - self.beta1 ** self.step)
        denom = np.sqrt(self.exp_avg_sq) / math.sqrt(1 - self.beta2 ** self.step) + self.eps
        self.flat -= step_size * self.exp_avg / denom

    def store(self) -> None:
        """Writes the parameters and Adam's state back into the policy's torch tensors, in torch's state format."""
        offset = 0
        with th.no_grad():
            for p in self.tensors:
                size = p.numel()
                p.copy_(th.from_numpy(self.flat[offset:offset + size].reshape(p.shape)))
                self.optimizer.state[p] = {
                    "step": th.tensor(self.step, dtype=th.float32),
                    "exp_avg": th.from_numpy(self.exp_avg[offset:offset + size].reshape(p.shape).copy()),
                    "exp_avg_sq": th.from_numpy(self.exp_avg_sq[offset:offset + size].reshape(p.shape).copy()),
                }
                offset += size


def minibatch_gradients(params: _Parameters, batch: dict[str, np.ndarray], clip_range: float, ent_coef: float,
                        vf_coef: float, normalize_advantage: bool) -> dict[str, float]:
    """Writes d loss / d parameters into ``params.grads`` for one minibatch; returns its loss terms.

    ``batch``: ``observations`` (B, obs_dim), ``actions`` (B, n_actions), ``old_log_prob``, ``advantages``,
    ``returns`` (B,), all float32. The loss is SB3 PPO's: ``policy_loss + ent_coef * entropy_loss + vf_coef *
    value_loss``; where SB3's ``th.min`` ties (the ratio inside the clip range) the gradient flows once, as
    torch's split of a tie between two equal branches adds up to.
    """
    size = len(batch["returns"])
    pi = params.pi.forward(batch["observations"])
    vf = params.vf.forward(batch["observations"])
    std = np.exp(params.log_std)
    z = (batch["actions"] - pi[-1]) / std
    log_prob = -0.5 * (z * z).sum(axis=1) - params.log_std.sum() - LOG_SQRT_2PI * len(std)
    advantages = batch["advantages"]
    if normalize_advantage and size > 1:
        advantages = (advantages - advantages.mean()) / (advantages.std(ddof=1) + 1e-8)
    log_ratio = log_prob - batch["old_log_prob"]
    ratio = np.exp(log_ratio)
    surrogate = advantages * ratio
    inside = (ratio >= 1 - clip_range) & (ratio <= 1 + clip_range)
    clipped = advantages * np.clip(ratio, 1 - clip_range, 1 + clip_range)
    values = vf[-1][:, 0]
    value_error = values - batch["returns"]

    grad_log_prob = -(advantages * ((surrogate < clipped) | inside)) * ratio / size
    params.pi.backward(pi, (grad_log_prob[:, None] * z) / std)
    np.sum(grad_log_prob[:, None] * (z * z - 1.0), axis=0, out=params.log_std_grad)
    params.log_std_grad -= ent_coef
    params.vf.backward(vf, (vf_coef * 2.0 / size) * value_error[:, None])
    return {
        "policy_loss": float(-np.minimum(surrogate, clipped).mean()),
        "value_loss": float((value_error * value_error).mean()),
        "entropy_loss": float(-(0.5 + LOG_SQRT_2PI + params.log_std).sum()),
        "clip_fraction": float((np.abs(ratio - 1) > clip_range).mean()),
        "approx_kl": float(((ratio - 1) - log_ratio).mean()),
    }


class NumpyPPO(PPO):
    """SB3's PPO with :meth:`train` computed in NumPy (see the module docstring); refuses what it does not cover."""

    def _setup_model(self) -> None:
        super()._setup_model()
        reason = unsupported_reason(self)
        if reason:
            raise ConfigError(f"ppo.backend=numpy: {reason}; use ppo.backend=sb3")

    def train(self) -> None:
        self.policy.set_training_mode(True)
        self._update_learning_rate(self.policy.optimizer)
        clip_range = float(self.clip_range(self._current_progress_remaining))
        params = _Parameters(self)
        buffer = self.rollout_buffer
        n = buffer.buffer_size * buffer.n_envs
        data = {name: getattr(buffer, source).swapaxes(0, 1).reshape(n, *getattr(buffer, source).shape[2:])
                for name, source in (("observations", "observations"), ("actions", "actions"),
                                     ("old_log_prob", "log_probs"), ("advantages", "advantages"),
                                     ("returns", "returns"))}
        data = {name: np.ascontiguousarray(value.reshape(n, -1) if name in ("observations", "actions")
                                           else value.reshape(n), dtype=np.float32) for name, value in data.items()}
        terms: list[dict[str, float]] = []
        continue_training = True
        for _ in range(self.n_epochs):
            epoch_start = len(terms)
            order = np.random.permutation(n)  # SB3's RolloutBuffer.get draws the same permutation per epoch
            for start in range(0, n, self.batch_size):
                index = order[start:start + self.batch_size]
                terms.append(minibatch_gradients(params, {k: v[index] for k, v in data.items()}, clip_range,
                                                 self.ent_coef, self.vf_coef, self.normalize_advantage))
                if self.target_kl is not None and terms[-1]["approx_kl"] > 1.5 * self.target_kl:
                    continue_training = False
                    break
                norm = math.sqrt(float(params.grads @ params.grads))
                params.grads *= min(1.0, self.max_grad_norm / (norm + 1e-6))
                params.adam_step()
            self._n_updates += 1
            if not continue_training:
                break
        params.store()
        for key in ("entropy_loss", "policy_loss", "value_loss", "clip_fraction"):
            self.logger.record(f"train/{'policy_gradient_loss' if key == 'policy_loss' else key}",
                               float(np.mean([t[key] for t in terms])))
        # As SB3 logs them: the approximate KL averaged over the last epoch only, the loss of the last minibatch.
        self.logger.record("train/approx_kl", float(np.mean([t["approx_kl"] for t in terms[epoch_start:]])))
        last = terms[-1]
        self.logger.record("train/loss", last["policy_loss"] + self.ent_coef * last["entropy_loss"]
                           + self.vf_coef * last["value_loss"])
        self.logger.record("train/explained_variance",
                           explained_variance(buffer.values.flatten(), buffer.returns.flatten()))
        self.logger.record("train/std", float(np.exp(params.log_std).mean()))
        self.logger.record("train/n_updates", self._n_updates, exclude="tensorboard")
        self.logger.record("train/clip_range", clip_range)
