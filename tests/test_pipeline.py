"""End-to-end runs at smoke size through the one evaluation path."""

import json

import numpy as np
import pandas as pd
import pytest
import torch
from stable_baselines3 import PPO

from genil.core.data import Demonstrations, StateOnlyDemos
from genil.core.metrics import BEYOND_DEMO_KEYS
from genil.core.reward.model import RewardModel
from genil.core.reward.nets import make_reward_net
from genil.core.tasks import get_task
from genil.demos.training import demos_dir, load_or_create_demos
from genil.infra.errors import GenilError
from genil.infra.results import load_points, load_runs
from genil.infra.seeding import child_seed, derive_seed, make_rng
from genil.methods.base import LearnedReward, TrueReward
from genil.methods.registry import CALIBRATION, REGISTRY, get_method, preset
from genil.rl.curves import load_curves
from genil.rl.policy_training import TrainedPolicy, evaluate, train_policy
from genil.runs.grid import GridOptions, expand, run_grid
from genil.runs.run_spec import RunSpec
from genil.runs.runner import execute

METHODS = ("genil", "trex", "drex", "bc")


def halfcheetah_demos_entry(cache_dir):
    """The session cache's smoke HalfCheetah demo entry of demonstrator 0 (demos and demonstrator checkpoints)."""
    return demos_dir(cache_dir, get_task("halfcheetah"), preset("smoke", "halfcheetah").demos, 0)


@pytest.fixture(scope="module")
def halfcheetah_results(halfcheetah_demos, cache_dir, tmp_path_factory):
    results_dir = tmp_path_factory.mktemp("results")
    results = {m: execute(RunSpec("halfcheetah", m, 0, "smoke"), "all", results_dir=results_dir, cache_dir=cache_dir, quiet=True)
               for m in METHODS}
    return results_dir, results


def test_every_method_writes_tidy_rows(halfcheetah_results):
    results_dir, results = halfcheetah_results
    runs = load_runs(results_dir, "smoke")
    assert set(runs["method"]) == set(METHODS)
    for method in ("genil", "trex", "drex"):
        metrics = set(runs[(runs.method == method) & (runs.stage == "extrapolation")]["metric"])
        assert {"pearson", "spearman", "kendall", "partial_spearman_length", "ratio", "residual_std"} <= metrics
    policy = runs[runs.stage == "policy"]
    assert set(policy["metric"]) == {"return_mean", "return_std", "normalized_score", "episode_length_mean",
                                     "ppo_reward_per_step"}
    level = policy[policy.metric == "ppo_reward_per_step"]
    assert set(level["method"]) == {"genil", "trex", "drex"}, "PPO on a learned reward only: not BC's policy"
    assert np.isfinite(level["value"]).all()
    assert set(policy[policy.method == "genil"]["trial"]) == {0, 1}, "n_models PPO models per learned reward"
    assert runs[runs.method == "bc"]["stage"].eq("policy").all(), "BC has no reward to extrapolate"
    points = load_points(results_dir, "smoke")
    assert set(points["role"]) == {"bad", "good", "unseen", "probe_zero", "probe_random", "probe_alternating"}
    for method in ("genil", "trex", "drex"):
        probes = runs[(runs.method == method) & runs.metric.str.startswith("probe_")]
        assert set(probes["metric"]) == {f"probe_{name}_{what}" for name in ("zero", "random", "alternating")
                                         for what in ("vs_good", "learned_return", "true_return")}
    assert (results_dir / "smoke" / "runs.csv").is_file()


