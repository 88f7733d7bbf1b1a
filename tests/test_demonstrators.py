"""The demonstrator axis: several demonstrators per task, exact resumption, the report, units in the views."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest
import torch

from genil.cli import main
from genil.core.data import DemoSet, Trajectory
from genil.core.tasks import get_task
from genil.demos import demonstrator_table
from genil.demos.training import (
    check_order,
    checkpoint_path,
    demos_dir,
    load_or_create_demos,
    normalizer_path,
    room_above_good,
)
from genil.infra.errors import ConfigError, DataError, GenilError
from genil.infra.results import RUN_COLUMNS, read_table
from genil.methods.registry import preset, resolve_config
from genil.rl.ppo import ppo_class
from genil.runs.grid import expand
from genil.views.comparison import write_comparison
from genil.views.leaderboard import write_leaderboard
from genil.views.reports import unit_means

TINY = ("demos.updates=8", "demos.checkpoint_every=2", "demos.bad_checkpoint=2", "demos.good_checkpoint=4",
        "demos.unseen_checkpoints=0,6,8", "demos.max_episode_steps=40", "demos.ppo.n_steps=64", "demos.normalize=true")
"""A demonstrator of 8 PPO updates x 64 steps with VecNormalize: seconds to train."""


def test_two_demonstrators_give_different_demos(halfcheetah_demos, halfcheetah_demos_1):
    for role in ("bad", "good"):
        a = halfcheetah_demos.trajectories[getattr(halfcheetah_demos, role)]
        b = halfcheetah_demos_1.trajectories[getattr(halfcheetah_demos_1, role)]
        assert a.checkpoint == b.checkpoint and not np.array_equal(a.observations, b.observations)


def test_demonstrator_key_ignores_the_count_but_not_the_seed():
    task, config = get_task("halfcheetah"), preset("small", "halfcheetah")
    fewer = resolve_config("small", "halfcheetah", ["demos.n_demonstrators=2", "demos.min_room_above_good=0"])
    assert demos_dir("c", task, config.demos, 3) == demos_dir("c", task, fewer.demos, 3)
    assert demos_dir("c", task, config.demos, 3) != demos_dir("c", task, config.demos, 4)


def test_small_mujoco_demonstrator_is_ppo_defaults_with_vecnormalize():
    demos = preset("small", "hopper").demos
    assert (demos.n_demonstrators, demos.n_envs, demos.ppo.n_steps, demos.normalize) == (5, 4, 512, True)
    assert demos.steps_per_update == 2048 and demos.ppo.log_std_init == 0.0 and demos.ppo.gamma == 0.99
    assert 0.05 <= demos.bad_checkpoint / demos.updates <= 0.10 and 0.20 <= demos.good_checkpoint / demos.updates <= 0.45
    assert max(demos.unseen_checkpoints) == demos.updates, "the unseen set reaches the end of training"
    with pytest.raises(ConfigError, match="demos.normalize"):
        resolve_config("small", "breakout", ["demos.normalize=true"])


def test_seeds_map_to_demonstrators_or_are_crossed_with_them():
    default = expand(["halfcheetah"], ["genil", "trex"], [0, 1, 2, 3], "smoke")
    assert [(s.demonstrator, s.seed) for s in default if s.method == "genil"] == [(0, 0), (1, 1), (0, 2), (1, 3)]
    crossed = expand(["halfcheetah"], ["genil"], [0, 1], "smoke", demo_seeds=[3, 4])
    assert [(s.demonstrator, s.seed) for s in crossed] == [(3, 0), (3, 1), (4, 0), (4, 1)]
    assert "demo3/seed1" in crossed[1].label()


@pytest.mark.parametrize(("extra", "message"), [
    (["--demo-seeds", "1", "1"], "--demo-seeds lists 1 more than once; give each once"),
    (["--demos", "mine", "--demo-seeds", "1"], "--demos mine is one imported demo set; it has no demonstrator seeds"),
    (["--set", "demos.updates=62"], "demos.updates must be a multiple of demos.checkpoint_every (4), got 62"),
])
def test_bad_demonstrator_choices_are_refused_before_any_compute(tmp_path, capsys, extra, message):
    argv = ["grid", "--tasks", "halfcheetah", "--methods", "genil", *extra, "--preset", "smoke",
            "--results-dir", str(tmp_path / "results"), "--cache-dir", str(tmp_path / "cache")]
    assert main(argv) == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "cache" / "demos").exists() and not (tmp_path / "results" / "smoke").exists()


@pytest.mark.parametrize("backend", ["sb3", "numpy"])
def test_a_killed_demonstrator_resumes_with_the_uninterrupted_result(tmp_path, backend):
    config = resolve_config("smoke", "halfcheetah", (*TINY, f"demos.ppo.backend={backend}"))
    quiet = lambda _: None  # noqa: E731
    uninterrupted, _ = load_or_create_demos(config, tmp_path / "a", quiet, 1, check=False)
    directory = demos_dir(tmp_path / "b", get_task("halfcheetah"), config.demos, 1)
    load_or_create_demos(config, tmp_path / "b", quiet, 1, check=False)
    # What a kill after checkpoint 2 leaves: checkpoints 0 and 2 with their statistics, no later ones, no demos.
    (directory / "demos.npz").unlink()
    for update in (4, 6, 8):
        checkpoint_path(directory, update).unlink()
        normalizer_path(directory, update).unlink()
    messages: list[str] = []
    resumed, _ = load_or_create_demos(config, tmp_path / "b", messages.append, 1, check=False)
    assert any("resumed after update 2" in m for m in messages)
    assert resumed.metadata["resumed_from"] == 2
    for a, b in zip(uninterrupted.trajectories, resumed.trajectories, strict=True):
        np.testing.assert_array_equal(a.observations, b.observations)
        np.testing.assert_array_equal(a.actions, b.actions)
    assert normalizer_path(directory, 8).is_file(), "VecNormalize statistics are saved with every checkpoint"
    # Both runs end in the same parameters and Adam state, bit for bit (loaded as the demonstrator code loads them).
    ends = [ppo_class(config.demos.ppo).load(checkpoint_path(d, 8)).policy for d in
            (demos_dir(tmp_path / "a", get_task("halfcheetah"), config.demos, 1), directory)]
    assert all(torch.equal(a, b) for a, b in zip(*(p.parameters() for p in ends), strict=True))
    for a, b in zip(*(p.optimizer.state_dict()["state"].values() for p in ends), strict=True):
        assert all(torch.equal(a[name], b[name]) for name in ("step", "exp_avg", "exp_avg_sq"))


def _demo_set(bad: float, good: float, unseen: tuple[float, ...]) -> DemoSet:
    def trajectory(total: float, checkpoint: int) -> Trajectory:
        return Trajectory(np.zeros((4, 3), np.float32), np.zeros((4, 1)), np.full(4, total / 4), checkpoint)

    returns = (bad, good, *unseen)
    return DemoSet("halfcheetah", tuple(trajectory(r, 10 * i) for i, r in enumerate(returns)), 0, 1,
                   tuple(range(2, len(returns))))


def test_misordered_demos_are_refused_and_little_room_warned():
    config = preset("small", "halfcheetah").demos
    with pytest.raises(DataError, match=r"bad demo's true return 50.0 is not below the good demo's 40.0 \(good / bad = 0.80\)"):
        check_order(_demo_set(50.0, 40.0, (10.0, 60.0, 70.0)), config, lambda _: None, 2)
    messages: list[str] = []
    check_order(_demo_set(10.0, 100.0, (0.0, 120.0, 140.0)), config, messages.append, 2)
    assert room_above_good(_demo_set(10.0, 100.0, (0.0, 120.0, 140.0))) == pytest.approx(1.4)
    assert len(messages) == 1 and "best unseen / good demo true return = 1.40, below demos.min_room_above_good = 1.5" in messages[0]
    warn = resolve_config("small", "halfcheetah", ["demos.misordered=warn"]).demos
    check_order(_demo_set(50.0, 40.0, (10.0, 60.0, 90.0)), warn, messages.append, 2)
    assert "warning: halfcheetah demonstrator 2: the bad demo" in messages[-1]


def test_demos_command_reports_every_demonstrator(halfcheetah_demos, halfcheetah_demos_1, cache_dir, tmp_path, capsys):
    from paper_figures import __main__ as figures

    argv = ["demos", "--task", "halfcheetah", "--preset", "smoke", "--cache-dir", str(cache_dir),
            "--results-dir", str(tmp_path), "--quiet"]
    assert main(argv) == 0
    out = capsys.readouterr().out
    table = demonstrator_table.load(tmp_path, "smoke")
    assert sorted(table["demonstrator"].unique()) == [0, 1]
    summary = demonstrator_table.summary(table).set_index("demonstrator")
    for d, demo_set in ((0, halfcheetah_demos), (1, halfcheetah_demos_1)):
        assert summary.loc[d, "room_above_good"] == pytest.approx(room_above_good(demo_set))
        assert f"demonstrator {d}: " in out and f"best unseen / good {room_above_good(demo_set):.2f}" in out
        assert len(table[table["demonstrator"] == d]) == len(demo_set.trajectories)
    report = (tmp_path / "smoke" / "demonstrators.md").read_text()
    assert report.count("| halfcheetah |") == 2
    assert f"--results-dir {tmp_path} --task ...` from `{tmp_path / 'smoke' / 'demonstrators.parquet'}`" in report
    assert figures.main(["demonstrators", "--preset", "smoke", "--results-dir", str(tmp_path),
                         "--out", str(tmp_path / "figures")]) == 0
    assert (tmp_path / "figures" / "demonstrators_halfcheetah.png").stat().st_size > 10_000


def test_views_count_demonstrator_seed_units(synthetic_results):
    runs = read_table(synthetic_results / "small" / "runs.parquet")
    scores = runs[runs["metric"] == "normalized_score"]
    units = unit_means(scores)
    assert len(units[(units.task == "breakout") & (units.method == "genil")]) == 6
    per_demonstrator = unit_means(scores, "demonstrator")
    mine = per_demonstrator[(per_demonstrator.task == "breakout") & (per_demonstrator.method == "genil")]
    expected = scores[(scores.task == "breakout") & (scores.method == "genil")].groupby(["demonstrator", "seed"])[
        "value"].mean().groupby("demonstrator").mean()
    np.testing.assert_allclose(mine.set_index("demonstrator")["value"].sort_index(), expected.sort_index())
    assert "**unit**: one demonstrator" in write_leaderboard(synthetic_results, "small")
    assert "**unit**: one (demonstrator, seed) run" in write_leaderboard(synthetic_results, "small", unit="run")
    assert "unit: one demonstrator" in write_comparison(synthetic_results, "small", "genil", "trex", unit="demonstrator")
    with pytest.raises(GenilError, match="unknown unit"):
        unit_means(scores, "seed")


def test_tables_from_before_the_demonstrator_axis_read_as_demonstrator_0(tmp_path):
    old = pd.DataFrame([{c: 0 for c in RUN_COLUMNS if c != "demonstrator"}])
    old.to_parquet(tmp_path / "runs.parquet", index=False)
    table = read_table(tmp_path / "runs.parquet")
    assert list(table.columns) == list(RUN_COLUMNS) and table["demonstrator"].tolist() == [0]
