"""Reward nets, the batched T-REX loss and its trainer (genil/core/reward/)."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from genil.core.ranking import RankedSet, RankedTrajectory
from genil.core.reward.config import RewardConfig
from genil.core.reward.engine import (
    accumulate_pair_gradients,
    pair_accuracy,
    snippet_returns,
    trex_loss,
    unique_with_inverse,
)
from genil.core.reward.model import RewardModel
from genil.core.reward.nets import CnnReward, MlpReward, make_reward_net
from genil.core.reward.training import train_reward
from genil.core.snippets import SnippetConfig, SnippetPairs, sample_snippet_pairs
from genil.infra.errors import ConfigError, DataError

REPO = Path(__file__).resolve().parents[1]
DIM = 6


# --------------------------------------------------------------------------- fixtures


def two_cluster_set(seed: int = 0, n_traj: int = 8, length: int = 200):
    """States from two Gaussian clusters at +/- mu; a step's rank is 1 in cluster A.

    The true reward is linear, ``mu . s`` (up to noise). Trajectory k draws a
    fraction k / (n - 1) of its states from cluster A, in random order.
    """
    rng = np.random.default_rng(seed)
    mu = rng.normal(size=DIM)
    mu *= 1.5 / np.linalg.norm(mu)
    observations, ranks = [], []
    for k in range(n_traj):
        in_a = rng.random(length) < k / (n_traj - 1)
        states = np.where(in_a[:, None], mu, -mu) + rng.normal(size=(length, DIM))
        observations.append(states.astype(np.float32))
        ranks.append(in_a.astype(np.float64))
    pool = np.concatenate(observations)
    offsets = np.cumsum([0] + [len(o) for o in observations])
    trajectories = tuple(
        RankedTrajectory(np.arange(offsets[k], offsets[k + 1]), ranks[k], "synthetic") for k in range(n_traj)
    )
    return RankedSet(pool, trajectories), mu


@pytest.fixture(scope="module")
def clusters():
    ranked, mu = two_cluster_set()
    pairs = sample_snippet_pairs(
        ranked, SnippetConfig(n_pairs=600, min_length=10, max_length=40), np.random.default_rng(1)
    )
    return ranked, pairs, mu


def small_mlp_config(**changes) -> RewardConfig:
    base = dict(hidden_size=64, epochs=3, batch_pairs=32, learning_rate=3e-3)
    base.update(changes)
    return RewardConfig(**base)


def frame_set(seed: int = 0, n_traj: int = 3, length: int = 30, shape=(84, 84, 4)):
    rng = np.random.default_rng(seed)
    observations = [rng.integers(0, 256, size=(length, *shape), dtype=np.uint8) for _ in range(n_traj)]
    return RankedSet.from_observations(observations, ranks=list(range(n_traj)))


def atari_mask(top: int = 10, bottom: int = 6) -> np.ndarray:
    mask = np.ones((84, 84), dtype=np.float32)
    mask[:top] = 0
    mask[84 - bottom :] = 0
    return mask


def naive_mean_loss(net, ranked, pairs, which) -> torch.Tensor:
    """The reference: each pair's snippets gathered directly from their trajectories."""
    losses = []
    for i in which:
        snippet_returns_ = []
        for side in (0, 1):
            trajectory = ranked.trajectories[int(pairs.trajectory[i, side])]
            start, length = int(pairs.start[i, side]), int(pairs.length[i])
            states = ranked.gather(trajectory.indices[start : start + length])
            snippet_returns_.append(net(torch.from_numpy(states)).sum())
        logits = torch.stack(snippet_returns_).unsqueeze(0)
        losses.append(F.cross_entropy(logits, torch.tensor([int(pairs.label[i])])))
    return torch.stack(losses).mean()


def grads(net) -> torch.Tensor:
    return torch.cat([p.grad.reshape(-1) for p in net.parameters()])


# --------------------------------------------------------------------------- ensemble


def test_ensemble_forward_is_the_mean_of_members_not_the_last():
    config = RewardConfig(hidden_size=16, ensemble_size=3)
    members = [make_reward_net("mlp", (DIM,), None, config, seed) for seed in (1, 2, 3)]
    model = RewardModel("mlp", (DIM,), None, config, members)
    obs = torch.randn(50, DIM)
    with torch.no_grad():
        each = torch.stack([m(obs) for m in members])
        out = model(obs)
    assert out.shape == (50,)
    torch.testing.assert_close(out, each.mean(dim=0))
    assert not torch.allclose(out, each[-1])
    np.testing.assert_allclose(model.per_step_rewards(obs.numpy()), each.mean(dim=0).numpy(), rtol=1e-6, atol=1e-6)


