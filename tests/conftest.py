"""Shared fixtures. Nothing here reads a warm cache: demos are made in a fresh temporary one."""

from __future__ import annotations

import pytest
import torch

from genil.config import preset
from genil.demos import load_or_create_demos
from genil.progress import make_log

torch.set_num_threads(1)


@pytest.fixture(scope="session")
def cache_dir(tmp_path_factory):
    """A cache shared by the whole session, empty at its start."""
    return tmp_path_factory.mktemp("cache")


def _smoke_demos(task: str, cache_dir):
    return load_or_create_demos(preset("smoke", task), cache_dir, make_log(quiet=True))[0]


@pytest.fixture(scope="session")
def halfcheetah_demos(cache_dir):
    """The real smoke-preset HalfCheetah demo set (trains a PPO demonstrator, ~1 minute)."""
    return _smoke_demos("halfcheetah", cache_dir)


@pytest.fixture(scope="session")
def breakout_demos(cache_dir):
    """The real smoke-preset Breakout demo set (tiny CNN PPO demonstrator)."""
    return _smoke_demos("breakout", cache_dir)
