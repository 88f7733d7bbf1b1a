"""The T-REX pairwise loss and the distinct-state gradient engine.

A snippet's predicted return is the sum of ``r_theta`` over its states, and the
loss over a ranked pair is the Bradley-Terry / softmax cross-entropy over the
two predicted returns (T-REX, Brown et al. 2019; the GenIL paper's equation in
§Method).

Speed and memory
    Snippets of one ranked set overlap heavily (5000 pairs of 100-300 steps
    drawn from ~14 trajectories of ~1000 steps visit every state dozens of
    times). Each training step therefore forwards every *distinct* pool state
    of its minibatch once: the batch's flat pool indices are deduplicated
    with ``np.unique(..., return_inverse=True)``, the unique states are gathered
    from the pool (never the snippets' observations, which for Atari would be
    tens of GB), and snippet returns are segment sums of ``r_unique[inverse]``.

    When a batch has more distinct states than ``max_states_per_batch``
    (always for the CNN at the default settings) the step runs in two passes
    that give exactly the same gradient: (1) a no-grad forward of the unique
    states in chunks gives the snippet returns, the loss and ``dL/dR`` for
    every snippet return ``R``; each unique state's gradient weight is the sum
    of ``dL/dR`` over the snippets that contain it; (2) each chunk is forwarded
    again with grad and back-propagated with those weights. Memory is bounded
    by one chunk regardless of the batch size, and deduplication still spans
    the whole batch (splitting the batch into sub-batches of pairs would lose
    it).

    In both cases the loss gradient is formed on the (B, 2) snippet returns
    and pushed back to the unique states by one ``index_add`` (no autograd
    graph over the S snippet states), then through the net with
    ``r_unique.backward(weights)``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from genil.core.ranking import RankedSet
from genil.core.snippets import SnippetPairs


def trex_loss(returns: torch.Tensor, labels: torch.Tensor) -> torch.Tensor:
    """Mean Bradley-Terry / softmax cross-entropy; ``returns`` (B, 2), ``labels`` (B,) in {0, 1}."""
    return F.cross_entropy(returns, labels)


#: Gradients of the loss w.r.t. snippet returns below this are set to 0. A pair
#: predicted correctly by a margin of ~90 (easy: a return sums 100-300 states)
#: has dL/dR = sigmoid(-margin) in float32's subnormal range, and subnormal
#: arithmetic makes the whole backward pass 10-30x slower on x86 CPUs (seen:
#: steps going from 0.05 s to 1.3 s as training converges). Such gradients are
#: ~1e-12 of Adam's eps, so zeroing them changes no update measurably.
GRAD_FLOOR = 1e-20


def _flush_tiny(grad: torch.Tensor) -> torch.Tensor:
    return grad.masked_fill(grad.abs() < GRAD_FLOOR, 0.0)


def unique_with_inverse(pool_indices: np.ndarray, n_pool: int) -> tuple[np.ndarray, np.ndarray]:
    """``np.unique(pool_indices, return_inverse=True)`` for indices in ``[0, n_pool)``.

    Same result (sorted unique rows, inverse map), but through an O(S + N)
    lookup table instead of an O(S log S) sort when the pool is not much
    larger than the batch (5x faster at 25k indices, 20x at 1.8M).
    """
    pool_indices = np.asarray(pool_indices, dtype=np.int64).reshape(-1)
    if n_pool > 8 * len(pool_indices) + (1 << 16):
        unique, inverse = np.unique(pool_indices, return_inverse=True)
        return unique, inverse.reshape(-1).astype(np.int64, copy=False)
    present = np.zeros(n_pool, dtype=bool)
    present[pool_indices] = True
    unique = np.flatnonzero(present)
    remap = np.empty(n_pool, dtype=np.int64)
    remap[unique] = np.arange(len(unique), dtype=np.int64)
    return unique, remap[pool_indices]


def device_of(net: nn.Module) -> torch.device:
    """Where ``net``'s weights are (the CPU for a net without any): every tensor of its loss is made there."""
    weight = next(net.parameters(), None)
    return torch.device("cpu") if weight is None else weight.device


def _unique_states(
    ranked: RankedSet, pairs: SnippetPairs, which: np.ndarray, device: torch.device
) -> tuple[np.ndarray, torch.Tensor, torch.Tensor]:
    """Distinct pool rows (U,) of pairs ``which``, each snippet state's row among them (S,), its segment (S,)."""
    pool_indices, segment_ids = pairs.flat_indices(ranked, which)
    unique, inverse = unique_with_inverse(pool_indices, len(ranked.pool))
    segments = torch.from_numpy(np.asarray(segment_ids, dtype=np.int64))
    return unique, torch.from_numpy(inverse).to(device), segments.to(device)


def _segment_returns(
    r_unique: torch.Tensor, inverse: torch.Tensor, segments: torch.Tensor, n_pairs: int
) -> torch.Tensor:
    returns = torch.zeros(2 * n_pairs, dtype=r_unique.dtype, device=r_unique.device)
    return returns.index_add(0, segments, r_unique[inverse]).view(n_pairs, 2)


