"""The reward trainer: an ensemble of reward nets fitted to ranked snippet pairs with the T-REX loss.

:func:`train_reward` checks the data, splits the pairs into training and
held-out pairs, then trains each ensemble member in turn: epochs of shuffled
minibatches (:func:`genil.core.reward.engine.accumulate_pair_gradients`, then one
Adam step), each epoch closed by the member's held-out pair accuracy.

Torch threads are whatever the caller set; nothing here changes them, nor the
global torch RNG. Each member is made on the CPU (the same initial weights on
every device), trained on ``device`` and the model is handed back on the CPU.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import nn

from genil.core.ranking import RankedSet
from genil.core.reward.config import RewardConfig, RewardKind
from genil.core.reward.engine import StepStats, accumulate_pair_gradients, pair_accuracy
from genil.core.reward.model import RewardModel
from genil.core.reward.nets import check_net_args, make_reward_net
from genil.core.snippets import SnippetPairs
from genil.infra.errors import ConfigError, DataError


@dataclass(frozen=True)
class EpochRecord:
    """One epoch of one ensemble member. ``seconds`` is optimisation time only
    (not held-out evaluation nor callbacks). ``states_forwarded`` /
    ``snippet_states``: distinct states forwarded vs states in the snippets."""

    member: int
    epoch: int
    steps: int
    loss: float
    train_acc: float
    heldout_acc: float
    seconds: float
    states_forwarded: int
    snippet_states: int


@dataclass(frozen=True)
class TrainingReport:
    """Per-(member, epoch) records, plus the ensemble's held-out pair accuracy."""

    records: tuple[EpochRecord, ...]
    n_train_pairs: int
    n_heldout_pairs: int
    ensemble_heldout_acc: float
    seconds: float
    precision: str = "float32"


@dataclass(frozen=True)
class TrainingProgress:
    """Passed to ``train_reward``'s callback after every optimiser step.

    ``train_seconds``: this member's optimisation time so far (held-out
    evaluation and callback time excluded). ``net``: the member being trained
    (its weights after the step; do not modify it).
    """

    member: int
    epoch: int
    step: int
    pairs_seen: int
    loss: float
    train_seconds: float
    net: nn.Module


Callback = Callable[[TrainingProgress], bool | None]


@dataclass(frozen=True)
class _Setup:
    """What the training of every member reads. ``heldout`` is empty when nothing is held out."""

    ranked: RankedSet
    train: SnippetPairs
    heldout: SnippetPairs
    config: RewardConfig
    max_states: int
    precision: str
    say: Callable[[str], Any]
    callback: Callback | None
    device: str = "cpu"


@dataclass
class _Epoch:
    """One epoch of one member while it runs: where it is, and sums over its steps so far."""

    member: int
    epoch: int
    steps_before: int  # this member's steps in its earlier epochs
    seconds_before: float  # this member's optimisation time in its earlier epochs
    steps: int = 0
    loss_sum: float = 0.0
    correct: int = 0
    seen: int = 0
    forwarded: int = 0
    snippet_states: int = 0
    seconds: float = 0.0
    stopped: bool = False

    def add(self, stats: StepStats) -> None:
        self.steps += 1
        self.loss_sum += stats.loss * stats.n_pairs
        self.correct += stats.correct
        self.seen += stats.n_pairs
        self.forwarded += stats.states_forwarded
        self.snippet_states += stats.snippet_states

    def record(self, heldout_acc: float) -> EpochRecord:
        seen = max(self.seen, 1)
        return EpochRecord(
            self.member,
            self.epoch,
            self.steps,
            self.loss_sum / seen,
            self.correct / seen,
            heldout_acc,
            self.seconds,
            self.forwarded,
            self.snippet_states,
        )


class _Stopwatch:
    """Wall seconds since it was made, less the time spent inside :meth:`paused`."""

    def __init__(self) -> None:
        self._start = time.perf_counter()
        self._paused = 0.0

    def elapsed(self) -> float:
        return time.perf_counter() - self._start - self._paused

    @contextmanager
    def paused(self) -> Iterator[None]:
        pause = time.perf_counter()
        try:
            yield
        finally:
            self._paused += time.perf_counter() - pause


