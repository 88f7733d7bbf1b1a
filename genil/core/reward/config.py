"""Reward-learning settings: :class:`RewardConfig` and the net kinds and precisions it accepts.

``RewardConfig(precision="bfloat16")`` (or ``"auto"`` on CPUs with AMX) trains
in bf16 autocast, fp32 weights, optimiser, sums and loss: ~3.5x faster MLP
steps. The default is float32 (the same numbers on every CPU).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import asdict, dataclass, fields
from typing import Any, Literal

from genil.infra.checks import bounded, check_fields
from genil.infra.errors import require

RewardKind = Literal["mlp", "cnn"]
KINDS: tuple[str, ...] = ("mlp", "cnn")
PRECISIONS: tuple[str, ...] = ("auto", "float32", "bfloat16")

#: Cap on distinct states forwarded at once when ``max_states_per_batch`` is None.
#: MLP: a state costs a few KB of activations, so a whole batch goes in one pass.
#: CNN: a state costs ~0.4 MB in a forward+backward (float input 113 KB, saved
#: activations, transient copies), so 1024 states stay well under 1 GB.
DEFAULT_MAX_STATES: dict[str, int] = {"mlp": 1 << 16, "cnn": 1024}


@dataclass(frozen=True)
class RewardConfig:
    """Reward-learning hyper-parameters.

    ``hidden_size`` / ``n_hidden_layers``: the MLP (paper: 3 x 256); the CNN's
    fully connected layer is fixed at 64 (T-REX).
    ``learning_rate``, ``weight_decay``: Adam.
    ``epochs``: passes over the training pairs, per ensemble member.
    ``batch_pairs``: pairs per optimiser step; the loss is the *mean* pairwise
    cross-entropy over the batch. T-REX used one pair per step (lr 1e-4 or
    5e-5). Batching is what makes deduplication pay: a step costs about one
    forward+backward per *distinct* state, and over a 14 000-state pool a
    batch of 64 pairs of 100-300 steps has ~10 000 distinct states in 25 000
    snippet states, a batch of 256 ~13 500 in 100 000, so large batches are
    nearly free per step. GenIL's pool is smaller still (offspring reuse the
    demos' states). Defaults (256 pairs, lr 2e-3, 3 epochs) were chosen on
    the synthetic task of ``benchmarks/test_bench_reward.py`` (8 data seeds):
    they reach the held-out quality of T-REX's one-pair-per-step loop (lr
    1e-4, one epoch) in about one epoch (median 7-8 steps to Spearman 0.93;
    lr 1e-3 or 128 pairs need ~30 % more steps, larger batches or lr 3e-3+
    no fewer), and train a small T-REX CNN stably on synthetic frames.
    ``ensemble_size``: independent members (own init, own shuffling); the
    model's reward is their mean.
    ``heldout_fraction``: pairs held out to report pair accuracy (0 disables).
    ``max_states_per_batch``: cap on distinct states forwarded in one pass;
    ``None`` picks :data:`DEFAULT_MAX_STATES` for the net kind. Larger batches
    run in exact two-pass chunks (see :mod:`genil.core.reward.engine`), so this
    bounds memory, not the batch.
    ``precision``: of the training forward/backward passes. ``"bfloat16"`` is
    CPU autocast mixed precision (fp32 weights, Adam state, segment sums and
    loss; bf16 matmuls and convolutions): on CPUs with AMX it makes the MLP
    step ~3.5x and the CNN step ~1.4x faster. On a CUDA device (``--device``)
    ``"bfloat16"`` is CUDA autocast the same way. ``"auto"`` picks bfloat16
    where the CPU has AMX tiles, or the GPU bf16 support, and float32
    elsewhere (the choice is recorded in :attr:`TrainingReport.precision`). Prediction (``per_step_rewards``,
    ``predict_returns``, held-out accuracy) is always float32. The default is
    ``"float32"``: a config then gives the same numbers on every CPU, which
    ``"auto"`` does not promise (it depends on the machine).
    """

    hidden_size: int = bounded(256, ge=1, le=65536, why="(wider nets do not fit one machine's memory)")
    n_hidden_layers: int = bounded(3, ge=1, le=256)
    learning_rate: float = bounded(2e-3, gt=0)
    weight_decay: float = bounded(0.0, ge=0)
    epochs: int = bounded(3, ge=1)
    batch_pairs: int = bounded(256, ge=1)
    ensemble_size: int = bounded(1, ge=1, le=1024)
    heldout_fraction: float = bounded(0.1, ge=0, lt=1)
    max_states_per_batch: int | None = bounded(None, ge=1, why="(None: the per-net default)")
    precision: str = bounded("float32", choices=PRECISIONS)

    def __post_init__(self) -> None:
        check_fields(self, "reward")

    def resolved_precision(self, device: str = "cpu") -> str:
        """``precision`` with ``"auto"`` resolved for this CPU, or for the GPU when ``device`` is ``cuda``."""
        if self.precision != "auto":
            return self.precision
        if device == "cuda":
            import torch  # here: the config layer reads this module and must not import torch

            return "bfloat16" if torch.cuda.is_bf16_supported() else "float32"
        fast = cpu_has_amx()
        return "bfloat16" if fast else "float32"

    def max_states(self, kind: str) -> int:
        """The resolved cap on distinct states per forward pass for net ``kind``."""
        if self.max_states_per_batch is not None:
            return int(self.max_states_per_batch)
        return DEFAULT_MAX_STATES[check_kind(kind)]

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> RewardConfig:
        known = {f.name for f in fields(cls)}
        for key in data:
            require(key in known, f"reward.{key}", f"is not a reward setting; known: {', '.join(sorted(known))}")
        return cls(**dict(data))


def cpu_has_amx() -> bool:
    """Whether this CPU has AMX tiles (native bf16 matmul), per torch."""
    import torch  # here: the config layer reads this module and must not import torch

    probe = getattr(torch.cpu, "_is_amx_tile_supported", None)
    try:
        return bool(probe()) if probe is not None else False
    except Exception:  # noqa: BLE001 - a private probe; absent or failing means no
        return False


def check_kind(kind: str) -> str:
    """``kind`` if it is a reward-net kind (:data:`KINDS`), else ConfigError."""
    require(kind in KINDS, "reward.kind", f"must be one of {', '.join(KINDS)}, got {kind!r}")
    return kind
