"""Speed of the GA and of snippet sampling at the paper's sizes (HalfCheetah: 17-dim states, 1000 steps).

Run: ``python -m pytest benchmarks/test_bench_genetic.py --benchmark-only``.
"""

from __future__ import annotations

import numpy as np

from genil.core.genetic import GeneticConfig, breed, initial_ranked_set
from genil.core.snippets import SnippetConfig, sample_snippet_pairs


def _halfcheetah_demos():
    rng = np.random.default_rng(0)
    bad, good = (rng.normal(size=(1000, 17)).astype(np.float32) for _ in range(2))
    return initial_ranked_set(bad, good, GeneticConfig())


def test_breed_12_offspring_from_two_1000_step_demos(benchmark):
    demos, config = _halfcheetah_demos(), GeneticConfig()
    seeds = iter(range(10**6))
    ranked, _ = benchmark(lambda: breed(demos, config, np.random.default_rng(next(seeds))))
    assert len(ranked.trajectories) == 2 + config.n_offspring


def test_sample_5000_snippet_pairs(benchmark):
    ranked, _ = breed(_halfcheetah_demos(), GeneticConfig(), np.random.default_rng(0))
    config = SnippetConfig(n_pairs=5000, min_length=100, max_length=300)
    pairs = benchmark(lambda: sample_snippet_pairs(ranked, config, np.random.default_rng(1)))
    assert len(pairs) == 5000