def test_predict_returns_sums_per_step_rewards_in_chunks():
    config = RewardConfig(hidden_size=16, ensemble_size=2)
    model = RewardModel("mlp", (DIM,), None, config)
    rng = np.random.default_rng(0)
    arrays = [rng.normal(size=(n, DIM)).astype(np.float32) for n in (5, 33, 1)]
    returns = model.predict_returns(arrays, chunk_size=7)
    expected = [model.per_step_rewards(a).astype(np.float64).sum() for a in arrays]
    np.testing.assert_allclose(returns, expected, rtol=1e-5)
    with pytest.raises(DataError, match="expects"):
        model.predict_returns([rng.normal(size=(4, DIM + 1))])
    with pytest.raises(DataError, match="NaN"):
        model.per_step_rewards(np.full((3, DIM), np.nan))


def test_net_init_is_seeded_locally_and_leaves_the_global_rng_alone():
    before = torch.random.get_rng_state()
    a = make_reward_net("mlp", (DIM,), None, RewardConfig(hidden_size=8), seed=5)
    b = make_reward_net("mlp", (DIM,), None, RewardConfig(hidden_size=8), seed=5)
    c = make_reward_net("mlp", (DIM,), None, RewardConfig(hidden_size=8), seed=6)
    assert torch.equal(torch.random.get_rng_state(), before)
    assert all(torch.equal(x, y) for x, y in zip(a.state_dict().values(), b.state_dict().values(), strict=True))
    assert not all(torch.equal(x, y) for x, y in zip(a.state_dict().values(), c.state_dict().values(), strict=True))


def test_mlp_architecture_is_three_hidden_layers_of_256():
    net = make_reward_net("mlp", (17,), None, RewardConfig(), seed=0)
    linears = [m for m in net.modules() if isinstance(m, torch.nn.Linear)]
    assert [(m.in_features, m.out_features) for m in linears] == [(17, 256), (256, 256), (256, 256), (256, 1)]
    assert sum(isinstance(m, torch.nn.ReLU) for m in net.modules()) == 3
    assert linears[-1].bias is None  # a constant reward offset is not identifiable from pairs
    with torch.no_grad():  # small output init: a 300-step snippet's initial return is O(0.1), not O(10)
        assert float(net(torch.randn(300, 17)).sum().abs()) < 1.0


def test_cnn_architecture_matches_trex_atari_net():
    net = make_reward_net("cnn", (84, 84, 4), atari_mask(), RewardConfig(), seed=0)
    convs = [m for m in net.modules() if isinstance(m, torch.nn.Conv2d)]
    assert [(c.in_channels, c.out_channels, c.kernel_size, c.stride) for c in convs] == [
        (4, 16, (7, 7), (3, 3)),
        (16, 16, (5, 5), (2, 2)),
        (16, 16, (3, 3), (1, 1)),
        (16, 16, (3, 3), (1, 1)),
    ]
    assert (net.fc.in_features, net.fc.out_features, net.out.out_features) == (16 * 7 * 7, 64, 1)
    assert net.out.bias is None
    out = net(torch.zeros(3, 84, 84, 4, dtype=torch.uint8))
    assert out.shape == (3,)


# --------------------------------------------------------------------------- batched loss


def test_unique_with_inverse_equals_np_unique():
    rng = np.random.default_rng(0)
    for n_pool, size in ((50, 400), (10_000_000, 30)):
        indices = rng.integers(0, n_pool, size=size)
        unique, inverse = unique_with_inverse(indices, n_pool)
        ref_unique, ref_inverse = np.unique(indices, return_inverse=True)
        np.testing.assert_array_equal(unique, ref_unique)
        np.testing.assert_array_equal(inverse, ref_inverse.reshape(-1))


