"""View-level tests of ``python -m paper_figures``: files written, images decode, tables well-formed."""

from __future__ import annotations

import re
from pathlib import Path

import matplotlib.image as mpimg
import matplotlib.pyplot as plt
import numpy as np
import pandas as pd
import pytest

from genil.infra.results import (
    PARAMETERS_FILE,
    RUN_COLUMNS,
    RUN_KEY,
    load_points,
    load_runs,
    read_parameters,
    table_path,
    upsert,
    upsert_parameters,
)
from genil.views.reports import mean_extrapolation
from paper_figures import figure3, figure4, literature
from paper_figures.__main__ import main

PAPER_TABLE1 = Path(__file__).resolve().parent / "data" / "paper_table1.tex"
"""The paper's Table 1, verbatim from its LaTeX source, with the citation (committed: checked on every clone)."""


def assert_image_pair(stem: Path) -> None:
    """``stem.png`` decodes to a non-trivial RGBA image and ``stem.pdf`` is a PDF."""
    image = mpimg.imread(stem.with_suffix(".png"))
    assert image.ndim == 3 and image.shape[0] > 100 and image.shape[1] > 100
    assert image.std() > 0.01  # something was drawn
    assert stem.with_suffix(".pdf").read_bytes().startswith(b"%PDF")


def latex_widths(tex: str) -> tuple[int, list[int]]:
    """Columns of the ``tabular`` spec, and the width of each ``\\\\``-terminated row (multicolumns counted)."""
    assert tex.count(r"\begin{tabular}") == 1 and tex.count(r"\end{tabular}") == 1
    assert tex.index(r"\toprule") < tex.index(r"\midrule") < tex.index(r"\bottomrule") < tex.index(r"\end{tabular}")
    spec = re.search(r"\\begin\{tabular\}\{(.*)\}", tex).group(1).replace("@{}", "")

    def width(cell: str) -> int:
        multi = re.search(r"\\multicolumn\{(\d+)\}", cell)
        return int(multi.group(1)) if multi else 1

    rows = [line.removesuffix(r"\\").split("&") for line in tex.splitlines() if line.endswith(r"\\")]
    return len(spec), [sum(width(c) for c in cells) for cells in rows]


