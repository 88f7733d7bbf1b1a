"""Reward learning: time to equal quality, fast trainer vs a naive T-REX loop.

Run: ``python -m pytest benchmarks/test_bench_reward.py --benchmark-only -s``.

Data: synthetic HalfCheetah-shaped trajectories (17-dim states, 1000 steps).
A trajectory is an AR(1) walk around a mean ``skill * u + nuisance``; the true
per-state reward is ``u.s + 0.5 sin(2 v.s)`` and a step's *rank* is that plus
unit Gaussian noise. 14 ranked trajectories (skills in [-1, 1]), 5000 snippet
pairs of 100-300 steps labelled by summed rank. Quality is the Spearman
correlation of predicted vs true return on 40 *held-out* trajectories whose
skills span [-1.5, 1.5] (so some lie outside the training range).

(a) the naive reference, as in the published T-REX code: one pair per Adam
    step (lr 1e-4), both snippets' states forwarded through the MLP, loss,
    backward, step; one epoch over the training pairs.
(b) ``train_reward`` with the default :class:`RewardConfig`; the held-out
    Spearman is evaluated after every optimiser step (evaluation time is not
    counted) until it is within 0.02 of what (a) reached after its epoch.
Both use the same reward net (and its initialisation) and the same training
pairs. This is repeated on 5 synthetic data sets (seeds); the quality one
naive epoch reaches varies a lot between them, and so does the ratio.

The median ratio of (a)'s epoch time to (b)'s time to that quality is printed
(target >= 3, ``meets_target``; ``GENIL_BENCH_STRICT=1`` fails below it, off by
default because of machine load) and stored in ``benchmark.extra_info`` (per seed too), in wall seconds and in process CPU seconds
(the latter is less disturbed by other jobs on a shared machine; the load
average is recorded too). (b) is also run in the other precision (bf16
autocast when the default is float32), which is ~3.5x faster per step on CPUs
with AMX. Both use the caller's torch thread count, and
flush-to-zero is on for both (so the naive loop is not slowed by subnormal floats, which the fast
trainer avoids by itself; see ``genil.core.reward.engine.GRAD_FLOOR``).
"""

from __future__ import annotations

import dataclasses
import os
import time

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from scipy.stats import spearmanr

from genil.core.ranking import RankedSet, RankedTrajectory
from genil.core.reward.config import RewardConfig
from genil.core.reward.nets import make_reward_net
from genil.core.reward.training import train_reward
from genil.core.snippets import SnippetConfig, sample_snippet_pairs

DIM = 17
LENGTH = 1000
N_TRAIN = 14
N_TEST = 40
NAIVE_LEARNING_RATE = 1e-4
TOLERANCE = 0.02
SEED = 0
SEEDS = (0, 1, 2, 3, 4)
TARGET_RATIO = 3.0
"""Median time-to-equal-quality ratio below which ``GENIL_BENCH_STRICT=1`` fails the benchmark."""


def _rollout(rng: np.random.Generator, u: np.ndarray, skill: float) -> np.ndarray:
    mean = skill * u + rng.normal(size=DIM)
    noise = 0.44 * rng.normal(size=(LENGTH, DIM))
    states = np.empty((LENGTH, DIM))
    x = mean + rng.normal(size=DIM)
    for t in range(LENGTH):
        x = mean + 0.9 * (x - mean) + noise[t]
        states[t] = x
    return states.astype(np.float32)