def test_batched_loss_and_gradient_equal_naive_per_pair_mlp(clusters):
    ranked, pairs, _ = clusters
    net = make_reward_net("mlp", (DIM,), None, RewardConfig(hidden_size=32), seed=0)
    which = np.arange(40)
    labels = torch.from_numpy(pairs.label[which])

    naive = naive_mean_loss(net, ranked, pairs, which)
    naive.backward()
    naive_grad = grads(net)

    net.zero_grad()
    fast = trex_loss(snippet_returns(net, ranked, pairs, which), labels)
    fast.backward()
    assert abs(float(fast.detach()) - float(naive.detach())) < 1e-5
    torch.testing.assert_close(grads(net), naive_grad, rtol=1e-4, atol=1e-5 * float(naive_grad.abs().max()))

    for max_states in (10_000, 37):  # one pass, and exact two-pass chunking
        net.zero_grad()
        stats = accumulate_pair_gradients(net, ranked, pairs, which, max_states)
        assert abs(stats.loss - float(naive.detach())) < 1e-5
        torch.testing.assert_close(grads(net), naive_grad, rtol=1e-4, atol=1e-5 * float(naive_grad.abs().max()))


def test_batched_loss_and_gradient_equal_naive_per_pair_tiny_cnn():
    ranked = frame_set(n_traj=3, length=30)
    pairs = sample_snippet_pairs(ranked, SnippetConfig(n_pairs=10, min_length=4, max_length=9), np.random.default_rng(0))
    mask = atari_mask()
    net = make_reward_net("cnn", (84, 84, 4), mask, RewardConfig(), seed=0)
    which = np.arange(len(pairs))
    naive = naive_mean_loss(net, ranked, pairs, which)
    naive.backward()
    naive_grad = grads(net)
    for max_states in (10_000, 16):
        net.zero_grad()
        stats = accumulate_pair_gradients(net, ranked, pairs, which, max_states)
        assert abs(stats.loss - float(naive.detach())) < 1e-5
        torch.testing.assert_close(grads(net), naive_grad, rtol=1e-3, atol=1e-4 * float(naive_grad.abs().max()))


@pytest.mark.parametrize("kind", ["mlp", "cnn"])
def test_bfloat16_step_is_close_to_float32(clusters, kind):
    if kind == "mlp":
        ranked, pairs, _ = clusters
        shape, mask, which = (DIM,), None, np.arange(64)
    else:
        ranked = frame_set(n_traj=3, length=30)
        pairs = sample_snippet_pairs(
            ranked, SnippetConfig(n_pairs=10, min_length=4, max_length=9), np.random.default_rng(0)
        )
        shape, mask, which = (84, 84, 4), atari_mask(), np.arange(6)
    net = make_reward_net(kind, shape, mask, RewardConfig(hidden_size=64), seed=0)
    exact = accumulate_pair_gradients(net, ranked, pairs, which, 10_000, "float32")
    g32 = grads(net)
    net.zero_grad()
    mixed = accumulate_pair_gradients(net, ranked, pairs, which, 10_000, "bfloat16")
    g16 = grads(net)
    assert abs(mixed.loss - exact.loss) < 0.02 * max(1.0, exact.loss)
    assert float(F.cosine_similarity(g16, g32, dim=0)) > (0.99 if kind == "mlp" else 0.97)
    assert all(p.dtype == torch.float32 for p in net.parameters())


@pytest.mark.parametrize("amx,expected", [(True, "bfloat16"), (False, "float32")])
def test_auto_precision_is_resolved_and_reported(clusters, monkeypatch, amx, expected):
    """``auto`` means bfloat16 on a CPU with AMX tiles and float32 elsewhere; the report says which ran."""
    import genil.core.reward.config as reward_config

    ranked, pairs, _ = clusters
    assert RewardConfig().precision == "float32"  # the default: the same numbers on every CPU
    monkeypatch.setattr(reward_config, "cpu_has_amx", lambda: amx)
    auto = small_mlp_config(epochs=1, precision="auto")
    assert auto.resolved_precision() == expected
    assert small_mlp_config(epochs=1, precision="float32").resolved_precision() == "float32"
    _, report = train_reward(ranked, pairs, "mlp", (DIM,), None, auto, np.random.default_rng(0))
    assert report.precision == expected
    _, report = train_reward(ranked, pairs, "mlp", (DIM,), None, small_mlp_config(epochs=1), np.random.default_rng(0))
    assert report.precision == "float32"


class CountingNet(torch.nn.Module):
    def __init__(self, inner):
        super().__init__()
        self.inner = inner
        self.rows = 0

    def forward(self, obs):
        self.rows += len(obs)
        return self.inner(obs)


