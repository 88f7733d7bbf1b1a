"""``python -m ablations.crossover_size``: grid cells, tidy variant rows, caching; Figure 4 drawn from its rows."""

from __future__ import annotations

import matplotlib.image as mpimg
import pandas as pd

from ablations import crossover_size
from genil.infra.results import (
    PARAMETERS_FILE,
    RUN_COLUMNS,
    RUN_KEY,
    read_parameters,
    table_path,
    upsert,
    upsert_parameters,
    with_parameters,
)


def test_default_is_the_smoke_grid() -> None:
    args = crossover_size.build_parser().parse_args([])
    assert (args.tasks, args.steps, args.seeds, args.preset, args.stage) == (
        ["halfcheetah"], [1, 3, 9, 27], [0, 1, 2], "smoke", "all")
    cells = crossover_size.specs(args.tasks, args.steps, args.seeds, args.preset)
    assert len(cells) == 12 and {c.method for c in cells} == {"genil"}
    assert {(c.overrides, c.variant) for c in cells} == {
        ((f"genetic.crossover_step={k}",), f"genetic.crossover_step={k}") for k in (1, 3, 9, 27)}
    assert {c.config().genetic.crossover_step for c in cells} == {1, 3, 9, 27}


def test_demonstrator_seeds_are_crossed_with_the_seeds() -> None:
    args = crossover_size.build_parser().parse_args(["--steps", "1", "27", "--seeds", "0", "--demo-seeds", "5", "7"])
    cells = crossover_size.specs(args.tasks, args.steps, args.seeds, args.preset, demo_seeds=args.demo_seeds)
    assert sorted((c.config().genetic.crossover_step, c.demonstrator, c.seed) for c in cells) == [
        (1, 5, 0), (1, 7, 0), (27, 5, 0), (27, 7, 0)]


def test_rows_and_figure(smoke_results) -> None:
    runs = pd.read_parquet(smoke_results.results_dir / "smoke" / "runs.parquet")
    variants = runs[runs["variant"].str.startswith("genetic.crossover_step=")]
    assert set(variants["variant"]) == {"genetic.crossover_step=3", "genetic.crossover_step=9"}
    assert set(variants["method"]) == {"genil"} and set(variants["seed"]) == {0, 1}
    policy = variants[(variants["stage"] == "policy") & (variants["metric"] == "return_mean")]
    assert len(policy) == 2 * 2 * 2  # steps × seeds × PPO models
    hashes = variants.groupby("variant")["config_hash"].unique()
    default = set(runs.loc[(runs["variant"] == "default") & (runs["method"] == "genil"), "config_hash"])
    assert set(hashes["genetic.crossover_step=9"]) == default  # the preset's own value: same cached runs
    assert not set(hashes["genetic.crossover_step=3"]) & default
    image = mpimg.imread(smoke_results.figures_dir / "figure4_halfcheetah_smoke.png")
    assert image.ndim == 3 and image.std() > 0.01
    assert (smoke_results.figures_dir / "figure4_halfcheetah_smoke.pdf").read_bytes().startswith(b"%PDF")


def test_rerun_is_cached(smoke_results, capsys) -> None:
    runs_dir = smoke_results.cache_dir / "runs" / "smoke" / "halfcheetah" / "genil"
    table = smoke_results.results_dir / "smoke" / "runs.parquet"
    before = pd.read_parquet(table)
    cells = before.loc[before["variant"].str.startswith("genetic.crossover_step="), ["demonstrator", "seed", "config_hash"]]
    directories = {runs_dir / f"demo{d}-seed{s}-{key}" for d, s, key in cells.drop_duplicates().itertuples(index=False)}
    assert len(directories) == 4  # steps 3 and 9 x seeds 0-1 (step 9: the default's cells)
    stamps = {directory / name: (directory / name).stat().st_mtime_ns for directory in directories
              for name in ("fit.json", "reward.pt", "extrapolation.json", "policy_0.json", "policy_1.json")}
    assert crossover_size.main(smoke_results.crossover_argv) == 0
    out = capsys.readouterr().out
    assert "mean_model_std" in out and out.strip().splitlines()[-1].startswith("Figure 4: python -m paper_figures figure4")
    assert {p: p.stat().st_mtime_ns for p in stamps} == stamps  # nothing refitted or retrained
    pd.testing.assert_frame_equal(pd.read_parquet(table), before)