class World:
    def __init__(self, seed: int = SEED) -> None:
        rng = np.random.default_rng(seed)
        u = rng.normal(size=DIM)
        u /= np.linalg.norm(u)
        v = rng.normal(size=DIM)
        v -= (u @ v) * u
        v /= np.linalg.norm(v)

        def true_reward(states: np.ndarray) -> np.ndarray:
            s = states.astype(np.float64)
            return s @ u + 0.5 * np.sin(2.0 * (s @ v))

        observations = [_rollout(rng, u, skill) for skill in np.linspace(-1.0, 1.0, N_TRAIN)]
        trajectories = tuple(
            RankedTrajectory(
                np.arange(k * LENGTH, (k + 1) * LENGTH),
                true_reward(obs) + rng.normal(size=LENGTH),
                "synthetic",
            )
            for k, obs in enumerate(observations)
        )
        self.ranked = RankedSet(np.concatenate(observations), trajectories)
        self.pairs = sample_snippet_pairs(self.ranked, SnippetConfig(n_pairs=5000, min_length=100, max_length=300), rng)
        self.test = [_rollout(rng, u, skill) for skill in rng.uniform(-1.5, 1.5, size=N_TEST)]
        self.test_returns = np.array([true_reward(obs).sum() for obs in self.test])
        self._test_batch = torch.from_numpy(np.concatenate(self.test))

    @torch.no_grad()
    def spearman(self, net: torch.nn.Module) -> float:
        predicted = net(self._test_batch).double().reshape(N_TEST, LENGTH).sum(dim=1).numpy()
        return float(spearmanr(predicted, self.test_returns).statistic)


@pytest.fixture(scope="module", autouse=True)
def flush_to_zero():
    torch.set_flush_denormal(True)
    yield
    torch.set_flush_denormal(False)


@pytest.fixture(scope="module")
def world():
    return World(SEED)


def naive_epoch(world: World, config: RewardConfig, seed: int) -> tuple[torch.nn.Module, float, float]:
    """The reference loop: one pair per step, same training pairs as ``train_reward`` with ``seed``.

    Returns the net, the epoch's wall seconds and its process CPU seconds.
    """
    train, _ = world.pairs.split(config.heldout_fraction, np.random.default_rng(seed))
    net = make_reward_net("mlp", (DIM,), None, config, seed)
    optimizer = torch.optim.Adam(net.parameters(), lr=NAIVE_LEARNING_RATE)
    trajectories = world.ranked.trajectories
    started, cpu_started = time.perf_counter(), time.process_time()
    for i in np.random.default_rng(seed).permutation(len(train)):
        (a, b), (start_a, start_b), length = train.trajectory[i], train.start[i], int(train.length[i])
        rows = np.concatenate(
            [trajectories[a].indices[start_a : start_a + length], trajectories[b].indices[start_b : start_b + length]]
        )
        rewards = net(torch.from_numpy(world.ranked.gather(rows)))
        logits = torch.stack([rewards[:length].sum(), rewards[length:].sum()]).unsqueeze(0)
        loss = F.cross_entropy(logits, torch.tensor([int(train.label[i])]))
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    return net, time.perf_counter() - started, time.process_time() - cpu_started


def fast_until(world: World, config: RewardConfig, target: float, seed: int) -> dict:
    """``train_reward`` evaluated after every step; stops at ``target`` held-out Spearman."""
    trace: list[tuple[int, float, float, float]] = []
    cpu = {"start": time.process_time(), "evaluating": 0.0}

    def callback(progress) -> bool:
        paused = time.process_time()
        quality = world.spearman(progress.net)
        trace.append((progress.step, progress.train_seconds, quality, paused - cpu["start"] - cpu["evaluating"]))
        cpu["evaluating"] += time.process_time() - paused
        return quality >= target

    model, report = train_reward(
        world.ranked, world.pairs, "mlp", (DIM,), None, config, np.random.default_rng(seed), callback=callback
    )
    reached = [t for t in trace if t[2] >= target]
    step, seconds, quality, cpu_seconds = reached[0] if reached else (trace[-1][0], np.inf, trace[-1][2], np.inf)
    return {
        "step": step,
        "seconds": seconds,
        "cpu_seconds": cpu_seconds,
        "spearman": quality,
        "trace": trace,
        "report": report,
    }