def test_each_distinct_state_is_forwarded_once_per_pass(clusters):
    ranked, pairs, _ = clusters
    which = np.arange(64)
    pool_indices, _ = pairs.flat_indices(ranked, which)
    n_distinct = len(np.unique(pool_indices))
    assert n_distinct < len(pool_indices)  # snippets overlap: dedup has something to do
    net = CountingNet(make_reward_net("mlp", (DIM,), None, RewardConfig(hidden_size=8), seed=0))
    stats = accumulate_pair_gradients(net, ranked, pairs, which, max_states=100_000)
    assert net.rows == n_distinct == stats.states_forwarded
    assert stats.snippet_states == len(pool_indices)
    net.rows = 0
    accumulate_pair_gradients(net, ranked, pairs, which, max_states=50)
    assert net.rows == 2 * n_distinct  # no-grad pass + grad pass, chunked


# --------------------------------------------------------------------------- training


def test_training_learns_a_linear_reward(clusters):
    ranked, pairs, mu = clusters
    messages = []
    model, report = train_reward(
        ranked, pairs, "mlp", (DIM,), None, small_mlp_config(), np.random.default_rng(0), log=messages.append
    )
    assert report.n_heldout_pairs == 60 and report.n_train_pairs == 540
    assert len(report.records) == 3 and len(messages) == 3
    first, last = report.records[0], report.records[-1]
    assert last.heldout_acc > 0.9
    assert last.train_acc > 0.9
    assert last.loss < first.loss
    assert all(r.seconds > 0 for r in report.records)
    assert all(r.states_forwarded < r.snippet_states for r in report.records)
    fresh = np.random.default_rng(9).normal(size=(2000, DIM)).astype(np.float32) * 2
    learned = model.per_step_rewards(fresh)
    assert np.corrcoef(learned, fresh @ mu)[0, 1] > 0.8


def test_same_seed_same_weights_different_seed_different(clusters):
    ranked, pairs, _ = clusters
    config = small_mlp_config(epochs=1, ensemble_size=2)
    fits = [train_reward(ranked, pairs, "mlp", (DIM,), None, config, np.random.default_rng(s))[0] for s in (3, 3, 4)]
    probe = ranked.pool[:100]
    a, b, c = (m.state_dict() for m in fits)
    assert all(torch.equal(a[k], b[k]) for k in a)
    np.testing.assert_array_equal(fits[0].per_step_rewards(probe), fits[1].per_step_rewards(probe))
    assert not all(torch.equal(a[k], c[k]) for k in a)
    # members differ from each other (own init seed and shuffling)
    assert not torch.equal(a["members.0.net.0.weight"], a["members.1.net.0.weight"])


def test_chunked_training_matches_one_pass(clusters):
    ranked, pairs, _ = clusters
    probe = ranked.pool[:200]
    outs = []
    for cap in (None, 100):
        config = small_mlp_config(epochs=1, max_states_per_batch=cap)
        model, _ = train_reward(ranked, pairs, "mlp", (DIM,), None, config, np.random.default_rng(2))
        outs.append(model.per_step_rewards(probe))
    # the gradients agree to float round-off (tested above); 17 Adam steps amplify that a little
    np.testing.assert_allclose(outs[0], outs[1], rtol=0, atol=2e-2 * float(np.abs(outs[0]).max()))
    assert np.corrcoef(outs[0], outs[1])[0, 1] > 0.999


def test_callback_can_stop_training_early(clusters):
    ranked, pairs, _ = clusters
    seen, clock = [], {0: [], 1: []}

    def callback(progress):
        seen.append((progress.member, progress.step, progress.pairs_seen))
        clock[progress.member].append(progress.train_seconds)
        return progress.step == 2

    config = small_mlp_config(ensemble_size=2, epochs=2)
    model, report = train_reward(
        ranked, pairs, "mlp", (DIM,), None, config, np.random.default_rng(0), callback=callback
    )
    assert seen == [(0, 1, 32), (0, 2, 64), (1, 1, 32), (1, 2, 64)]
    assert [r.steps for r in report.records] == [2, 2]
    assert len(model.members) == 2
    assert all(0 < times[0] <= times[1] for times in clock.values()), "each member's optimisation time so far"
    # The ensemble's held-out accuracy is that of the whole model on the held-out split (the rng's first draw).
    _, heldout = pairs.split(config.heldout_fraction, np.random.default_rng(0))
    assert report.n_heldout_pairs == len(heldout) > 0
    assert report.ensemble_heldout_acc == pytest.approx(pair_accuracy(model, ranked, heldout, 10**6))


