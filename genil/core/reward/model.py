"""The reward model: an ensemble of reward nets whose reward is their mean, and its file format.

:meth:`RewardModel.save` writes weights and constructor arguments in one
``torch.save`` file (``format`` ``"genil-reward"``, ``version`` 1), atomically;
:meth:`RewardModel.load` reads it back or raises DataError naming the file and
the fix.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch
from torch import nn

from genil.core.reward.config import RewardConfig, RewardKind
from genil.core.reward.engine import device_of
from genil.core.reward.nets import check_net_args, make_reward_net
from genil.infra.errors import ConfigError, DataError
from genil.infra.store import atomic_write

FILE_FORMAT = "genil-reward"
FILE_VERSION = 1


class RewardModel(nn.Module):
    """An ensemble of ``config.ensemble_size`` reward nets; the reward is their MEAN.

    (The published reference code's RL wrapper used only the last member; here
    :meth:`forward` averages every member and is what all callers use.)

    ``members`` are nets from :func:`make_reward_net`; when omitted, fresh nets
    seeded ``0 .. M-1`` are built (e.g. to receive a state dict on load).
    """

    def __init__(
        self,
        kind: RewardKind,
        obs_shape: Sequence[int],
        mask: np.ndarray | None,
        config: RewardConfig,
        members: Sequence[nn.Module] | None = None,
    ) -> None:
        super().__init__()
        shape, mask_arr = check_net_args(kind, obs_shape, mask)
        self.kind = kind
        self.obs_shape = shape
        self.mask = None if mask_arr is None else mask_arr.copy()
        self.config = config
        if members is None:
            members = [make_reward_net(kind, shape, mask_arr, config, seed) for seed in range(config.ensemble_size)]
        if len(members) == 0:
            raise ConfigError("reward.ensemble_size must be >= 1: a reward model needs at least one member")
        self.members = nn.ModuleList(members)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        """Per-state reward (B,): the mean over members."""
        if len(self.members) == 1:
            return self.members[0](obs)
        return torch.stack([member(obs) for member in self.members], dim=0).mean(dim=0)

    # -- numpy conveniences -------------------------------------------------

    def _check_observations(self, obs: np.ndarray, name: str) -> np.ndarray:
        obs = np.asarray(obs)
        if obs.ndim != len(self.obs_shape) + 1 or tuple(obs.shape[1:]) != self.obs_shape:
            raise DataError(
                f"{name} has shape {obs.shape}; the reward model expects (T, {', '.join(map(str, self.obs_shape))})"
            )
        if np.issubdtype(obs.dtype, np.floating) and not np.isfinite(obs).all():
            raise DataError(f"{name} contains NaN or infinite values; clean the observations first")
        return obs

    def _pieces(self, obs: np.ndarray, chunk_size: int | None):
        """(slice, tensor) chunks of at most ``chunk_size`` states (default: the net's cap), on the model's device."""
        chunk = chunk_size or self.config.max_states(self.kind)
        device = device_of(self)
        for start in range(0, len(obs), chunk):
            yield slice(start, start + chunk), torch.from_numpy(np.ascontiguousarray(obs[start : start + chunk])).to(device)

    @torch.no_grad()
    def per_step_rewards(self, obs: np.ndarray, chunk_size: int | None = None) -> np.ndarray:
        """Reward of every state of ``obs`` (T, *obs_shape), as float32 (T,)."""
        obs = self._check_observations(obs, "observations")
        out = np.empty(len(obs), dtype=np.float32)
        for where, piece in self._pieces(obs, chunk_size):
            out[where] = self(piece).cpu().numpy()
        return out

    @torch.no_grad()
    def member_rewards(self, obs: np.ndarray, chunk_size: int | None = None) -> np.ndarray:
        """Each member's reward of every state of ``obs`` (T, *obs_shape), as float32 (n_members, T)."""
        obs = self._check_observations(obs, "observations")
        out = np.empty((len(self.members), len(obs)), dtype=np.float32)
        for where, piece in self._pieces(obs, chunk_size):
            for k, member in enumerate(self.members):
                out[k, where] = member(piece).cpu().numpy()
        return out

    @torch.no_grad()
    def predict_returns(self, observation_arrays: Sequence[np.ndarray], chunk_size: int | None = None) -> np.ndarray:
        """Predicted return (sum of per-state reward) of each trajectory, float64 (n,)."""
        returns = np.empty(len(observation_arrays), dtype=np.float64)
        for k, obs in enumerate(observation_arrays):
            obs = self._check_observations(obs, f"trajectory {k}")
            returns[k] = float(self.per_step_rewards(obs, chunk_size).astype(np.float64).sum())
        return returns

    # -- persistence --------------------------------------------------------

    def save(self, path: str | Path) -> Path:
        """Write the model (weights + constructor arguments) to ``path`` atomically."""
        payload = {
            "format": FILE_FORMAT,
            "version": FILE_VERSION,
            "kind": self.kind,
            "obs_shape": list(self.obs_shape),
            "mask": None if self.mask is None else torch.from_numpy(self.mask.copy()),
            "config": self.config.to_dict(),
            "n_members": len(self.members),
            "state_dict": {k: v.detach().clone() for k, v in self.state_dict().items()},
        }
        return atomic_write(Path(path), lambda tmp: torch.save(payload, tmp))

    @classmethod
    def load(cls, path: str | Path) -> RewardModel:
        """Read a model written by :meth:`save`; DataError if missing, corrupt or truncated."""
        path = Path(path)
        if not path.is_file():
            raise DataError(f"reward model file {path} does not exist; train the reward first or fix the path")
        fix = "delete it and train the reward again"
        try:
            payload = torch.load(path, map_location="cpu", weights_only=True)
        except Exception as error:  # torch raises RuntimeError/EOFError/UnpicklingError/... on bad bytes
            raise DataError(
                f"reward model file {path} is corrupt or truncated ({type(error).__name__}: {error}); {fix}"
            ) from None
        if not isinstance(payload, dict) or payload.get("format") != FILE_FORMAT:
            raise DataError(f"{path} is not a genil reward model file; {fix}")
        if payload.get("version") != FILE_VERSION:
            raise DataError(
                f"reward model file {path} has version {payload.get('version')!r}, this code reads {FILE_VERSION}; {fix}"
            )
        try:
            mask = payload["mask"]
            config = RewardConfig.from_dict(payload["config"])
            members = [
                make_reward_net(
                    payload["kind"], payload["obs_shape"], None if mask is None else mask.numpy(), config, 0
                )
                for _ in range(int(payload["n_members"]))
            ]
            model = cls(payload["kind"], payload["obs_shape"], None if mask is None else mask.numpy(), config, members)
            model.load_state_dict(payload["state_dict"])
        except (KeyError, TypeError, ValueError, RuntimeError, ConfigError) as error:
            raise DataError(f"reward model file {path} is inconsistent ({error}); {fix}") from None
        model.eval()
        return model
