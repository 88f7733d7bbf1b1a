"""The Atari snippet memory ceiling: paper-size snippet pairs are indices, never materialised frames.

5000 snippet pairs of 100-300 steps of (84, 84, 4) uint8 frames would be
~56 GB as arrays. Here a fresh process breeds GenIL's ranked
set from two Atari-sized demos, samples the pairs and runs real CNN
reward-training steps (the chunked two-pass path: a batch has more distinct
states than the CNN's per-pass cap), and reports its peak resident memory.
It is measured at 500 and at 5000 pairs: the ceiling must not grow with the
number of pairs, and must stay far below what materialising them would take.

The pass/fail version of this ceiling for reward learning alone (one CNN step
on a 14-trajectory pool under 2 GB) is ``tests/test_reward.py::
test_one_atari_training_step_stays_under_2gb`` (slow-marked); this benchmark
adds GenIL's own path (GA offspring as indices into the two demos' frames),
the growth from 500 to 5000 pairs, and a saved JSON record for
``--benchmark-compare``. The benchmark's timing is the 5000-pair process
(start-up, GA, sampling and the training steps). Run: ``python -m pytest benchmarks/test_bench_memory.py --benchmark-only``.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
DEMO_STEPS = 2000  # frames per demo: a ~2000-step Atari episode each
FRAME_BYTES = 84 * 84 * 4
CEILING_BYTES = 3 * 2**30  # generous for torch + a 1024-state CNN chunk on CPU; materialising would be ~56 GB
GROWTH_BYTES = 200 * 2**20  # 10x the pairs may add at most this much

CHILD = r'''
import json, resource, sys
import numpy as np, torch
from genil.core.genetic import GeneticConfig, breed, initial_ranked_set
from genil.core.snippets import SnippetConfig, sample_snippet_pairs
from genil.core.reward.config import RewardConfig
from genil.core.reward.training import train_reward
from genil.core.tasks import get_task

torch.set_num_threads(1)
n_pairs, demo_steps, steps = int(sys.argv[1]), int(sys.argv[2]), int(sys.argv[3])
rng = np.random.default_rng(0)
bad, good = (rng.integers(0, 256, size=(demo_steps, 84, 84, 4), dtype=np.uint8) for _ in range(2))
baseline = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
ranked, _ = breed(initial_ranked_set(bad, good, GeneticConfig()), GeneticConfig(), rng)
pairs = sample_snippet_pairs(ranked, SnippetConfig(n_pairs=n_pairs, min_length=100, max_length=300), rng)
materialised = int(2 * pairs.length.astype(np.int64).sum() * 84 * 84 * 4)
task = get_task("breakout")
config = RewardConfig(batch_pairs=4, heldout_fraction=0.0)
train_reward(ranked, pairs, "cnn", (84, 84, 4), task.frame_mask(), config, rng,
             callback=lambda progress: progress.step >= steps)
peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
print(json.dumps({"n_pairs": len(pairs), "peak_rss": peak, "rss_before_ga": baseline, "materialised": materialised,
                  "pool_bytes": int(ranked.pool.nbytes), "max_states": config.max_states("cnn")}))
'''


def _measure(n_pairs: int, steps: int = 2) -> dict:
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(filter(None, [str(ROOT), os.environ.get("PYTHONPATH")]))}
    done = subprocess.run([sys.executable, "-c", CHILD, str(n_pairs), str(DEMO_STEPS), str(steps)], cwd=ROOT, env=env,
                          capture_output=True, text=True, check=True)
    return json.loads(done.stdout.strip().splitlines()[-1])


def test_atari_snippet_memory_ceiling(benchmark):
    small = _measure(500)
    large = benchmark.pedantic(_measure, args=(5000,), rounds=1, iterations=1)
    gib = 2**30
    benchmark.extra_info.update({
        "demo_frames": 2 * DEMO_STEPS,
        "pool_gib": round(large["pool_bytes"] / gib, 3),
        "peak_rss_gib_500_pairs": round(small["peak_rss"] / gib, 3),
        "peak_rss_gib_5000_pairs": round(large["peak_rss"] / gib, 3),
        "materialised_gib_5000_pairs": round(large["materialised"] / gib, 1),
        "ceiling_gib": CEILING_BYTES / gib,
    })
    print(f"\nAtari snippets: pool {large['pool_bytes'] / gib:.2f} GiB; peak RSS {small['peak_rss'] / gib:.2f} GiB at "
          f"500 pairs, {large['peak_rss'] / gib:.2f} GiB at 5000 pairs (materialised: "
          f"{large['materialised'] / gib:.0f} GiB); ceiling {CEILING_BYTES / gib:.0f} GiB")
    assert large["n_pairs"] == 5000 and large["materialised"] > 20 * gib
    assert large["peak_rss"] < CEILING_BYTES
    assert large["peak_rss"] - small["peak_rss"] < GROWTH_BYTES, "memory grows with the number of pairs"