def test_training_rejects_mismatched_shapes(clusters):
    ranked, pairs, _ = clusters
    with pytest.raises(DataError, match="expects"):
        train_reward(ranked, pairs, "mlp", (DIM + 1,), None, small_mlp_config(), np.random.default_rng(0))
    with pytest.raises(ConfigError, match="reward.mask"):
        train_reward(ranked, pairs, "mlp", (DIM,), atari_mask(), small_mlp_config(), np.random.default_rng(0))
    with pytest.raises(ConfigError, match="reward.kind"):
        train_reward(ranked, pairs, "rnn", (DIM,), None, small_mlp_config(), np.random.default_rng(0))
    empty = SnippetPairs(np.zeros((0, 2)), np.zeros((0, 2)), np.zeros(0), np.zeros(0))
    with pytest.raises(DataError, match="no snippet pairs"):
        train_reward(ranked, empty, "mlp", (DIM,), None, small_mlp_config(), np.random.default_rng(0))
    fewer = RankedSet(ranked.pool, ranked.trajectories[:3])
    with pytest.raises(DataError, match="the ranked set has 3"):
        train_reward(fewer, pairs, "mlp", (DIM,), None, small_mlp_config(), np.random.default_rng(0))


def test_heldout_fraction_zero_trains_on_everything(clusters):
    ranked, pairs, _ = clusters
    _, report = train_reward(
        ranked, pairs, "mlp", (DIM,), None, small_mlp_config(epochs=1, heldout_fraction=0.0), np.random.default_rng(0)
    )
    assert report.n_train_pairs == len(pairs) and report.n_heldout_pairs == 0
    assert np.isnan(report.records[0].heldout_acc)


def test_pair_accuracy_of_a_perfect_reward(clusters):
    ranked, pairs, _ = clusters

    class RankOracle(torch.nn.Module):  # reward = the step's rank, looked up by state
        def __init__(self):
            super().__init__()
            ranks = np.concatenate([t.ranks for t in ranked.trajectories])
            self.table = {ranked.pool[i].tobytes(): float(r) for i, r in enumerate(ranks)}

        def forward(self, obs):
            return torch.tensor([self.table[row.numpy().tobytes()] for row in obs])

    assert pair_accuracy(RankOracle(), ranked, pairs, max_states=128) == 1.0


# --------------------------------------------------------------------------- CNN mask


def test_cnn_output_ignores_masked_rows_only():
    mask = atari_mask(top=10, bottom=6)
    net = make_reward_net("cnn", (84, 84, 4), mask, RewardConfig(), seed=0)
    rng = np.random.default_rng(0)
    frames = rng.integers(0, 256, size=(4, 84, 84, 4), dtype=np.uint8)
    changed = frames.copy()
    changed[:, :10] = rng.integers(0, 256, size=changed[:, :10].shape, dtype=np.uint8)
    changed[:, 78:] = 255 - changed[:, 78:]
    with torch.no_grad():
        base = net(torch.from_numpy(frames))
        torch.testing.assert_close(net(torch.from_numpy(changed)), base, rtol=0, atol=0)
        visible = frames.copy()
        visible[:, 40:50, 40:50] = 255 - visible[:, 40:50, 40:50]
        assert not torch.allclose(net(torch.from_numpy(visible)), base)
    assert isinstance(net, CnnReward)
    torch.testing.assert_close(net.mask, torch.from_numpy(mask))


def test_cnn_scales_pixels_by_255():
    net = make_reward_net("cnn", (84, 84, 4), np.ones((84, 84), np.float32), RewardConfig(), seed=0)
    frames = np.random.default_rng(0).integers(0, 256, size=(2, 84, 84, 4), dtype=np.uint8)
    with torch.no_grad():
        torch.testing.assert_close(net(torch.from_numpy(frames)), net(torch.from_numpy(frames.astype(np.float32))))


# --------------------------------------------------------------------------- save / load


