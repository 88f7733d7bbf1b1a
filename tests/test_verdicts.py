"""The decided results in one generated table: README.md's block is what its command regenerates."""

from __future__ import annotations

from pathlib import Path

import pandas as pd
import pytest

from genil.cli import main
from genil.infra.errors import DataError
from genil.views.verdicts import END, block_reports, opening_line, verdict_table

ROOT = Path(__file__).resolve().parent.parent


def test_the_readme_block_is_what_its_command_regenerates(monkeypatch):
    monkeypatch.chdir(ROOT)  # the block names its CSVs relative to the repository root
    reports, table = block_reports((ROOT / "README.md").read_text(), "README.md")
    assert reports, "the README's verdicts block names no plan report"
    assert table == verdict_table(reports), "regenerate it: the command on the block's opening line"


def _report(path: Path, verdicts: list[str]) -> Path:
    rows = [dict(method_a="genil", method_b="trex", metric="spearman", task=f"task{i}", n_demonstrators=20 if i else 3,
                 mean_diff=0.1 * i, diff_ci_low=0.0, diff_ci_high=0.2, verdict=v) for i, v in enumerate(verdicts)]
    path.parent.mkdir(parents=True, exist_ok=True)
    pd.DataFrame(rows).to_csv(path, index=False)
    return path


def test_only_comparisons_with_a_verdict_are_listed_and_the_run_is_named_by_its_folder(tmp_path):
    report = _report(tmp_path / "myrun" / "small" / "analysis_x.csv",
                     ["estimates only (3 demonstrators; a verdict needs ≥ 5)", "genil better than trex (p_holm=0.01)"])
    table = verdict_table([report])
    assert "estimates only" not in table and "task0" not in table
    assert "| `myrun` | `genil` vs `trex` | `spearman` | task1 | 20 | 0.100 [0.000, 0.200] | genil better" in table


def test_write_replaces_only_the_block_and_names_its_command(tmp_path, capsys):
    report = _report(tmp_path / "r" / "small" / "analysis_x.csv", ["", "genil better than trex (p_holm=0.01)"])
    readme = tmp_path / "README.md"
    readme.write_text(f"# top\n\n{opening_line(readme, [])}\nstale\n{END}\n\nbottom\n")
    assert main(["verdicts", "--write", str(readme), str(report)]) == 0
    text = readme.read_text()
    assert text.startswith("# top\n\n") and text.endswith(f"{END}\n\nbottom\n") and "stale" not in text
    assert block_reports(text, "README.md") == ([report], verdict_table([report]))
    assert capsys.readouterr().out == verdict_table([report])


def test_bad_inputs_are_one_clear_error(tmp_path, capsys):
    wrong = tmp_path / "wrong.csv"
    pd.DataFrame({"metric": ["spearman"]}).to_csv(wrong, index=False)
    with pytest.raises(DataError, match="lacks column"):
        verdict_table([wrong])
    with pytest.raises(DataError, match="no decided comparison"):
        verdict_table([_report(tmp_path / "r" / "s" / "a.csv", ["estimates only (3 demonstrators)"])])
    unmarked = tmp_path / "plain.md"
    unmarked.write_text("# no block\n")
    assert main(["verdicts", "--write", str(unmarked), str(wrong)]) == 2
    assert "needs one line opening with" in capsys.readouterr().err and unmarked.read_text() == "# no block\n"
