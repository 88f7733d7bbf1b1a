"""The committed reference results (``results/small``) and their views are consistent.

Every committed view (leaderboard, GenIL-vs-T-REX reports, Table 1) must be
what the documented command regenerates from the committed tidy tables, byte
for byte, and the README's Results table must quote Table 1.
"""

import re
import shutil
from pathlib import Path

import pytest

from genil.cli import main as genil_main
from paper_figures.__main__ import main as figures_main

ROOT = Path(__file__).resolve().parent.parent
PRESET = "small"

pytestmark = pytest.mark.skipif(not (ROOT / "results" / PRESET / "runs.parquet").is_file(),
                                reason="no committed reference results")


@pytest.fixture(scope="module")
def regenerated(tmp_path_factory):
    """Run the documented view commands on a copy of the committed tables; return the working folder."""
    work = tmp_path_factory.mktemp("regenerated")
    shutil.copytree(ROOT / "results" / PRESET, work / "results" / PRESET)
    with pytest.MonkeyPatch.context() as patch:
        patch.chdir(work)
        assert genil_main(["leaderboard", "--preset", PRESET, "--quiet"]) == 0
        assert genil_main(["compare", "--a", "genil", "--b", "trex", "--preset", PRESET, "--quiet"]) == 0
        assert genil_main(["compare", "--a", "genil", "--b", "trex", "--metric", "spearman", "--preset", PRESET,
                           "--quiet"]) == 0
        assert figures_main(["table1", "--preset", PRESET, "--out", "figures"]) == 0
    return work


@pytest.mark.parametrize("regenerated_path, committed_path", [
    ("results/LEADERBOARD.md", "results/LEADERBOARD.md"),
    ("results/small/compare_genil_vs_trex.md", "results/small/compare_genil_vs_trex.md"),
    ("results/small/compare_genil_vs_trex_spearman.md", "results/small/compare_genil_vs_trex_spearman.md"),
    ("figures/table1_small.md", "paper_figures/small/table1_small.md"),
])
def test_committed_view_is_what_its_command_regenerates(regenerated, regenerated_path, committed_path):
    ours, committed = (regenerated / regenerated_path).read_text(), (ROOT / committed_path).read_text()
    if committed_path.endswith("LEADERBOARD.md"):
        # One section per preset present: `make smoke` adds a smoke section locally; compare this preset's.
        ours, committed = _preset_section(ours), _preset_section(committed)
    assert ours == committed, f"{committed_path} is stale: regenerate it with the commands in the README's Results section"


def _preset_section(leaderboard: str) -> str:
    return leaderboard.split(f"## Preset `{PRESET}`")[1].split("\n## Preset ")[0]


def test_readme_results_table_quotes_table1(regenerated):
    table1 = (regenerated / "figures" / "table1_small.md").read_text()
    measured = table1.split("## Published numbers")[0]
    readme = (ROOT / "README.md").read_text().split("## Results (`small` preset")[1].split("\n## ")[0]
    for task in ("HalfCheetah", "Hopper"):
        cells = re.search(rf"^\| {task} \|(.*)$", measured, re.M).group(1).split("|")
        avg_std = [(cells[k].strip(" *"), cells[k + 1].strip()) for k in (0, 3, 6, 9)]  # GenIL, T-REX, D-REX, BC
        row = re.search(rf"^\| {task} \|(.*)$", readme, re.M).group(1).split("|")
        quoted = [tuple(cell.replace("*", "").strip().split(" ± ")) for cell in row[:4]]
        assert quoted == avg_std, f"README Results row {task} does not match Table 1"