@pytest.mark.parametrize("kind", ["mlp", "cnn"])
def test_save_load_round_trip(tmp_path, kind):
    if kind == "mlp":
        shape, mask, config = (DIM,), None, RewardConfig(hidden_size=16, ensemble_size=2)
        obs = np.random.default_rng(0).normal(size=(20, DIM)).astype(np.float32)
    else:
        shape, mask, config = (84, 84, 4), atari_mask(), RewardConfig(ensemble_size=2, max_states_per_batch=8)
        obs = np.random.default_rng(0).integers(0, 256, size=(20, 84, 84, 4), dtype=np.uint8)
    members = [make_reward_net(kind, shape, mask, config, seed) for seed in (11, 12)]
    model = RewardModel(kind, shape, mask, config, members)
    path = model.save(tmp_path / "sub" / "reward.pt")
    assert sorted(p.name for p in path.parent.iterdir()) == ["reward.pt"]  # no temporary left behind
    loaded = RewardModel.load(path)
    assert loaded.kind == kind and loaded.obs_shape == shape and loaded.config == config
    np.testing.assert_array_equal(loaded.per_step_rewards(obs), model.per_step_rewards(obs))
    np.testing.assert_array_equal(loaded.predict_returns([obs, obs[:3]]), model.predict_returns([obs, obs[:3]]))
    if mask is not None:
        np.testing.assert_array_equal(loaded.mask, mask)


def test_load_rejects_truncated_corrupt_and_missing_files(tmp_path):
    model = RewardModel("mlp", (DIM,), None, RewardConfig(hidden_size=16))
    path = model.save(tmp_path / "reward.pt")
    data = path.read_bytes()
    truncated = tmp_path / "truncated.pt"
    truncated.write_bytes(data[: len(data) // 2])
    with pytest.raises(DataError, match="corrupt or truncated"):
        RewardModel.load(truncated)
    garbage = tmp_path / "garbage.pt"
    garbage.write_bytes(b"not a torch file at all")
    with pytest.raises(DataError, match="corrupt or truncated"):
        RewardModel.load(garbage)
    other = tmp_path / "other.pt"
    torch.save({"weights": torch.zeros(3)}, other)
    with pytest.raises(DataError, match="not a genil reward model"):
        RewardModel.load(other)
    with pytest.raises(DataError, match="does not exist"):
        RewardModel.load(tmp_path / "missing.pt")


def test_save_replaces_atomically(tmp_path):
    path = tmp_path / "reward.pt"
    first = RewardModel("mlp", (DIM,), None, RewardConfig(hidden_size=16))
    first.save(path)
    second = RewardModel(
        "mlp",
        (DIM,),
        None,
        RewardConfig(hidden_size=16),
        [make_reward_net("mlp", (DIM,), None, RewardConfig(hidden_size=16), 99)],
    )
    second.save(path)
    probe = np.ones((2, DIM), np.float32)
    np.testing.assert_array_equal(RewardModel.load(path).per_step_rewards(probe), second.per_step_rewards(probe))


# --------------------------------------------------------------------------- config


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("hidden_size", 0),
        ("n_hidden_layers", -1),
        ("learning_rate", 0.0),
        ("learning_rate", float("nan")),
        ("weight_decay", -1e-3),
        ("epochs", 0),
        ("epochs", 1.5),
        ("batch_pairs", 0),
        ("ensemble_size", 0),
        ("ensemble_size", True),
        ("heldout_fraction", 1.0),
        ("heldout_fraction", -0.1),
        ("max_states_per_batch", 0),
        ("precision", "float16"),
    ],
)
def test_invalid_config_names_the_field(field, value):
    with pytest.raises(ConfigError, match=rf"reward\.{field}"):
        RewardConfig(**{field: value})


def test_config_round_trips_and_rejects_unknown_keys():
    config = RewardConfig(epochs=4, max_states_per_batch=512)
    assert RewardConfig.from_dict(config.to_dict()) == config
    with pytest.raises(ConfigError, match=r"reward\.hiden_size"):
        RewardConfig.from_dict({"hiden_size": 3})
    assert RewardConfig().max_states("cnn") < RewardConfig().max_states("mlp")
    assert RewardConfig(max_states_per_batch=7).max_states("cnn") == 7


def test_net_arguments_are_checked():
    with pytest.raises(ConfigError, match="reward.obs_shape"):
        make_reward_net("mlp", (84, 84, 4), None, RewardConfig(), 0)
    with pytest.raises(ConfigError, match="reward.mask"):
        make_reward_net("cnn", (84, 84, 4), None, RewardConfig(), 0)
    with pytest.raises(ConfigError, match="reward.mask"):
        make_reward_net("cnn", (84, 84, 4), np.ones((80, 84)), RewardConfig(), 0)
    with pytest.raises(ConfigError, match="reward.mask"):
        make_reward_net("cnn", (84, 84, 4), np.full((84, 84), 0.5), RewardConfig(), 0)
    assert isinstance(make_reward_net("mlp", (3,), None, RewardConfig(hidden_size=4), 0), MlpReward)


