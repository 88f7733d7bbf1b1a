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

The ratio of (a)'s epoch time to (b)'s time to that quality is printed and
stored in ``benchmark.extra_info``, in wall seconds and in process CPU seconds
(the latter is less disturbed by other jobs on a shared machine; the load
average is recorded too). (b) is also run in float32, the precision "auto"
picks on CPUs without AMX. Both use the caller's torch thread count, and
flush-to-zero is on for both (so the naive loop is not slowed by subnormal floats, which the fast
trainer avoids by itself; see ``genil.reward.GRAD_FLOOR``).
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

from genil.ranking import RankedSet, RankedTrajectory, SnippetConfig, sample_snippet_pairs
from genil.reward import RewardConfig, make_reward_net, train_reward

DIM = 17
LENGTH = 1000
N_TRAIN = 14
N_TEST = 40
NAIVE_LEARNING_RATE = 1e-4
TOLERANCE = 0.02
SEED = 0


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


@pytest.fixture(scope="module")
def world():
    torch.set_flush_denormal(True)
    yield World()
    torch.set_flush_denormal(False)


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


def test_time_to_equal_quality(benchmark, world):
    config = RewardConfig()  # the defaults are what users get
    load_before = os.getloadavg()[0]
    naive_net, naive_seconds, naive_cpu = naive_epoch(world, config, SEED)
    naive_quality = world.spearman(naive_net)
    target = naive_quality - TOLERANCE
    chase = dataclasses.replace(config, epochs=20)  # room to get there; it stops at the target
    result = benchmark.pedantic(lambda: fast_until(world, chase, target, SEED), rounds=1, iterations=1)
    # the same in float32, for CPUs without AMX (where "auto" means float32)
    fp32 = fast_until(world, dataclasses.replace(chase, precision="float32"), target, SEED)
    steps_per_epoch = int(np.ceil(result["report"].n_train_pairs / config.batch_pairs))
    info = {
        "naive_epoch_seconds": round(naive_seconds, 2),
        "naive_pairs_per_second": round(result["report"].n_train_pairs / naive_seconds, 1),
        "naive_heldout_spearman": round(naive_quality, 4),
        "precision": result["report"].precision,
        "fast_seconds_to_quality": round(result["seconds"], 3),
        "fast_steps_to_quality": result["step"],
        "fast_epochs_to_quality": round(result["step"] / steps_per_epoch, 2),
        "fast_heldout_spearman": round(result["spearman"], 4),
        "time_to_equal_quality_ratio": round(naive_seconds / result["seconds"], 1),
        "cpu_time_ratio": round(naive_cpu / result["cpu_seconds"], 1),
        "float32_seconds_to_quality": round(fp32["seconds"], 3),
        "float32_steps_to_quality": fp32["step"],
        "float32_time_to_equal_quality_ratio": round(naive_seconds / fp32["seconds"], 1),
        "float32_cpu_time_ratio": round(naive_cpu / fp32["cpu_seconds"], 1),
        "naive_epoch_cpu_seconds": round(naive_cpu, 2),
        "batch_pairs": config.batch_pairs,
        "learning_rate": config.learning_rate,
        "torch_threads": torch.get_num_threads(),
        "load_average_before_after": (round(load_before, 2), round(os.getloadavg()[0], 2)),
    }
    benchmark.extra_info.update(info)
    print("\nreward time-to-equal-quality:", info)
    print("fast trace (step, train s, spearman):", [(s, round(t, 2), round(q, 3)) for s, t, q, _ in result["trace"]])
    assert np.isfinite(result["seconds"]), f"fast trainer never reached {target:.3f}: {info}"
    # target >= 20x; the guard is looser because wall times on a shared CPU are noisy
    assert info["time_to_equal_quality_ratio"] >= 10, info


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
