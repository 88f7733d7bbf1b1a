"""The reward nets: one state in, one scalar out.

Networks
    * ``"mlp"`` (MuJoCo state vectors): ``n_hidden_layers`` x ``hidden_size``
      ReLU layers, then a linear scalar (paper: 3 x 256).
    * ``"cnn"`` (Atari): uint8 ``(B, 84, 84, 4)`` channel-last frame stacks,
      scaled by 1/255 and multiplied by a fixed 0/1 ``(84, 84)`` mask (score
      and lives rows zeroed; the mask comes from :meth:`genil.core.tasks.Task.frame_mask`),
      then the T-REX Atari net: 4 conv layers of 16 filters (7x7/3, 5x5/2,
      3x3/1, 3x3/1) and a 64-unit layer, leaky ReLU throughout, linear scalar.

Net initialisation is seeded inside ``torch.random.fork_rng``, so the global
torch RNG is left as it was.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from genil.core.reward.config import RewardConfig, RewardKind, check_kind
from genil.infra.errors import ConfigError, require

#: The output layer's initial weights are scaled by this. A snippet return
#: sums 100-300 per-state rewards, so with PyTorch's default init the initial
#: returns are O(10) apart and the softmax over a pair starts saturated: pairs
#: predicted confidently right give no gradient and confidently wrong ones
#: dominate. Starting near zero keeps every pair in the loss's linear regime;
#: on the benchmark's synthetic tasks it reaches a given held-out Spearman in
#: ~35 % fewer steps (8 data seeds, median), and ends as good or better.
OUTPUT_INIT_SCALE = 0.01

#: Width of the CNN's fully connected layer (T-REX Atari net).
CNN_FC_HIDDEN = 64
CNN_FILTERS = 16

#: OUTPUT_BIAS_NOTE: the final linear layer has no bias. The two snippets of a
#: pair have the same length, so a constant added to every state's reward
#: cancels in the T-REX loss: the output bias gets an exactly-zero gradient in
#: exact arithmetic and float round-off (~1e-9) in practice, which Adam, being
#: scale-free, turns into steps of ~learning_rate in a random direction. The
#: bias would then random-walk with the summation order (chunking, threads),
#: and a drifting constant per-step reward changes what PPO learns (a positive
#: one pays for surviving longer). Without it the reward's offset comes only
#: from weights that the loss actually constrains.


class MlpReward(nn.Module):
    """``layers`` x ``hidden`` ReLU layers, then a linear scalar. Input (B, obs_dim)."""

    def __init__(self, obs_dim: int, hidden: int = 256, layers: int = 3) -> None:
        super().__init__()
        modules: list[nn.Module] = []
        width = obs_dim
        for _ in range(layers):
            modules += [nn.Linear(width, hidden), nn.ReLU()]
            width = hidden
        modules.append(nn.Linear(width, 1, bias=False))  # see OUTPUT_BIAS_NOTE
        with torch.no_grad():
            modules[-1].weight.mul_(OUTPUT_INIT_SCALE)
        self.net = nn.Sequential(*modules)
        self.obs_dim = obs_dim

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        x = obs if obs.dtype == torch.float32 else obs.to(torch.float32)
        return self.net(x.reshape(x.shape[0], -1)).squeeze(-1)


def _conv_out(size: int, kernel: int, stride: int) -> int:
    return (size - kernel) // stride + 1


class CnnReward(nn.Module):
    """T-REX Atari reward net on channel-last frame stacks.

    Input (B, H, W, C) raw pixels 0..255 (uint8 from ``VecFrameStack``, or any
    dtype on that scale): converted to float32, scaled by 1/255 and multiplied
    by the fixed 0/1 ``mask`` (H, W), permuted to NCHW, then 4 convolutions of
    16 filters (7x7 stride 3, 5x5 stride 2, 3x3, 3x3) and a 64-unit layer with
    leaky ReLU, and a linear scalar. Output (B,).
    """

    def __init__(self, mask: np.ndarray | torch.Tensor, in_channels: int = 4) -> None:
        super().__init__()
        mask_t = torch.as_tensor(np.asarray(mask, dtype=np.float32))
        if mask_t.ndim != 2:
            raise ConfigError(f"reward.mask must be a 2-D (H, W) 0/1 array, got shape {tuple(mask_t.shape)}")
        height, width = mask_t.shape
        self.register_buffer("mask", mask_t)
        self.conv = nn.Sequential(
            nn.Conv2d(in_channels, CNN_FILTERS, 7, stride=3),
            nn.LeakyReLU(),
            nn.Conv2d(CNN_FILTERS, CNN_FILTERS, 5, stride=2),
            nn.LeakyReLU(),
            nn.Conv2d(CNN_FILTERS, CNN_FILTERS, 3, stride=1),
            nn.LeakyReLU(),
            nn.Conv2d(CNN_FILTERS, CNN_FILTERS, 3, stride=1),
            nn.LeakyReLU(),
        )
        h, w = height, width
        for kernel, stride in ((7, 3), (5, 2), (3, 1), (3, 1)):
            h, w = _conv_out(h, kernel, stride), _conv_out(w, kernel, stride)
        if h < 1 or w < 1:
            raise ConfigError(f"reward.obs_shape frames of {height}x{width} are too small for the T-REX CNN (>= 31x31)")
        self.fc = nn.Linear(CNN_FILTERS * h * w, CNN_FC_HIDDEN)
        self.out = nn.Linear(CNN_FC_HIDDEN, 1, bias=False)  # see OUTPUT_BIAS_NOTE
        with torch.no_grad():
            self.out.weight.mul_(OUTPUT_INIT_SCALE)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        scale = (self.mask * (1.0 / 255.0)).unsqueeze(-1)  # (H, W, 1)
        x = obs.to(torch.float32) * scale
        x = self.conv(x.permute(0, 3, 1, 2))
        x = F.leaky_relu(self.fc(x.flatten(1)))
        return self.out(x).squeeze(-1)


def check_net_args(
    kind: str, obs_shape: Sequence[int], mask: np.ndarray | None
) -> tuple[tuple[int, ...], np.ndarray | None]:
    """``(obs_shape as ints, mask as float32 or None)`` once they fit net ``kind``, else ConfigError."""
    check_kind(kind)
    shape = tuple(int(s) for s in obs_shape)
    require(all(s >= 1 for s in shape), "reward.obs_shape", f"must have positive sizes, got {shape}")
    if kind == "mlp":
        require(len(shape) == 1, "reward.obs_shape", f"must be (obs_dim,) for the mlp reward net, got {shape}")
        require(mask is None, "reward.mask", "must be None for the mlp reward net (masks are for Atari frames)")
        return shape, None
    require(
        len(shape) == 3,
        "reward.obs_shape",
        f"must be (H, W, C) channel-last frames for the cnn reward net, got {shape}",
    )
    require(mask is not None, "reward.mask", "is required for the cnn reward net: pass Task.frame_mask()")
    mask_arr = np.asarray(mask, dtype=np.float32)
    require(
        mask_arr.shape == shape[:2],
        "reward.mask",
        f"must have the frame shape {shape[:2]}, got {mask_arr.shape}",
    )
    require(
        bool(np.isin(mask_arr, (0.0, 1.0)).all()),
        "reward.mask",
        "must contain only 0 (masked) and 1 (kept)",
    )
    return shape, mask_arr


def make_reward_net(
    kind: RewardKind,
    obs_shape: Sequence[int],
    mask: np.ndarray | None,
    config: RewardConfig,
    seed: int,
) -> nn.Module:
    """One reward net, its initial weights drawn from torch seeded with ``seed``.

    The global torch RNG is left as it was (``torch.random.fork_rng``).
    """
    shape, mask_arr = check_net_args(kind, obs_shape, mask)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(int(seed))
        if kind == "mlp":
            return MlpReward(shape[0], config.hidden_size, config.n_hidden_layers)
        return CnnReward(mask_arr, in_channels=shape[2])
