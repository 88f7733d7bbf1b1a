"""A new method is one file plus one registry line.

A toy method lives in a temporary module; registering it is the only other
step. Its own config section gets its preset values, takes ``--set``, is
validated, is saved with the run and reaches ``fit``; the grid runs it and
lists it among its default methods.
"""

from __future__ import annotations

import json
import textwrap

import pandas as pd
import pytest

from genil.cli import build_parser
from genil.cli import main as genil_main
from genil.methods import registry
from genil.methods.registry import preset

TOY_MODULE = '''
from dataclasses import dataclass
from typing import Any, ClassVar

from genil.infra.errors import require
from genil.methods.base import learn_reward
from genil.core.ranking import RankedSet


@dataclass(frozen=True)
class ToyConfig:
    good_rank: float = 1.0

    def __post_init__(self) -> None:
        require(self.good_rank > 0, "toy.good_rank", f"must be > 0, got {self.good_rank}")


class Toy:
    """T-REX with the good demo ranked at ``toy.good_rank``."""

    name = "toy"
    observation_only = True
    sections = ("toy", "snippets", "reward")
    config_sections: ClassVar[dict[str, type]] = {"toy": ToyConfig}

    @staticmethod
    def preset_values(preset: str, task) -> dict[str, dict[str, Any]]:
        return {"toy": {"good_rank": 2.0}} if preset == "smoke" else {}

    def fit(self, demos, task, config, rng, log):
        ranked = RankedSet.from_observations([demos.bad, demos.good], [0.0, config.toy.good_rank],
                                             origins=["demo", "demo"])
        return learn_reward(ranked, task, config, rng, log, {"good_rank": config.toy.good_rank})
'''


@pytest.fixture
def toy_registered(tmp_path, monkeypatch):
    (tmp_path / "toy_method.py").write_text(textwrap.dedent(TOY_MODULE))
    monkeypatch.syspath_prepend(str(tmp_path))
    registry.register("toy", "toy_method:Toy")  # what the one registry line does
    yield
    del registry.REGISTRY["toy"]
    registry.method_class.cache_clear()


def test_a_registered_method_brings_its_config_section_and_presets(toy_registered):
    assert preset("smoke", "halfcheetah").toy.good_rank == 2.0
    assert preset("small", "halfcheetah").toy.good_rank == 1.0  # no preset value: the dataclass default
    assert "toy" in preset("smoke", "hopper").to_dict()
    assert "toy" in build_parser().parse_args(["grid", "--tasks", "hopper"]).methods


def test_a_toy_method_runs_through_the_grid_with_its_override(toy_registered, halfcheetah_demos, cache_dir, tmp_path):
    results = tmp_path / "results"
    argv = ["grid", "--tasks", "halfcheetah", "--methods", "toy", "--seeds", "0", "--preset", "smoke",
            "--stage", "extrapolation", "--set", "toy.good_rank=3", "--results-dir", str(results),
            "--cache-dir", str(cache_dir), "--quiet"]
    assert genil_main(argv) == 0
    runs = pd.read_parquet(results / "smoke" / "runs.parquet")
    assert set(runs["method"]) == {"toy"} and set(runs["variant"]) == {"toy.good_rank=3"}
    assert runs.loc[runs["metric"] == "spearman", "value"].notna().all()
    (directory,) = (cache_dir / "runs" / "smoke" / "halfcheetah" / "toy").iterdir()
    assert json.loads((directory / "config.json").read_text())["config"]["toy"] == {"good_rank": 3.0}
    assert json.loads((directory / "fit.json").read_text())["good_rank"] == 3.0


def test_a_toy_section_is_validated_like_the_core_ones(toy_registered, tmp_path, capsys):
    argv = ["run", "--task", "halfcheetah", "--method", "toy", "--preset", "smoke", "--set", "toy.good_rank=-1",
            "--results-dir", str(tmp_path / "r"), "--cache-dir", str(tmp_path / "c")]
    assert genil_main(argv) == 2
    assert "toy.good_rank must be > 0, got -1.0" in capsys.readouterr().err