# --------------------------------------------------------------------------- memory

MEMORY_SCRIPT = textwrap.dedent(
    """
    import resource, sys
    import numpy as np, torch
    torch.set_num_threads(2)
    from genil.core.ranking import RankedSet
    from genil.core.snippets import SnippetConfig, sample_snippet_pairs
    from genil.core.reward.config import RewardConfig
    from genil.core.reward.training import train_reward

    rng = np.random.default_rng(0)
    frames = [rng.integers(0, 256, size=(1000, 84, 84, 4), dtype=np.uint8) for _ in range(14)]
    ranked = RankedSet.from_observations(frames, ranks=list(range(14)))
    del frames
    pairs = sample_snippet_pairs(ranked, SnippetConfig(n_pairs=5000, min_length=100, max_length=300), rng)
    mask = np.ones((84, 84), np.float32); mask[:8] = 0
    config = RewardConfig(heldout_fraction=0.02)
    steps = []
    model, report = train_reward(ranked, pairs, "cnn", (84, 84, 4), mask, config, rng,
                                 callback=lambda p: steps.append(p.step) or True)
    assert steps == [1], steps
    record = report.records[0]
    peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(f"PEAK_MB {peak_mb:.0f} POOL_MB {ranked.pool.nbytes / 2**20:.0f} "
          f"FORWARDED {record.states_forwarded} SNIPPET_STATES {record.snippet_states} SECONDS {record.seconds:.1f}")
    """
)


@pytest.mark.slow
def test_one_atari_training_step_stays_under_2gb(tmp_path):
    script = tmp_path / "memory.py"
    script.write_text(MEMORY_SCRIPT)
    env = dict(os.environ, PYTHONPATH=str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    done = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, env=env, cwd=REPO, timeout=600)
    assert done.returncode == 0, done.stderr[-3000:]
    line = next(row for row in done.stdout.splitlines() if row.startswith("PEAK_MB"))
    values = dict(zip(line.split()[::2], map(float, line.split()[1::2]), strict=True))
    print(line)
    assert values["PEAK_MB"] < 2048, line
    # each distinct frame of the batch went through the net once (twice with chunking), never per snippet
    assert values["FORWARDED"] <= 14_000 < values["SNIPPET_STATES"]


def test_non_finite_states_and_divergence_are_reported(clusters):
    ranked, pairs, _ = clusters
    poisoned = ranked.pool.copy()
    poisoned[17, 2] = np.nan
    with pytest.raises(DataError, match="state 17 is NaN"):
        train_reward(
            RankedSet(poisoned, ranked.trajectories),
            pairs,
            "mlp",
            (DIM,),
            None,
            small_mlp_config(),
            np.random.default_rng(0),
        )
    with pytest.raises(ConfigError, match="reward.learning_rate"):
        train_reward(
            ranked,
            pairs,
            "mlp",
            (DIM,),
            None,
            small_mlp_config(learning_rate=1e35, precision="float32"),
            np.random.default_rng(0),
        )


class Shifted(torch.nn.Module):
    """``inner``'s per-state reward plus a constant ``offset``: the level the pair loss cannot see."""

    def __init__(self, inner: torch.nn.Module, offset: float):
        super().__init__()
        self.inner, self.offset = inner, offset

    def forward(self, obs):
        return self.inner(obs) + self.offset