def test_extrapolation_rows_carry_the_beyond_demo_metrics_of_the_points(halfcheetah_results):
    results_dir, _ = halfcheetah_results
    runs = load_runs(results_dir, "smoke")
    points = load_points(results_dir, "smoke")
    for method in ("genil", "trex", "drex"):
        rows = runs[(runs.method == method) & (runs.stage == "extrapolation")].set_index("metric")["value"]
        assert set(BEYOND_DEMO_KEYS) <= set(rows.index), method
        mine = points[points.method == method].set_index("role")
        good, bad = mine.loc["good"], mine.loc["bad"]
        unseen = mine.loc["unseen"]
        above = unseen[unseen.true_return > good.true_return]
        below = unseen[unseen.true_return < bad.true_return]
        assert rows["n_above_good"] == len(above) and rows["n_below_bad"] == len(below)
        assert rows["n_above_good"] + rows["n_below_bad"] <= rows["n_trajectories"]
        # The smoke demonstrator's unseen set reaches above its good demo and below its bad one (checkpoint 0),
        # so both fractions are computed here; an empty side would make them NaN and this test fail, not skip.
        assert len(above) and len(below), "the smoke demonstrator no longer leaves room on both sides of its demos"
        assert rows["frac_above_good_ranked_above"] == pytest.approx((above.predicted_return > good.predicted_return).mean())
        assert rows["frac_below_bad_ranked_below"] == pytest.approx((below.predicted_return < bad.predicted_return).mean())


def test_extrapolation_stored_before_the_beyond_demo_metrics_is_recomputed(halfcheetah_results, cache_dir, cache_copy,
                                                                          tmp_path):
    _, results = halfcheetah_results
    private = cache_copy(halfcheetah_demos_entry(cache_dir), results["drex"].directory)
    path = private / results["drex"].directory.relative_to(cache_dir) / "extrapolation.json"
    stored = json.loads(path.read_text())
    for key in BEYOND_DEMO_KEYS:
        del stored["metrics"][key]
    path.write_text(json.dumps(stored))
    again = execute(RunSpec("halfcheetah", "drex", 0, "smoke"), "extrapolation", results_dir=tmp_path,
                    cache_dir=private, quiet=True)
    assert again.cached_stages == ["fit"]
    assert set(BEYOND_DEMO_KEYS) <= set(json.loads(path.read_text())["metrics"])
    expected = results["drex"].rows[results["drex"].rows.stage == "extrapolation"].reset_index(drop=True)
    pd.testing.assert_frame_equal(again.rows, expected)


def test_genil_extrapolates_on_smoke_halfcheetah(halfcheetah_results):
    _, results = halfcheetah_results
    rows = results["genil"].rows
    spearman = rows[rows.metric == "spearman"]["value"].item()
    assert spearman > 0.3, f"GenIL should rank the unseen checkpoints, got Spearman {spearman:.3f}"


def test_second_identical_call_is_a_cache_hit(halfcheetah_results, cache_dir):
    results_dir, results = halfcheetah_results
    again = execute(RunSpec("halfcheetah", "genil", 0, "smoke"), "all", results_dir=results_dir, cache_dir=cache_dir, quiet=True)
    assert again.cached_stages == ["fit", "extrapolation"]
    pd.testing.assert_frame_equal(again.rows, results["genil"].rows)
    for name in ("config.json", "environment.json", "log.txt", "fit.json", "reward.pt", "extrapolation.json", "policy_0.json"):
        assert (again.directory / name).is_file(), name
    ppo = PPO.load(again.directory / "ppo_0.zip")
    assert ppo.observation_space.shape == get_task("halfcheetah").observation_shape and ppo.num_timesteps > 0


def test_same_seed_same_rows(halfcheetah_results, cache_dir, cache_copy, tmp_path):
    results_dir, results = halfcheetah_results
    first = results["trex"]
    private = cache_copy(halfcheetah_demos_entry(cache_dir))  # the demos only: the run is recomputed from scratch
    again = execute(RunSpec("halfcheetah", "trex", 0, "smoke"), "all", results_dir=tmp_path, cache_dir=private, quiet=True)
    assert again.cached_stages == []
    pd.testing.assert_frame_equal(again.rows, first.rows)


def test_a_killed_run_resumes_from_the_missing_stage(halfcheetah_results, cache_dir, cache_copy, tmp_path):
    _, results = halfcheetah_results
    private = cache_copy(halfcheetah_demos_entry(cache_dir), results["genil"].directory)
    (private / results["genil"].directory.relative_to(cache_dir) / "policy_1.json").unlink()  # killed in PPO model 1
    resumed = execute(RunSpec("halfcheetah", "genil", 0, "smoke"), "all", results_dir=tmp_path, cache_dir=private, quiet=True)
    pd.testing.assert_frame_equal(resumed.rows, results["genil"].rows)