def test_extrapolation_stage_skips_the_figure(smoke_results, capsys) -> None:
    argv = [*smoke_results.crossover_argv, "--stage", "extrapolation"]
    assert crossover_size.main(argv) == 0
    assert "Figure 4 needs the policy stage" in capsys.readouterr().out


def test_bad_step_is_a_clear_error(smoke_results, capsys) -> None:
    argv = ["--steps", "0", "--seeds", "0", "--results-dir", str(smoke_results.results_dir),
            "--cache-dir", str(smoke_results.cache_dir), "--quiet"]
    assert crossover_size.main(argv) == 2
    message = capsys.readouterr().err
    assert message.startswith("error: ") and "a crossover step must be an integer in 1.." in message


def test_runs_record_their_step_as_a_typed_parameter(smoke_results) -> None:
    params = read_parameters(smoke_results.results_dir / "smoke" / PARAMETERS_FILE)
    assert str(params["genetic.crossover_step"].dtype) == "Int64"
    steps = params.set_index("variant")["genetic.crossover_step"].groupby(level=0).unique()
    assert {variant: list(values) for variant, values in steps.items()} == {
        "genetic.crossover_step=3": [3], "genetic.crossover_step=9": [9]}
    runs = pd.read_parquet(smoke_results.results_dir / "smoke" / "runs.parquet")
    joined = with_parameters(runs, params)
    assert joined["genetic.crossover_step"].notna().eq(joined["variant"] != "default").all()


def _unit_rows(variant: str, step: int, seed: int, returns: list[float], **other) -> tuple[pd.DataFrame, pd.DataFrame]:
    """Policy rows of one smoke GenIL run (one per PPO model) and its parameters row."""
    identity = {"preset": "smoke", "task": "halfcheetah", "method": "genil", "variant": variant, "demonstrator": 0,
                "seed": seed, "config_hash": f"{variant}-{seed}"}
    rows = pd.DataFrame([{**identity, "trial": trial, "stage": "policy", "metric": "return_mean", "value": value,
                          "code_version": "test"} for trial, value in enumerate(returns)])
    return rows, pd.DataFrame([{**identity, "genetic.crossover_step": step, **other}])


def test_a_two_override_variant_is_its_own_line_in_the_crossover_view(tmp_path) -> None:
    """The step and the other field come from the parameter columns: the labels are free names, never parsed."""
    units = [_unit_rows("k3", 3, 0, [1.0, 3.0]), _unit_rows("k3", 3, 1, [5.0, 7.0]),
             _unit_rows("k3-mutating", 3, 0, [10.0, 20.0], **{"genetic.p_mutation": 0.1}),
             _unit_rows("k9", 9, 0, [2.0, 2.0])]
    upsert(table_path(tmp_path, "smoke"), pd.concat([rows for rows, _ in units]), RUN_KEY, RUN_COLUMNS)
    upsert_parameters(table_path(tmp_path, "smoke", PARAMETERS_FILE), pd.concat([p for _, p in units]))
    summary = crossover_size.per_seed(tmp_path, "smoke")
    assert list(summary.columns) == ["task", "step", "genetic.p_mutation", "demonstrator", "seed", "mean_return",
                                     "model_std", "n_models"]
    got = {(row.step, None if pd.isna(row[2]) else row[2], row.seed): row.mean_return
           for row in summary.itertuples(index=False)}
    assert got == {(3, None, 0): 2.0, (3, None, 1): 6.0, (3, 0.1, 0): 15.0, (9, None, 0): 2.0}
    assert crossover_size.per_seed(tmp_path, "smoke", steps=[9])["step"].tolist() == [9]


def test_a_step_given_twice_is_one_error_before_anything_runs(tmp_path, capsys) -> None:
    argv = ["--steps", "3", "3", "--results-dir", str(tmp_path / "results"), "--cache-dir", str(tmp_path / "cache")]
    assert crossover_size.main(argv) == 2
    assert capsys.readouterr().err.strip() == "error: --steps lists 3 more than once; give each once"
    assert not (tmp_path / "results").exists() and not (tmp_path / "cache").exists()