def train_reward(
    ranked: RankedSet,
    pairs: SnippetPairs,
    model_kind: RewardKind,
    obs_shape: Sequence[int],
    mask: np.ndarray | None,
    config: RewardConfig,
    rng: np.random.Generator,
    log: Callable[[str], Any] | None = None,
    *,
    callback: Callback | None = None,
    device: str = "cpu",
) -> tuple[RewardModel, TrainingReport]:
    """Train a T-REX reward ensemble on ranked snippet ``pairs`` of ``ranked``.

    ``rng`` draws, in order: the held-out split (``pairs.split``), then per
    member an init seed and a shuffling seed. Same ``rng`` state, same weights
    (on one machine and device). ``callback(progress)`` runs after each optimiser
    step; returning True ends the current member's training early (its partial
    epoch is recorded; later members train normally). ``device``: ``cpu`` or
    ``cuda`` (:mod:`genil.infra.devices`), where the members train.
    """
    shape, mask_arr = check_net_args(model_kind, obs_shape, mask)
    _check_training_data(ranked, pairs, shape)
    train, heldout = _split_pairs(pairs, config.heldout_fraction, rng)
    seeds = rng.integers(0, np.iinfo(np.int64).max, size=(config.ensemble_size, 2), dtype=np.int64)
    setup = _Setup(
        ranked,
        train,
        heldout,
        config,
        config.max_states(model_kind),
        config.resolved_precision(device),
        log or (lambda _message: None),
        callback,
        device,
    )
    started = time.perf_counter()
    members: list[nn.Module] = []
    records: list[EpochRecord] = []
    for member in range(config.ensemble_size):
        net = make_reward_net(model_kind, shape, mask_arr, config, int(seeds[member, 0])).to(device)
        records += _train_member(setup, net, member, np.random.default_rng(int(seeds[member, 1])))
        members.append(net)
    model = RewardModel(model_kind, shape, mask_arr, config, members)
    model.eval()
    ensemble_acc = _ensemble_heldout_accuracy(setup, model, records[-1])
    model.cpu()
    report = TrainingReport(
        tuple(records), len(train), len(heldout), ensemble_acc, time.perf_counter() - started, setup.precision
    )
    return model, report


def _check_training_data(ranked: RankedSet, pairs: SnippetPairs, shape: tuple[int, ...]) -> None:
    """DataError unless the pool's states have the net's ``shape`` and are finite, and pairs fit ``ranked``."""
    pool = ranked.pool
    if tuple(pool.shape[1:]) != shape:
        raise DataError(
            f"ranked set states have shape {tuple(pool.shape[1:])} but the reward net expects {shape}; "
            "pass the task's observation shape"
        )
    if np.issubdtype(pool.dtype, np.floating) and not np.isfinite(pool).all():
        bad_row = int(np.argwhere(~np.isfinite(pool.reshape(len(pool), -1)))[0, 0])
        raise DataError(f"ranked set state {bad_row} is NaN or infinite; clean the demonstrations first")
    if len(pairs) == 0:
        raise DataError(
            "no snippet pairs to train the reward on; sample more pairs (ranking.n_pairs) or rank more trajectories"
        )
    pairs.check_fits(ranked)


def _split_pairs(
    pairs: SnippetPairs, heldout_fraction: float, rng: np.random.Generator
) -> tuple[SnippetPairs, SnippetPairs]:
    """(train, held-out) pairs; with ``heldout_fraction`` 0 all pairs train and ``rng`` is not drawn from."""
    if heldout_fraction > 0:
        train, heldout = pairs.split(heldout_fraction, rng)
    else:
        train, heldout = pairs, pairs.take(slice(0, 0))
    if len(train) == 0:
        raise DataError(
            f"all {len(pairs)} snippet pairs were held out; lower reward.heldout_fraction ({heldout_fraction}) "
            "or sample more pairs"
        )
    return train, heldout