def test_observation_only_methods_never_receive_actions_or_rewards(halfcheetah_demos, cache_dir, tmp_path, monkeypatch):
    received = {}
    for name in METHODS:
        method_class = type(get_method(name))
        original = method_class.fit

        def spy(self, demos, task, config, rng, log, _original=original, _name=name):
            received[_name] = demos
            return _original(self, demos, task, config, rng, log)

        monkeypatch.setattr(method_class, "fit", spy)
    for name in METHODS:
        execute(RunSpec("halfcheetah", name, 7, "smoke", ("snippets.n_pairs=50", "reward.epochs=1"), "spy"),
                "extrapolation", results_dir=tmp_path, cache_dir=cache_dir, quiet=True)
    for name in ("genil", "trex"):
        assert type(received[name]) is StateOnlyDemos
        assert not hasattr(received[name], "actions") and not hasattr(received[name].good, "rewards")
    for name in ("drex", "bc"):
        assert type(received[name]) is Demonstrations
    # Seed 7 learns from demonstrator 7 mod 2 = 1, and every method sees that demonstrator's two demos.
    demo_set, _ = load_or_create_demos(preset("smoke", "halfcheetah"), cache_dir, lambda _: None, 1)
    for name in METHODS:
        states = received[name] if name in ("genil", "trex") else received[name].observations_only()
        np.testing.assert_array_equal(states.bad, demo_set.trajectories[demo_set.bad].observations)
        np.testing.assert_array_equal(states.good, demo_set.trajectories[demo_set.good].observations)
    assert set(load_runs(tmp_path, "smoke", variant=None)["demonstrator"]) == {1}


def test_registry_errors():
    assert set(METHODS) | set(CALIBRATION) <= set(REGISTRY)  # a method added by one registry line breaks nothing here
    with pytest.raises(GenilError, match="unknown method 'genl' \\(did you mean 'genil'\\?\\)"):
        get_method("genl")
    with pytest.raises(GenilError, match="grid has no runs"):
        expand(["halfcheetah"], ["genil"], [], "smoke")


def test_atari_runs_every_methods_own_stages_end_to_end(breakout_demos, cache_dir, tmp_path):
    """Every method's own stage on Breakout; the CNN PPO of the policy stage runs once, for GenIL, since T-REX and
    D-REX hand their learned reward to the same stage."""
    options = GridOptions(stage="all", results_dir=tmp_path, cache_dir=cache_dir, quiet=True)
    results = run_grid(expand(["breakout"], ["genil", "bc"], [0], "smoke"), options)
    rewards_only = GridOptions(stage="extrapolation", results_dir=tmp_path, cache_dir=cache_dir, quiet=True)
    run_grid(expand(["breakout"], [m for m in METHODS if m not in ("genil", "bc")], [0], "smoke"), rewards_only)
    runs = load_runs(tmp_path, "smoke")
    assert set(runs["method"]) == set(METHODS)
    assert set(runs.loc[runs["metric"] == "return_mean", "method"]) == {"genil", "bc"}
    assert set(runs.loc[runs["metric"] == "spearman", "method"]) == set(METHODS) - {"bc"}
    assert np.isfinite(runs[runs.metric == "return_mean"]["value"]).all()
    genil_run = next(r for r in results if r.spec.method == "genil")
    assert (genil_run.directory / "reward.pt").is_file()


def test_normalised_score_compares_over_the_evaluation_horizon(halfcheetah_demos):
    from genil.runs.rows import demo_returns

    bad, good = halfcheetah_demos.trajectories[0], halfcheetah_demos.trajectories[1]
    assert demo_returns(halfcheetah_demos, None) == (bad.episode_return, good.episode_return)
    short_bad, short_good = demo_returns(halfcheetah_demos, 200)
    assert short_bad == pytest.approx(bad.rewards[:200].sum()) and short_good == pytest.approx(good.rewards[:200].sum())