@pytest.fixture(scope="module")
def figures(smoke_results, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("paper_figures")
    assert main(["all", "--preset", "smoke", "--results-dir", str(smoke_results.results_dir), "--out", str(out)]) == 0
    return out


def test_all_writes_every_output(figures) -> None:
    names = {p.name for p in figures.iterdir()}
    assert names == {
        "table1_smoke.md", "table1_smoke.tex", "table1_literature.tex",
        "figure3_halfcheetah_smoke.png", "figure3_halfcheetah_smoke.pdf",
        "figure4_halfcheetah_smoke.png", "figure4_halfcheetah_smoke.pdf",
        "figure5_halfcheetah_smoke.png", "figure5_halfcheetah_smoke.pdf",
    }
    for figure in ("figure3", "figure4", "figure5"):
        assert_image_pair(figures / f"{figure}_halfcheetah_smoke")


def test_table1_markdown(figures, markdown_tables) -> None:
    text = (figures / "table1_smoke.md").read_text()
    measured, nesting, normalised, extrapolation, published = markdown_tables(text)  # no calibration rows: no table
    assert extrapolation[0] == ["Task", "Metric", "GenIL", "T-REX", "D-REX"], "BC learns no reward"
    assert [r[:2] for r in extrapolation[1:]] == [["HalfCheetah", "Spearman"], ["HalfCheetah", "Spearman, common length"]]
    assert all(cell.endswith("(2)") for r in extrapolation[1:] for cell in r[2:]), "n = the 2 demonstrators"
    assert "No calibration rows in this table" in text
    assert normalised[0][:3] == ["Task", "GenIL score", "GenIL calibrated"] and normalised[1][2] == "—"
    assert measured[0] == ["Task"] + [f"{m} {c}" for m in ("GenIL", "T-REX", "D-REX", "BC") for c in ("Avg", "Std", "n")]
    assert [r[0] for r in measured[1:]] == ["HalfCheetah", "Hopper", "Breakout", "Beamrider", "Spaceinvaders"]
    assert all(r[1::3] == ["not run"] * 4 for r in measured[2:]), "the paper's other tasks: marked, not empty"
    row = measured[1]
    assert [row[3], row[6], row[9], row[12]] == ["2", "2", "2", "2"]  # n = demonstrators (seeds 0, 1 on 0, 1)
    assert nesting[1][1:4] == ["2 × 1", "—", "2.0"]  # one seed per demonstrator: no ICC, effective n 2
    averages = [row[i] for i in (1, 4, 7, 10)]
    assert sum(a.startswith("**") for a in averages) >= 1
    best = max(float(a.strip("*")) for a in averages)
    assert all(a.startswith("**") == (float(a.strip("*")) == best) for a in averages)
    # Literature values stay in their own, labelled table.
    assert text.index("literature values, not measured here") < text.rindex("| Hopper")
    assert published[1] == ["HalfCheetah", "**1765.9**", "383.7", "1397.3", "408.7", "378.4", "542.1", "-364.3", "2.0"]
    assert "1765.9" not in "".join("".join(r) for r in measured)


def test_table1_latex_is_well_formed(figures) -> None:
    for name, width in (("table1_smoke.tex", 13), ("table1_literature.tex", 9)):
        tex = (figures / name).read_text()
        n_columns, widths = latex_widths(tex)
        assert n_columns == width and len(widths) >= 3
        assert set(widths) == {width}, name
    assert r"\textbf{" in (figures / "table1_smoke.tex").read_text().split(r"\midrule")[1]
    assert "LITERATURE VALUES" in (figures / "table1_literature.tex").read_text().splitlines()[0]


def test_table1_on_several_tasks(synthetic_results, tmp_path, markdown_tables) -> None:
    assert main(["table1", "--preset", "small", "--results-dir", str(synthetic_results), "--out", str(tmp_path),
                 "--methods", "genil", "bc", "--tasks", "halfcheetah", "breakout"]) == 0
    measured = markdown_tables((tmp_path / "table1_small.md").read_text())[0]
    assert len(measured[0]) == 7 and [r[0] for r in measured[1:]] == ["HalfCheetah", "Breakout"]
    assert all(r[1].startswith("**") and not r[4].startswith("**") for r in measured[1:])
    tex = (tmp_path / "table1_small.tex").read_text()
    assert tex.split(r"\bottomrule")[0].count(r"\midrule") == 2  # header rule + MuJoCo/Atari split


def test_literature_values_match_the_paper() -> None:
    source = PAPER_TABLE1.read_text()
    assert "Genetic Imitation Learning by Reward Extrapolation" in source and r"\label{table_pp}" in source
    header = next(line for line in source.splitlines() if line.startswith(r"\multicolumn{1}{c}{} &"))
    assert re.findall(r"\\textbf\{([^}]*)\}", header) == ["GenIL", "T-REX", "D-REX", "BC"]
    rows = {}
    for line in source.splitlines():
        if match := re.match(r"\\textbf\{(\w+)\} &", line):
            rows[match.group(1).lower()] = [float(x) for x in re.findall(r"-?\d+\.\d", line)]
    assert set(rows) == set(literature.TABLE1) == {"halfcheetah", "hopper", "beamrider", "breakout", "spaceinvaders"}
    for task, row in literature.TABLE1.items():
        assert rows[task] == [v for m in ("genil", "trex", "drex", "bc") for v in row[m]], task


@pytest.mark.parametrize(
    ("argv", "expected"),
    [
        (["figure3", "--tasks", "hopper"], "hopper"),
        (["figure3", "--methods", "bc"], "bc"),
        (["table1", "--methods", "gail"], "gail"),
        (["figure4", "--steps", "27"], "steps present: halfcheetah: [3, 9]"),
    ],
)
def test_missing_results_are_named(smoke_results, tmp_path, capsys, argv, expected) -> None:
    code = main([*argv, "--preset", "smoke", "--results-dir", str(smoke_results.results_dir), "--out", str(tmp_path)])
    assert code == 2
    message = capsys.readouterr().err
    assert message.startswith("error: ") and expected in message
    assert "halfcheetah: " in message  # what exists
    assert not list(tmp_path.iterdir())


def test_figure3_shades_the_demo_range_and_reports_the_beyond_demo_metrics(smoke_results) -> None:
    points = load_points(smoke_results.results_dir, "smoke")
    genil = points[points["method"] == "genil"]
    demos = genil[genil["role"].isin(["bad", "good"])]
    ranges = figure3.demo_ranges(genil)
    assert ranges and all(lo < hi for lo, hi in ranges)
    assert {x for span in ranges for x in span} == {round(v, 6) for v in demos["true_norm"]}
    means = mean_extrapolation(load_runs(smoke_results.results_dir, "smoke"), figure3.METRICS).loc[("halfcheetah", "genil")]
    lines = figure3.legend_lines(means, 2)
    assert lines[0] == "on unseen, mean of 2 seed(s):"
    at = lines.index(f"above good demo (n {means['n_above_good']:.1f}):")
    assert lines[at + 1].split() == ["Spearman", f"{means['spearman_above_good']:.2f},",
                                     "ranked", "above", f"{means['frac_above_good_ranked_above']:.2f}"]
    assert lines[at + 2] == f"below bad demo (n {means['n_below_bad']:.1f}):"
    assert all("—" in t for t in figure3.legend_lines(None, 1)[1:])  # no metrics (runs older than them): dashes


def test_figure4_draws_the_within_seed_std_axis_only_with_several_models(smoke_results, tmp_path) -> None:
    results = smoke_results.results_dir
    several = figure4.per_seed(results, "smoke")
    assert (several["n_models"] >= 2).all()
    fig = figure4.task_figure(several, "halfcheetah", "smoke")
    assert len(fig.axes) == 2
    plt.close(fig)
    # The same runs with one PPO model each: the within-seed std is undefined, so no right axis at all.
    runs = pd.read_parquet(table_path(results, "smoke"))
    upsert(table_path(tmp_path, "smoke"), runs[runs["trial"] == 0], RUN_KEY, RUN_COLUMNS)
    upsert_parameters(table_path(tmp_path, "smoke", PARAMETERS_FILE),
                      read_parameters(table_path(results, "smoke", PARAMETERS_FILE)))
    single = figure4.per_seed(tmp_path, "smoke")
    assert (single["n_models"] == 1).all() and single["model_std"].isna().all()
    fig = figure4.task_figure(single, "halfcheetah", "smoke")
    assert len(fig.axes) == 1
    assert [t.get_text() for t in fig.axes[0].get_legend().get_texts()] == ["mean return (± sd across runs)"]
    assert "runs per step: 2 demonstrator(s) × " in fig.axes[0].get_title()
    assert np.isfinite(fig.axes[0].get_lines()[0].get_ydata()).all()
    plt.close(fig)
    assert [p.suffix for p in figure4.draw(tmp_path, "smoke", tmp_path / "out")] == [".png", ".pdf"]


def test_views_do_not_import_torch() -> None:
    """Drawing a figure or a report needs pandas and matplotlib, not the learners (a fresh interpreter)."""
    import subprocess
    import sys

    modules = ["paper_figures.__main__", "paper_figures.table1", "paper_figures.figure3", "paper_figures.figure4",
               "paper_figures.figure5", "paper_figures.demonstrators", "genil.views.reports", "genil.views.leaderboard"]
    code = (f"import sys; import {', '.join(modules)}; from genil.cli import build_parser; build_parser(); "
            "print('torch' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                         cwd=Path(__file__).resolve().parent.parent)
    assert out.stdout.strip() == "False", "a view or the argument parser imported torch"


def test_figure3_marks_the_reward_probes(smoke_results, tmp_path, monkeypatch) -> None:
    import matplotlib.pyplot as plt

    from paper_figures import figure3, style

    labels: list[str] = []

    def keep_labels(fig, stem):
        labels.extend(t.get_text() for ax in fig.axes if ax.get_legend() for t in ax.get_legend().get_texts())
        plt.close(fig)
        return []

    monkeypatch.setattr(style, "save", keep_labels)
    figure3.draw(smoke_results.results_dir, "smoke", tmp_path, methods=["genil"])
    assert {"probe: zero actions", "probe: random actions", "probe: max-magnitude alternating"} <= set(labels)


def _synthetic_curves(results_dir: Path) -> None:
    """Curves of two methods × two seeds × two models over updates 0-2, and their demos' learned returns (0 and 10)."""
    import pandas as pd

    from genil.infra.results import POINT_COLUMNS, POINT_KEY, POINTS_FILE, table_path, upsert
    from genil.rl.curves import record_curves

    curves, points = [], []
    for method, slope in (("genil", 100.0), ("trex", -50.0)):
        for seed in (0, 1):
            run = {"preset": "small", "task": "hopper", "method": method, "variant": "default", "demonstrator": seed, "seed": seed,
                   "config_hash": f"{method}{seed}"}
            for model in (0, 1):
                for update in range(3):
                    for episode in range(2):  # two episodes per update, at env steps 10k*update + 5k/10k
                        true = slope * update + 10.0 * seed + model + episode
                        curves.append({**run, "model": model, "episode": 10 * update + episode, "update": update,
                                       "env_step": 10_000 * update + 5_000 * (episode + 1), "length": 50,
                                       "learned_return": 2.0 * update + seed, "true_return": true})
            points += [{**run, "role": role, "checkpoint": c, "episode": 0, "length": 50, "true_return": 0.0,
                        "predicted_return": value, "true_norm": 1.0, "predicted_norm": 1.0}
                       for role, c, value in (("bad", 1, 0.0), ("good", 2, 10.0))]
    record_curves(results_dir, "small", pd.DataFrame(curves))
    upsert(table_path(results_dir, "small", POINTS_FILE), pd.DataFrame(points), POINT_KEY, POINT_COLUMNS)


def test_figure5_is_drawn_from_the_curves_table(tmp_path, monkeypatch) -> None:
    import matplotlib.pyplot as plt
    import numpy as np

    from paper_figures import figure5, style

    _synthetic_curves(tmp_path)
    drawn = {}

    def keep_lines(fig, stem):
        left, right = fig.axes[:2]
        drawn["true"] = [(list(line.get_xdata()), list(line.get_ydata())) for line in left.get_lines()]
        drawn["learned"] = [list(line.get_ydata()) for line in right.get_lines() if len(line.get_xdata()) == 3]
        drawn["legend"] = [t.get_text() for t in left.get_legend().get_texts()]
        plt.close(fig)
        return [stem]

    monkeypatch.setattr(style, "save", keep_lines)
    assert figure5.draw(tmp_path, "small", tmp_path) == [tmp_path / "figure5_hopper_small"]
    steps = [10_000.0, 20_000.0, 30_000.0]  # each update's last env step
    # Per update: mean over seeds of (mean over models and episodes) = slope * update + 5 (seeds) + 0.5 + 0.5.
    assert drawn["true"][0][0] == steps and np.allclose(drawn["true"][0][1], [6.0, 106.0, 206.0])
    assert np.allclose(drawn["true"][1][1], [6.0, -44.0, -94.0])
    # Learned return 2 * update + seed on the demos' 0..10 scale, mean over seeds.
    assert np.allclose(drawn["learned"][0], [0.05, 0.25, 0.45]) and drawn["legend"] == ["GenIL", "T-REX"]


def test_figure5_carries_a_unit_forward_over_updates_where_none_of_its_episodes_ended() -> None:
    """A long episode spans updates: the line must not jump because that unit is absent from some of them."""
    import pandas as pd

    from paper_figures import figure5

    def episodes(seed, ends):  # ends: update -> true return of the one episode that ended in it
        return [{"task": "hopper", "method": "genil", "demonstrator": seed, "seed": seed, "model": 0, "update": u,
                 "env_step": 1000 * (u + 1), "learned_return": 0.0, "true_return": r} for u, r in ends.items()]

    curves = pd.DataFrame(episodes(0, {0: 10.0, 1: 20.0, 2: 30.0, 3: 40.0}) + episodes(1, {0: 500.0, 2: 900.0})
                          + episodes(2, {2: 100.0, 3: 200.0}))
    rows = figure5.per_update(curves, None).set_index(["seed", "update"])["true_return"]
    assert rows[1].to_dict() == {0: 500.0, 1: 500.0, 2: 900.0, 3: 900.0}  # kept, not dropped
    assert rows[2].to_dict() == {2: 100.0, 3: 200.0}  # nothing before its first episode ended
    assert rows[0].to_dict() == {0: 10.0, 1: 20.0, 2: 30.0, 3: 40.0}


def test_figure5_without_curves_is_a_clear_error(tmp_path, capsys) -> None:
    (tmp_path / "small").mkdir()
    assert main(["figure5", "--preset", "small", "--results-dir", str(tmp_path), "--out", str(tmp_path)]) == 2
    assert "no PPO curves for preset 'small'" in capsys.readouterr().err


def _extrapolation_only(results: Path, task: str) -> Path:
    """A results folder whose ``task`` has extrapolation rows and no policy rows (Atari on the CPU)."""
    from genil.infra.results import RUN_COLUMNS, RUN_KEY, table_path, upsert

    rows = [{"preset": "small", "task": task, "method": method, "variant": "default", "code_version": "synthetic",
             "demonstrator": seed % 3, "seed": seed, "config_hash": f"{method}{seed}", "trial": 0,
             "stage": "extrapolation", "metric": "spearman", "value": 0.5}
            for method in ("genil", "trex") for seed in range(4)]
    upsert(table_path(results, "small"), pd.DataFrame(rows, columns=list(RUN_COLUMNS)), RUN_KEY, RUN_COLUMNS)
    return results


def test_table1_joins_results_folders_and_marks_a_policy_stage_that_needs_a_gpu(synthetic_results, tmp_path,
                                                                                 markdown_tables, capsys) -> None:
    atari = _extrapolation_only(tmp_path / "atari", "beamrider")
    out = tmp_path / "out"
    assert main(["table1", "--preset", "small", "--results-dir", str(synthetic_results), str(atari),
                 "--out", str(out), "--tasks", "halfcheetah", "breakout", "beamrider"]) == 0
    text = (out / "table1_small.md").read_text()
    measured = markdown_tables(text)[0]
    assert [r[0] for r in measured[1:]] == ["HalfCheetah", "Breakout", "Beamrider"]
    beamrider = measured[-1]
    assert beamrider[1::3] == ["needs a GPU"] * (len(beamrider) // 3) and set(beamrider[2::3]) == {"—"}
    assert "Beamrider: needs a GPU: at preset `small` the policy stage (CNN PPO) needs a GPU" in text
    assert f"--results-dir {synthetic_results} {atari}" in text
    assert "needs a GPU" in (out / "table1_small.tex").read_text()
    # The extrapolation block gives the task whose policy stage needs a GPU its numbers, over its 3 demonstrators.
    extrapolation = {(r[0], r[1]): r[2:] for r in markdown_tables(text.split("## Reward extrapolation")[1])[0][1:]}
    assert extrapolation[("Beamrider", "Spearman")] == ["0.500 ± 0.000 (3)"] * 2 + ["—"], "GenIL, T-REX; no D-REX"
    genil, trex = extrapolation[("HalfCheetah", "Spearman")][:2]
    assert (genil, trex) == ("0.667 ± 0.000 (3)", "0.333 ± 0.000 (3)"), "the synthetic means / 1.5 (conftest)"
    assert ("Beamrider", "Spearman, common length") not in extrapolation, "a metric without rows has no row"
    capsys.readouterr()
    assert main(["table1", "--preset", "small", "--results-dir", str(synthetic_results), str(synthetic_results),
                 "--out", str(out)]) == 2
    assert "task 'breakout' has runs in both" in capsys.readouterr().err


def test_every_task_of_the_paper_has_a_row_that_says_why_it_has_no_numbers(synthetic_results, tmp_path,
                                                                          markdown_tables) -> None:
    hopper = _extrapolation_only(tmp_path / "hopper", "hopper")  # extrapolation only, its policy stage not asked for
    assert main(["table1", "--preset", "small", "--results-dir", str(synthetic_results), str(hopper),
                 "--out", str(tmp_path / "out")]) == 0
    text = (tmp_path / "out" / "table1_small.md").read_text()
    rows = {r[0]: r for r in markdown_tables(text)[0][1:]}
    assert "Hopper" not in rows and {"HalfCheetah", "Breakout", "Beamrider", "Spaceinvaders"} <= set(rows)
    assert rows["Beamrider"][1] == "no demonstrators", "the Atari budget rule gave BeamRider none at small"
    assert "Beamrider" in text.split("no demonstrators: preset `small` has no demonstrators")[0].splitlines()[-1]


def test_the_marks_say_why_a_task_has_no_policy_values() -> None:
    from paper_figures.table1 import NEEDS_GPU, NO_DEMONSTRATORS, NOT_RUN, marks

    runs = pd.DataFrame({"task": ["breakout", "hopper", "halfcheetah"], "metric": ["spearman", "spearman", "return_mean"]})
    tasks = ["halfcheetah", "hopper", "breakout", "beamrider", "walker2d"]
    assert marks(runs, "small", tasks) == {"breakout": NEEDS_GPU, "beamrider": NO_DEMONSTRATORS, "walker2d": NOT_RUN}
    assert marks(runs, "smoke", tasks) == {"beamrider": NOT_RUN, "walker2d": NOT_RUN}, "smoke runs Atari policies"


def test_figures_from_several_folders_draw_each_listed_task_from_the_folders_that_hold_it(tmp_path, capsys) -> None:
    from genil.demos import demonstrator_table

    for folder, task in (("mujoco", "halfcheetah"), ("atari", "breakout")):
        rows = [{"preset": "small", "task": task, "demonstrator": 1, "demos_key": "k", "role": role,
                 "checkpoint": checkpoint, "episode": 0, "fraction": checkpoint / 40, "length": 100,
                 "true_return": float(checkpoint), "min_room_above_good": 1.3, "code_version": "synthetic"}
                for role, checkpoint in (("bad", 10), ("good", 20), ("unseen", 30), ("unseen", 40))]
        demonstrator_table.record(tmp_path / folder, "small", pd.DataFrame(rows))
    out = tmp_path / "figures"
    folders = [str(tmp_path / "mujoco"), str(tmp_path / "atari")]
    assert main(["demonstrators", "--preset", "small", "--results-dir", *folders, "--out", str(out),
                 "--tasks", "breakout", "halfcheetah"]) == 0
    assert {p.name for p in out.glob("*.png")} == {"demonstrators_breakout.png", "demonstrators_halfcheetah.png"}
    capsys.readouterr()
    assert main(["demonstrators", "--preset", "small", "--results-dir", *folders, "--out", str(out),
                 "--tasks", "breakout", "hopper"]) == 2
    assert "--tasks hopper: no rows of preset 'small' for demonstrators in any of" in capsys.readouterr().err