def _train_member(setup: _Setup, net: nn.Module, member: int, shuffle_rng: np.random.Generator) -> list[EpochRecord]:
    """Train ``net`` in place for ``config.epochs`` epochs, or until the callback stops it; one record per epoch."""
    config = setup.config
    optimizer = torch.optim.Adam(net.parameters(), lr=config.learning_rate, weight_decay=config.weight_decay)
    net.train()
    records: list[EpochRecord] = []
    steps_before, seconds_before = 0, 0.0
    for epoch in range(config.epochs):
        order = shuffle_rng.permutation(len(setup.train))
        current = _Epoch(member, epoch, steps_before, seconds_before)
        _train_epoch(setup, net, optimizer, order, current)
        record = current.record(_heldout_accuracy(setup, net))
        records.append(record)
        _log_epoch(setup, record)
        if current.stopped:
            break
        steps_before += current.steps
        seconds_before += current.seconds
    net.eval()
    return records


def _train_epoch(
    setup: _Setup, net: nn.Module, optimizer: torch.optim.Optimizer, order: np.ndarray, current: _Epoch
) -> None:
    """One pass over the training pairs in ``order``, ``batch_pairs`` per step, summed into ``current``."""
    batch_pairs = setup.config.batch_pairs
    watch = _Stopwatch()
    for start in range(0, len(order), batch_pairs):
        stats = _batch_step(setup, net, optimizer, order[start : start + batch_pairs], current)
        current.add(stats)
        if _callback_stops(setup, net, current, stats, watch):
            current.stopped = True
            break
    current.seconds = watch.elapsed()


def _batch_step(
    setup: _Setup, net: nn.Module, optimizer: torch.optim.Optimizer, batch: np.ndarray, current: _Epoch
) -> StepStats:
    """One optimiser step on the training pairs ``batch`` (B,); ConfigError if the loss is not finite."""
    optimizer.zero_grad(set_to_none=True)
    stats = accumulate_pair_gradients(net, setup.ranked, setup.train, batch, setup.max_states, setup.precision)
    if not math.isfinite(stats.loss):
        step = current.steps_before + current.steps + 1
        raise ConfigError(
            f"reward.learning_rate {setup.config.learning_rate} made training diverge (loss {stats.loss} at "
            f"member {current.member + 1} step {step}); lower it"
        )
    optimizer.step()
    return stats


def _callback_stops(setup: _Setup, net: nn.Module, current: _Epoch, stats: StepStats, watch: _Stopwatch) -> bool:
    """Run the callback on the step just taken, off the clock; whether it asks to stop this member."""
    if setup.callback is None:
        return False
    progress = TrainingProgress(
        current.member,
        current.epoch,
        current.steps_before + current.steps,
        current.seen,
        stats.loss,
        current.seconds_before + watch.elapsed(),
        net,
    )
    with watch.paused():
        return bool(setup.callback(progress))


def _heldout_accuracy(setup: _Setup, net: nn.Module) -> float:
    """``net``'s accuracy on the held-out pairs (NaN when there are none), in eval mode; ``net`` trains on after."""
    if len(setup.heldout) == 0:
        return float("nan")
    net.eval()
    accuracy = pair_accuracy(net, setup.ranked, setup.heldout, setup.max_states)
    net.train()
    return accuracy


def _log_epoch(setup: _Setup, record: EpochRecord) -> None:
    config = setup.config
    setup.say(
        f"reward member {record.member + 1}/{config.ensemble_size} epoch {record.epoch + 1}/{config.epochs}: "
        f"loss {record.loss:.4f}, train acc {record.train_acc:.3f}, held-out acc {record.heldout_acc:.3f} "
        f"({len(setup.heldout)} pairs), {record.seconds:.1f}s ({setup.precision}), "
        f"forwarded {record.states_forwarded}/{record.snippet_states} snippet states"
    )


def _ensemble_heldout_accuracy(setup: _Setup, model: RewardModel, last: EpochRecord) -> float:
    """The whole ensemble's held-out pair accuracy; with one member (or none held out), ``last``'s."""
    if len(setup.heldout) == 0 or len(model.members) == 1:
        return last.heldout_acc
    accuracy = pair_accuracy(model, setup.ranked, setup.heldout, setup.max_states)
    setup.say(f"reward ensemble of {len(model.members)}: held-out acc {accuracy:.3f}")
    return accuracy