def test_distributed_grid_pulls_every_cell_once_from_a_shared_study(halfcheetah_demos, cache_dir, tmp_path):
    import optuna

    from genil.infra.studies import resolve_storage
    from genil.runs.grid import run_grid_distributed

    specs = expand(["halfcheetah"], ["trex", "bc"], [0, 1], "smoke")
    options = GridOptions(stage="extrapolation", results_dir=tmp_path / "results", cache_dir=cache_dir, quiet=True)
    storage = f"journal:{tmp_path / 'grid.log'}"
    assert run_grid_distributed(specs, options, storage, "grid") == 4
    assert run_grid_distributed(specs, options, storage, "grid") == 0, "a second worker finds the grid exhausted"
    study = optuna.load_study(study_name="grid", storage=resolve_storage(storage))
    cells = sorted(t.params["cell"] for t in study.trials if t.state == optuna.trial.TrialState.COMPLETE)
    assert cells == sorted(spec.label() for spec in specs)
    assert set(load_runs(tmp_path / "results", "smoke")["method"]) == {"trex"}, "BC has no extrapolation rows"


@pytest.fixture(scope="module")
def calibration_results(halfcheetah_demos, cache_dir, tmp_path_factory):
    """The two calibration rows on smoke HalfCheetah, seed 0, all stages; plus the oracle with normalised observations."""
    results_dir = tmp_path_factory.mktemp("calibration")
    specs = {m: RunSpec("halfcheetah", m, 0, "smoke") for m in CALIBRATION}
    specs["oracle_obsnorm"] = RunSpec("halfcheetah", "oracle", 0, "smoke", ("policy.normalize_observations=true",), "obsnorm")
    results = {name: execute(spec, "all", results_dir=results_dir, cache_dir=cache_dir, quiet=True)
               for name, spec in specs.items()}
    return results_dir, results


def _evaluate_trial(result, policy, trial):
    task, config = get_task("halfcheetah"), result.spec.config()
    return evaluate(task, policy.act(deterministic=True), config.policy.eval_episodes,
                    derive_seed("evaluate", "halfcheetah", result.spec.seed, trial), config.policy.max_episode_steps)


def test_oracle_is_ppo_on_the_true_reward_through_the_same_policy_stage(calibration_results, halfcheetah_results):
    _, results = calibration_results
    oracle, genil_run = results["oracle"], halfcheetah_results[1]["genil"]
    stored = [json.loads((r.directory / "config.json").read_text())["config"] for r in (oracle, genil_run)]
    assert stored[0] == stored[1], "the same preset config: demos, policy (PPO, updates, envs, evaluation)"
    assert not oracle.rows["stage"].eq("extrapolation").any(), "the true reward has nothing to extrapolate"
    assert json.loads((oracle.directory / "fit.json").read_text())["reward"] == "true"
    config = oracle.spec.config()
    trained = train_policy(get_task("halfcheetah"), config.policy, derive_seed("ppo", "halfcheetah", "oracle", 0, 0),
                           lambda _m: None, reward_fn=None)
    direct = _evaluate_trial(oracle, trained, 0)
    stored_returns = json.loads((oracle.directory / "policy_0.json").read_text())["returns"]
    np.testing.assert_array_equal(direct.returns, stored_returns)
    row = oracle.rows[(oracle.rows.metric == "return_mean") & (oracle.rows.trial == 0)]["value"].item()
    assert row == pytest.approx(direct.returns.mean())


def test_random_reward_is_an_untrained_net_from_the_run_rng(calibration_results):
    _, results = calibration_results
    run = results["random_reward"]
    report = json.loads((run.directory / "fit.json").read_text())
    assert report["trained"] is False and "training" not in report
    config = run.spec.config()
    rng = make_rng("fit", "halfcheetah", "random_reward", 0)
    assert report["init_seeds"] == [child_seed(rng) for _ in range(config.reward.ensemble_size)]
    saved = RewardModel.load(run.directory / "reward.pt")
    for member, seed in zip(saved.members, report["init_seeds"], strict=True):
        fresh = make_reward_net("mlp", (17,), None, config.reward, seed)
        for name, value in fresh.state_dict().items():
            torch.testing.assert_close(member.state_dict()[name], value, rtol=0, atol=0)
    assert set(run.rows["stage"]) == {"extrapolation", "policy"}