@pytest.mark.parametrize("offset", [-37.5, -1.0, 0.25, 12.0])
def test_a_constant_added_to_every_reward_leaves_the_equal_length_pair_loss_and_its_gradient_unchanged(clusters, offset):
    """Both snippets of a pair have one length L (``sample_snippet_pairs``), so each predicted return moves by L * c
    and their difference, all the Bradley-Terry loss reads, does not: the preferences never fix the per-step level.

    On a task that terminates (Hopper falls) PPO reads that level as an alive bonus of arbitrary sign and size.
    """
    ranked, pairs, _ = clusters
    assert np.all(pairs.length > 0)
    which = np.arange(len(pairs.label))
    torch.manual_seed(0)
    net = MlpReward(DIM, hidden=16, layers=2)
    results = []
    for model in (net, Shifted(net, offset)):
        net.zero_grad()
        stats = accumulate_pair_gradients(model, ranked, pairs, which, 10_000)
        results.append((stats.loss, stats.correct, torch.cat([p.grad.reshape(-1).clone() for p in net.parameters()])))
    (loss, correct, grad), (shifted_loss, shifted_correct, shifted_grad) = results
    assert shifted_loss == pytest.approx(loss, rel=1e-4, abs=1e-6) and shifted_correct == correct
    torch.testing.assert_close(shifted_grad, grad, rtol=1e-3, atol=1e-5)
    returns, shifted = snippet_returns(net, ranked, pairs), snippet_returns(Shifted(net, offset), ranked, pairs)
    torch.testing.assert_close(shifted - returns, torch.from_numpy(offset * np.stack([pairs.length] * 2, 1)).float(),
                               rtol=1e-4, atol=1e-3)


def falling_set(seed: int = 0, bad_length: int = 25, good_length: int = 200) -> RankedSet:
    """Bad and good demos whose states come from ONE distribution; only the bad one ends early, in a fall.

    Nothing in a state tells the demos apart: all a reward can learn from their ranking is that staying up beats
    falling, i.e. its per-step level relative to the absorbing state.
    """
    rng = np.random.default_rng(seed)
    states = [rng.normal(size=(n, DIM)).astype(np.float32) for n in (bad_length, good_length)]
    return RankedSet.from_observations(states, [0.0, 1.0], terminated=[True, False])


def test_absorbing_pairs_feel_a_constant_offset_in_proportion_to_their_real_steps():
    """With ``termination = "absorbing"`` a snippet's absorbing steps add 0, so a constant c added to the reward
    of every real state moves a snippet's return by c * (its real steps) and a pair whose snippets differ in
    real steps no longer has an offset-free loss: the preferences fix the level."""
    ranked = falling_set()
    pairs = sample_snippet_pairs(ranked, SnippetConfig(n_pairs=400, min_length=10, max_length=30,
                                                       termination="absorbing"), np.random.default_rng(0))
    real = pairs.real_steps(ranked, np.arange(len(pairs)))
    assert pairs.absorbing and (real[:, 0] != real[:, 1]).any() and (real.max(axis=1) > 0).all()
    torch.manual_seed(0)
    net = MlpReward(DIM, hidden=16, layers=2)
    returns, shifted = snippet_returns(net, ranked, pairs), snippet_returns(Shifted(net, 3.0), ranked, pairs)
    torch.testing.assert_close(shifted - returns, torch.from_numpy(3.0 * real).float(), rtol=1e-4, atol=1e-3)
    which = np.arange(len(pairs))
    losses = [float(accumulate_pair_gradients(model, ranked, pairs, which, 10_000).loss)
              for model in (net, Shifted(net, 3.0))]
    assert abs(losses[1] - losses[0]) > 1e-2


def test_the_bad_demos_early_end_ranks_below_staying_up_with_an_absorbing_state():
    """Trained on :func:`falling_set` with an absorbing state, the reward learns a positive per-step level on
    states it never saw (staying up pays), and the bad demo's early end scores below a window of the good demo of
    the same length. (Cut at the trajectory's end, the pairs never see the fall: the level is free, as
    ``test_a_constant_added_to_every_reward_leaves_the_equal_length_pair_loss_and_its_gradient_unchanged`` shows.)"""
    ranked = falling_set()
    config = SnippetConfig(n_pairs=600, min_length=10, max_length=30, termination="absorbing")
    pairs = sample_snippet_pairs(ranked, config, np.random.default_rng(0))
    model, report = train_reward(ranked, pairs, "mlp", (DIM,), None, small_mlp_config(epochs=5),
                                 np.random.default_rng(0))
    assert report.records[-1].heldout_acc > 0.8
    fresh = np.random.default_rng(7).normal(size=(4000, DIM)).astype(np.float32)
    assert float(np.mean(model.per_step_rewards(fresh))) > 0.1, "staying up pays against the absorbing state's 0"
    bad, good = (ranked.gather(t.indices) for t in ranked.trajectories)
    window = config.max_length
    early_end = model.per_step_rewards(bad[-window // 2:]).sum()  # its last steps, then absorbing steps of 0
    assert early_end < model.per_step_rewards(good[:window]).sum()