def _forward_states(net: nn.Module, ranked: RankedSet, indices: np.ndarray, bf16: bool = False) -> torch.Tensor:
    obs = torch.from_numpy(np.ascontiguousarray(ranked.gather(indices))).to(device_of(net))
    if not bf16:
        return net(obs)
    with torch.autocast(device_type=obs.device.type, dtype=torch.bfloat16):
        rewards = net(obs)
    return rewards.float()


def _forward_chunks(
    net: nn.Module, ranked: RankedSet, unique: np.ndarray, max_states: int, bf16: bool = False
) -> torch.Tensor:
    return torch.cat(
        [_forward_states(net, ranked, unique[s : s + max_states], bf16) for s in range(0, len(unique), max_states)]
    )


def snippet_returns(
    net: nn.Module, ranked: RankedSet, pairs: SnippetPairs, which: np.ndarray | None = None
) -> torch.Tensor:
    """Predicted returns (B, 2) of the pairs ``which`` (all when None), differentiable.

    One forward of every distinct state, autograd through the segment sums:
    the simple form of what :func:`accumulate_pair_gradients` computes, for
    small batches and tests.
    """
    which = np.arange(len(pairs.label)) if which is None else np.asarray(which, dtype=np.int64)
    unique, inverse, segments = _unique_states(ranked, pairs, which, device_of(net))
    return _segment_returns(_forward_states(net, ranked, unique), inverse, segments, len(which))


@dataclass(frozen=True)
class StepStats:
    """One batch: its mean loss, pairs ranked right, pairs, distinct states forwarded, snippet states."""

    loss: float
    correct: int
    n_pairs: int
    states_forwarded: int
    snippet_states: int


def accumulate_pair_gradients(
    net: nn.Module,
    ranked: RankedSet,
    pairs: SnippetPairs,
    which: np.ndarray,
    max_states: int,
    precision: str = "float32",
) -> StepStats:
    """Add d(mean T-REX loss over pairs ``which``)/d(theta) into ``net``'s ``.grad``.

    Every distinct pool state of the batch is forwarded once. The snippet
    returns ``R`` are segment sums of the unique states' rewards ``r``, so
    ``dL/dr_u = sum of dL/dR over the snippets containing u``: the loss
    gradient is formed on the (B, 2) returns and pushed back to ``r`` by one
    index_add, then through the net with ``r.backward(weights)`` (no autograd
    graph over the S snippet states). Up to ``max_states`` distinct states:
    one forward with grad. More: a no-grad forward in chunks, then each chunk
    forwarded again with grad and back-propagated with its weights, so memory
    is bounded by one chunk; the gradient is the same. ``precision``:
    ``"float32"`` or ``"bfloat16"`` (autocast for the net only, on the net's device). Every tensor is
    made on the net's device.
    """
    bf16 = precision == "bfloat16"
    which = np.asarray(which, dtype=np.int64)
    n_pairs = len(which)
    device = device_of(net)
    labels = torch.from_numpy(np.asarray(pairs.label, dtype=np.int64)[which]).to(device)
    unique, inverse, segments = _unique_states(ranked, pairs, which, device)
    n_unique = len(unique)
    one_pass = n_unique <= max_states
    if one_pass:
        r_unique = _forward_states(net, ranked, unique, bf16)
    else:
        with torch.no_grad():
            r_unique = _forward_chunks(net, ranked, unique, max_states, bf16)
    with torch.no_grad():
        returns = _segment_returns(r_unique.detach(), inverse, segments, n_pairs)
    leaf = returns.clone().requires_grad_(True)
    loss = trex_loss(leaf, labels)
    (grad_returns,) = torch.autograd.grad(loss, leaf)
    grad_returns = _flush_tiny(grad_returns).reshape(-1)
    weights = torch.zeros(n_unique, dtype=grad_returns.dtype, device=device).index_add_(0, inverse, grad_returns[segments])
    if one_pass:
        r_unique.backward(weights)
    else:
        for s in range(0, n_unique, max_states):
            _forward_states(net, ranked, unique[s : s + max_states], bf16).backward(weights[s : s + max_states])
    correct = int(((returns[:, 1] > returns[:, 0]).long() == labels).sum())
    return StepStats(float(loss.detach()), correct, n_pairs, n_unique, len(inverse))


@torch.no_grad()
def pair_accuracy(
    net: nn.Module, ranked: RankedSet, pairs: SnippetPairs, max_states: int, which: np.ndarray | None = None
) -> float:
    """Fraction of pairs whose better snippet gets the higher predicted return (NaN if none).

    All distinct states of the selected pairs are forwarded once, in chunks.
    """
    which = np.arange(len(pairs.label)) if which is None else np.asarray(which, dtype=np.int64)
    if len(which) == 0:
        return float("nan")
    device = device_of(net)
    unique, inverse, segments = _unique_states(ranked, pairs, which, device)
    returns = _segment_returns(_forward_chunks(net, ranked, unique, max_states), inverse, segments, len(which))
    labels = torch.from_numpy(np.asarray(pairs.label, dtype=np.int64)[which]).to(device)
    return float(((returns[:, 1] > returns[:, 0]).long() == labels).double().mean())