def test_runs_with_the_same_ppo_inputs_train_ppo_once(calibration_results, halfcheetah_demos_1, cache_dir, tmp_path):
    """The oracle of seed 0 on demonstrator 1 is the same PPO as on demonstrator 0: copied, not trained again."""
    from genil.runs.policy_stage import ppo_key
    from genil.runs.run_spec import resolve_run

    first = calibration_results[1]["oracle"]
    again = execute(RunSpec("halfcheetah", "oracle", 0, "smoke", demonstrator=1), "all", results_dir=tmp_path,
                    cache_dir=cache_dir, quiet=True)
    assert again.directory != first.directory
    assert "the same PPO inputs were trained and evaluated before" in (again.directory / "log.txt").read_text()
    for trial in range(first.spec.config().policy.n_models):
        for name in (f"policy_{trial}.json", f"ppo_{trial}.zip", f"curve_{trial}.json"):
            assert (again.directory / name).read_bytes() == (first.directory / name).read_bytes(), name
    assert again.rows.loc[again.rows.metric == "return_mean", "value"].tolist() == \
        first.rows.loc[first.rows.metric == "return_mean", "value"].tolist()
    # a reward with other parameters, or another seed, is another PPO model
    run = resolve_run(RunSpec("halfcheetah", "random_reward", 0, "smoke", demonstrator=0), cache_dir)
    config, task = run.config, get_task("halfcheetah")
    nets = [make_reward_net("mlp", (17,), None, config.reward, s) for s in (1, 1, 2)]
    learned = [LearnedReward(RewardModel("mlp", (17,), None, config.reward, [n])) for n in nets]
    keys = [ppo_key(run, r, 5, 6) for r in learned]
    assert keys[0] == keys[1] != keys[2] and ppo_key(run, learned[0], 5, 7) != keys[0]
    assert ppo_key(run, TrueReward(), 5, 6) not in keys and task.name == "halfcheetah"


def test_normalised_observations_are_saved_and_used_in_evaluation(calibration_results):
    _, results = calibration_results
    run = results["oracle_obsnorm"]
    n_models = run.spec.config().policy.n_models
    for trial in range(n_models):
        assert (run.directory / f"vecnormalize_{trial}.pkl").is_file()
        reloaded = _evaluate_trial(run, TrainedPolicy.load(run.directory, trial), trial)
        stored = json.loads((run.directory / f"policy_{trial}.json").read_text())
        np.testing.assert_array_equal(reloaded.returns, stored["returns"])
    assert not list(results["oracle"].directory.glob("vecnormalize_*.pkl"))


def test_probe_rollouts_are_the_same_for_every_method_of_a_seed(halfcheetah_results, calibration_results):
    """The probes' true returns depend on the (task, seed) only; their learned returns on the method's reward."""
    runs = pd.concat([load_runs(halfcheetah_results[0], "smoke"), load_runs(calibration_results[0], "smoke")])
    probes = runs[(runs.seed == 0) & runs.metric.str.startswith("probe_")]
    true = probes[probes.metric.str.endswith("_true_return")].groupby("metric")["value"].nunique()
    assert (true == 1).all() and len(true) == 3
    learned = probes[probes.metric == "probe_zero_learned_return"]
    assert set(learned["method"]) == {"genil", "trex", "drex", "random_reward"} and learned["value"].nunique() == 4


def test_ppo_curves_have_rows_for_every_ppo_model(halfcheetah_results, calibration_results):
    for results_dir, results in (halfcheetah_results, calibration_results):
        curves = load_curves(results_dir, "smoke")
        assert "bc" not in set(curves["method"]), "BC trains no PPO"
        for result in results.values():
            if result.spec.method == "bc":
                continue
            mine = curves[curves["config_hash"] == result.rows["config_hash"].iloc[0]]
            n_models = result.spec.config().policy.n_models
            assert set(mine["model"]) == set(range(n_models)), result.spec.label()
            for model in range(n_models):
                logged = json.loads((result.directory / f"curve_{model}.json").read_text())
                rows = mine[mine["model"] == model].sort_values("episode")
                np.testing.assert_array_equal(rows["true_return"], [e["true_return"] for e in logged])
                assert (rows["env_step"] <= result.spec.config().policy.timesteps).all()
            learned = mine["learned_return"]
            assert learned.isna().all() if result.spec.method == "oracle" else learned.notna().all()
