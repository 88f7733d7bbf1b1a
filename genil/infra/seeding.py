"""Explicit randomness: every stream is derived from named keys, never global state.

``derive_seed("halfcheetah", "genil", 3)`` always gives the same integer, on
every machine and Python version (keys are hashed with sha256, not ``hash``).
"""

from __future__ import annotations

import hashlib

import numpy as np


def _key_entropy(key: object) -> int:
    return int.from_bytes(hashlib.sha256(repr(key).encode()).digest()[:8], "little")


def seed_sequence(*keys: object) -> np.random.SeedSequence:
    return np.random.SeedSequence([_key_entropy(key) for key in keys])


def derive_seed(*keys: object) -> int:
    """A 31-bit integer seed (accepted by SB3, torch and gymnasium) for these keys."""
    return int(seed_sequence(*keys).generate_state(1)[0] & 0x7FFFFFFF)


def make_rng(*keys: object) -> np.random.Generator:
    return np.random.default_rng(seed_sequence(*keys))


def child_seed(rng: np.random.Generator) -> int:
    """Draw a 31-bit seed from ``rng`` for a library that takes an int (torch, SB3)."""
    return int(rng.integers(0, 2**31 - 1))