def compare_on_seed(seed: int, config: RewardConfig, other_precision: str) -> dict:
    """Naive epoch, then the fast trainer (default and other precision) chasing its quality."""
    world = World(seed)
    naive_net, naive_seconds, naive_cpu = naive_epoch(world, config, seed)
    naive_quality = world.spearman(naive_net)
    target = naive_quality - TOLERANCE
    chase = dataclasses.replace(config, epochs=20)  # room to get there; it stops at the target
    fast = fast_until(world, chase, target, seed)
    other = fast_until(world, dataclasses.replace(chase, precision=other_precision), target, seed)
    steps_per_epoch = int(np.ceil(fast["report"].n_train_pairs / config.batch_pairs))
    return {
        "seed": seed,
        "naive_epoch_seconds": round(naive_seconds, 2),
        "naive_epoch_cpu_seconds": round(naive_cpu, 2),
        "naive_heldout_spearman": round(naive_quality, 4),
        "fast_steps": fast["step"],
        "fast_epochs": round(fast["step"] / steps_per_epoch, 2),
        "fast_seconds": round(fast["seconds"], 3),
        "fast_spearman": round(fast["spearman"], 4),
        "ratio": round(naive_seconds / fast["seconds"], 1),
        "cpu_ratio": round(naive_cpu / fast["cpu_seconds"], 1),
        f"{other_precision}_steps": other["step"],
        f"{other_precision}_seconds": round(other["seconds"], 3),
        f"{other_precision}_ratio": round(naive_seconds / other["seconds"], 1),
        f"{other_precision}_cpu_ratio": round(naive_cpu / other["cpu_seconds"], 1),
    }


def test_time_to_equal_quality(benchmark):
    """Median over data seeds: how good one naive epoch is varies a lot from seed to seed."""
    config = RewardConfig()  # the defaults are what users get
    precision = config.resolved_precision()
    other_precision = "bfloat16" if precision == "float32" else "float32"
    load_before = os.getloadavg()[0]
    rows = benchmark.pedantic(
        lambda: [compare_on_seed(seed, config, other_precision) for seed in SEEDS], rounds=1, iterations=1
    )
    info = {
        "time_to_equal_quality_ratio": float(np.median([r["ratio"] for r in rows])),
        "cpu_time_ratio": float(np.median([r["cpu_ratio"] for r in rows])),
        "precision": precision,
        f"{other_precision}_time_to_equal_quality_ratio": float(
            np.median([r[f"{other_precision}_ratio"] for r in rows])
        ),
        f"{other_precision}_cpu_time_ratio": float(np.median([r[f"{other_precision}_cpu_ratio"] for r in rows])),
        "per_seed": rows,
        "batch_pairs": config.batch_pairs,
        "learning_rate": config.learning_rate,
        "naive_learning_rate": NAIVE_LEARNING_RATE,
        "torch_threads": torch.get_num_threads(),
        "load_average_before_after": (round(load_before, 2), round(os.getloadavg()[0], 2)),
    }
    info["target_ratio"] = TARGET_RATIO
    info["meets_target"] = info["time_to_equal_quality_ratio"] >= TARGET_RATIO
    benchmark.extra_info.update(info)
    print("\nreward time to equal quality (median over seeds):", {k: v for k, v in info.items() if k != "per_seed"})
    for row in rows:
        print("  ", row)
    assert all(np.isfinite(r["fast_seconds"]) for r in rows), f"the fast trainer never reached the target: {rows}"
    # A loose guard against regressions, behind the strict switch like the other speed targets: wall times on
    # a shared CPU are noisy, and the ratio depends on how good the naive loop's one epoch happens to be.
    if os.environ.get("GENIL_BENCH_STRICT"):
        assert info["meets_target"], info


def test_one_fast_epoch(benchmark, world):
    config = RewardConfig(epochs=1)
    seeds = iter(range(10**6))
    model, report = benchmark.pedantic(
        lambda: train_reward(
            world.ranked, world.pairs, "mlp", (DIM,), None, config, np.random.default_rng(next(seeds))
        ),
        rounds=3,
        iterations=1,
    )
    record = report.records[0]
    benchmark.extra_info.update(
        {
            "epoch_train_seconds": round(record.seconds, 2),
            "steps": record.steps,
            "heldout_pair_acc": round(record.heldout_acc, 4),
            "heldout_spearman": round(world.spearman(model.members[0]), 4),
            "states_forwarded": record.states_forwarded,
            "snippet_states": record.snippet_states,
        }
    )
    print("\none fast epoch:", benchmark.extra_info)
    assert record.heldout_acc > 0.8
