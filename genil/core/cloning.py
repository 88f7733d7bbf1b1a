"""Behaviour cloning: a supervised policy on one demonstration's (state, action) pairs.

MuJoCo: an MLP (SB3's ``create_mlp``: ReLU hidden layers, linear output)
regressing the continuous action (MSE), outputs clipped to the action bounds.
Atari: the Nature-DQN CNN (SB3's ``NatureCNN`` torso, then a linear head)
classifying the discrete action (cross-entropy) on masked-free frame stacks,
as in D-REX. Used by the BC baseline and by D-REX's first step. Needs
actions, so only methods that are allowed to see them (BC, D-REX) call it.
The network is made on the CPU (the same initial weights everywhere), trained
on the selected device (:mod:`genil.infra.devices`) and handed back on the CPU.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from gymnasium import spaces
from stable_baselines3.common.torch_layers import NatureCNN, create_mlp
from torch import nn

from genil.core.data import Trajectory
from genil.core.tasks import Task
from genil.infra.checks import bounded, check_fields
from genil.infra.devices import selected_device
from genil.infra.seeding import child_seed


@dataclass(frozen=True)
class BCConfig:
    """Behaviour cloning (the ``bc`` section: the BC baseline, and D-REX's first step)."""

    hidden_size: int = bounded(256, ge=1)  # units per hidden layer (MuJoCo MLP)
    n_hidden_layers: int = bounded(2, ge=1)  # hidden layers (MuJoCo MLP)
    epochs: int = bounded(50, ge=1)  # passes over the demos
    batch_size: int = bounded(64, ge=1)  # transitions per optimiser step
    learning_rate: float = bounded(1e-3, gt=0)  # Adam

    def __post_init__(self) -> None:
        check_fields(self, "bc")


class NatureCnn(nn.Module):
    """SB3's Nature-DQN torso (``NatureCNN``, 512 features) on (B, H, W, C) uint8 frame stacks, then a linear head."""

    def __init__(self, frame_shape: tuple[int, ...], n_outputs: int):
        super().__init__()
        height, width, channels = frame_shape
        torso = NatureCNN(spaces.Box(0, 255, (channels, height, width), np.uint8), features_dim=512)
        self.net = nn.Sequential(torso, nn.Linear(torso.features_dim, n_outputs))

    def forward(self, frames: torch.Tensor) -> torch.Tensor:
        return self.net(frames.permute(0, 3, 1, 2).float() / 255.0)


@dataclass
class ClonedPolicy:
    """A trained BC policy. ``act`` maps (B, *obs_shape) -> (B, *act_shape) actions.

    With ``noise = eps``, each action is replaced with probability eps by a
    uniformly random one (epsilon-greedy for discrete actions).
    """

    network: nn.Module
    discrete: bool
    n_actions: int
    low: np.ndarray | None = None
    high: np.ndarray | None = None

    @torch.no_grad()
    def act(self, obs: np.ndarray, noise: float = 0.0, rng: np.random.Generator | None = None) -> np.ndarray:
        output = self.network(torch.as_tensor(obs if self.discrete else np.asarray(obs, dtype=np.float32)))
        if self.discrete:
            actions = output.argmax(dim=1).numpy()
        else:
            actions = np.clip(output.numpy(), self.low, self.high)
        if noise > 0:
            if rng is None:
                raise ValueError("a noisy ClonedPolicy.act needs an rng")
            random_rows = rng.random(len(actions)) < noise
            if random_rows.any():
                if self.discrete:
                    actions[random_rows] = rng.integers(0, self.n_actions, size=int(random_rows.sum()))
                else:
                    actions[random_rows] = rng.uniform(self.low, self.high, size=(int(random_rows.sum()), self.n_actions))
        return actions


def train_bc(demo: Trajectory, task: Task, config: BCConfig, rng: np.random.Generator) -> ClonedPolicy:
    """Fit a policy to ``demo``'s (observation, action) pairs with Adam."""
    import gymnasium as gym

    env = task.make_env()
    action_space = env.action_space
    env.close()
    discrete = isinstance(action_space, gym.spaces.Discrete)
    n_actions = int(action_space.n) if discrete else int(np.prod(action_space.shape))
    with torch.random.fork_rng():
        torch.manual_seed(child_seed(rng))
        if task.domain == "atari":
            network: nn.Module = NatureCnn(demo.observations.shape[1:], n_actions)
        else:
            in_dim = int(np.prod(demo.observations.shape[1:]))
            network = nn.Sequential(*create_mlp(in_dim, n_actions, [config.hidden_size] * config.n_hidden_layers))
    device = selected_device()
    network.to(device)
    observations = torch.as_tensor(demo.observations if discrete else demo.observations.astype(np.float32), device=device)
    targets = torch.as_tensor(demo.actions.astype(np.int64) if discrete else demo.actions.astype(np.float32), device=device)
    loss_fn: nn.Module = nn.CrossEntropyLoss() if discrete else nn.MSELoss()
    optimiser = torch.optim.Adam(network.parameters(), lr=config.learning_rate)
    for _ in range(config.epochs):
        order = rng.permutation(len(observations))
        for start in range(0, len(order), config.batch_size):
            batch = torch.as_tensor(order[start : start + config.batch_size], device=device)
            loss = loss_fn(network(observations[batch]), targets[batch])
            optimiser.zero_grad()
            loss.backward()
            optimiser.step()
    network.eval().cpu()
    if discrete:
        return ClonedPolicy(network, True, n_actions)
    return ClonedPolicy(network, False, n_actions, action_space.low.astype(np.float32), action_space.high.astype(np.float32))
