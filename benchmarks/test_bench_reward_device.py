"""Reward learning on each device: the same training on the CPU and, where torch sees one, the GPU.

Run: ``python -m pytest benchmarks/test_bench_reward_device.py --benchmark-only -s`` (the CUDA case
is skipped without a GPU; ``benchmarks/gpu_check.sh`` runs it on a GPU machine).

Data: the synthetic HalfCheetah-shaped world of ``test_bench_reward.py`` (14 ranked 1000-step
trajectories, 5000 snippet pairs of 100-300 steps, 40 held-out trajectories). Training: the
default :class:`RewardConfig` (float32; 3 epochs of 256-pair minibatches, one member) from the
same rng on every device. Reported in ``extra_info``: optimisation seconds per epoch (held-out
evaluation not counted), total seconds, the held-out Spearman of the trained model and the
precision used. The model comes back on the CPU on every device, so the Spearman is computed
the same way; float32 kernels differ between devices, so it agrees to a few hundredths, not
bit for bit.
"""

from __future__ import annotations

import time

import numpy as np
import pytest
import torch
from test_bench_reward import SEED, World  # the reward benchmark's data

from genil.core.reward.config import RewardConfig
from genil.core.reward.training import train_reward

SPEARMAN_GAP = 0.05
"""Largest held-out Spearman gap between the devices still read as the same training."""


@pytest.fixture(scope="module")
def world() -> World:
    return World(SEED)


def fit(world: World, device: str):
    """(model, report, seconds) of the default reward training on ``device``, from the benchmark's seed."""
    torch.set_num_threads(1)
    started = time.perf_counter()
    model, report = train_reward(world.ranked, world.pairs, "mlp", (17,), None, RewardConfig(),
                                 np.random.default_rng(SEED), device=device)
    return model, report, time.perf_counter() - started


@pytest.fixture(scope="module")
def cpu_spearman(world) -> float:
    """The CPU's held-out Spearman, which the GPU run is compared with (trained here, whatever ran before)."""
    return world.spearman(fit(world, "cpu")[0])


@pytest.mark.parametrize("device", ["cpu", "cuda"])
def test_reward_learning_per_device(benchmark, world, device, request):
    if device == "cuda" and not torch.cuda.is_available():
        pytest.skip("torch sees no CUDA GPU")
    model, report, seconds = benchmark.pedantic(fit, args=(world, device), rounds=1, iterations=1)
    spearman = world.spearman(model)
    epochs = [r.seconds for r in report.records]
    benchmark.extra_info.update({"device": device, "precision": report.precision, "epoch_seconds": epochs,
                                 "seconds": round(seconds, 2), "heldout_spearman": round(spearman, 4),
                                 "gpu": torch.cuda.get_device_name() if device == "cuda" else None})
    print(f"\nreward learning on {device}: {np.mean(epochs):.2f} s per epoch, {seconds:.1f} s in all, "
          f"held-out Spearman {spearman:.3f} ({report.precision})")
    assert all(p.device.type == "cpu" for p in model.parameters()), "the trained model comes back on the CPU"
    if device == "cuda":
        reference = request.getfixturevalue("cpu_spearman")
        assert abs(spearman - reference) < SPEARMAN_GAP, (spearman, reference)
