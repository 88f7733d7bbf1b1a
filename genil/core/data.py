"""Trajectories and demo sets: validated containers and their on-disk format.

On disk a demo set is one compressed ``.npz`` (no pickles) holding

* ``header``: UTF-8 JSON as a uint8 array: ``format`` (``"genil-demos"``),
  ``version`` (:data:`FORMAT_VERSION`), ``task``, ``observation_shape``,
  ``bad``, ``good``, ``unseen`` (trajectory indices), ``metadata`` and, per
  trajectory, ``checkpoint``, ``episode``, ``seed``, ``terminated``;
* ``observations_<k>`` ``(T_k, *obs_shape)``, ``actions_<k>`` ``(T_k, *act_shape)``,
  ``rewards_<k>`` ``(T_k,)`` float64 true per-step rewards, for each trajectory k.

Methods never see the whole set: :meth:`DemoSet.training_view` gives the two
demos (with actions, for BC / D-REX) and :meth:`DemoSet.observations_only`
gives just their states (for GenIL / T-REX). Unseen trajectories are reserved
for evaluation.
"""

from __future__ import annotations

import json
import zipfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from genil.infra.errors import DataError
from genil.infra.store import atomic_write

FORMAT_NAME = "genil-demos"
FORMAT_VERSION = 1
REGENERATE = "regenerate it with `python -m genil demos`"
"""What a malformed recorded demo file's error advises (an imported set's names its import command)."""


def _read_only(array: np.ndarray) -> np.ndarray:
    view = array.view()
    view.flags.writeable = False
    return view


@dataclass(frozen=True)
class Trajectory:
    """One episode. ``observations`` (T, *obs_shape); ``actions`` (T, *act_shape);
    ``rewards`` (T,) true per-step reward; ``checkpoint`` is the demonstrator's
    PPO update count (-1 when the trajectory does not come from a checkpoint)."""

    observations: np.ndarray
    actions: np.ndarray
    rewards: np.ndarray
    checkpoint: int = -1
    episode: int = 0
    seed: int = 0
    terminated: bool = False
    label: str = ""

    def __post_init__(self) -> None:
        name = self.label or f"checkpoint {self.checkpoint} episode {self.episode}"
        length = len(self.observations)
        if length == 0:
            raise DataError(f"trajectory {name} is empty; record at least one step")
        if len(self.actions) != length or len(self.rewards) != length:
            raise DataError(
                f"trajectory {name} has {length} observations, {len(self.actions)} actions and "
                f"{len(self.rewards)} rewards; they must have one entry per step"
            )
        if np.issubdtype(self.observations.dtype, np.floating) and not np.isfinite(self.observations).all():
            bad_step = int(np.argwhere(~np.isfinite(self.observations.reshape(length, -1)))[0, 0])
            raise DataError(
                f"trajectory {name} has a NaN or infinite observation at step {bad_step}; "
                "re-record it or drop the trajectory"
            )
        if not np.isfinite(self.rewards).all():
            raise DataError(f"trajectory {name} has a NaN or infinite reward; re-record it")

    def __len__(self) -> int:
        return len(self.observations)

    @property
    def episode_return(self) -> float:
        """Undiscounted true return."""
        return float(self.rewards.sum())


@dataclass(frozen=True)
class StateOnlyDemos:
    """The two demonstrations as states only (imitation from observation).

    ``bad`` and ``good`` are read-only (T, *obs_shape) arrays; there are no
    actions, rewards or returns here to read. ``bad_terminated`` /
    ``good_terminated``: the demo's episode ended in a terminal state (Hopper
    fell), not at a time limit; what an observer of the episode sees.
    """

    task: str
    bad: np.ndarray
    good: np.ndarray
    bad_terminated: bool = False
    good_terminated: bool = False

    @property
    def observation_shape(self) -> tuple[int, ...]:
        return tuple(self.good.shape[1:])


@dataclass(frozen=True)
class Demonstrations:
    """The two demonstrations with their actions, for methods that need them (BC, D-REX)."""

    task: str
    bad: Trajectory
    good: Trajectory

    def observations_only(self) -> StateOnlyDemos:
        return StateOnlyDemos(self.task, _read_only(self.bad.observations), _read_only(self.good.observations),
                              self.bad.terminated, self.good.terminated)

    @property
    def observation_shape(self) -> tuple[int, ...]:
        return tuple(self.good.observations.shape[1:])


@dataclass(frozen=True)
class DemoSet:
    """All recorded trajectories of one task: two demos and the unseen evaluation set."""

    task: str
    trajectories: tuple[Trajectory, ...]
    bad: int
    good: int
    unseen: tuple[int, ...]
    metadata: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        count = len(self.trajectories)
        for role, index in [("bad", self.bad), ("good", self.good), *[("unseen", i) for i in self.unseen]]:
            if not 0 <= index < count:
                raise DataError(f"demo set for {self.task}: {role} index {index} is outside 0..{count - 1}")
        if self.bad == self.good or {self.bad, self.good} & set(self.unseen) or len(set(self.unseen)) != len(self.unseen):
            raise DataError(f"demo set for {self.task}: the bad, good and unseen trajectories must be distinct "
                            f"(bad {self.bad}, good {self.good}, unseen {list(self.unseen)}); each index may appear once")
        shapes = {tuple(t.observations.shape[1:]) for t in self.trajectories}
        if len(shapes) != 1:
            raise DataError(
                f"demo set for {self.task} mixes observation shapes {sorted(shapes)}; "
                "all trajectories of a task must share one shape"
            )

    @property
    def observation_shape(self) -> tuple[int, ...]:
        return tuple(self.trajectories[0].observations.shape[1:])

    @property
    def unseen_trajectories(self) -> tuple[Trajectory, ...]:
        return tuple(self.trajectories[i] for i in self.unseen)

    def training_view(self) -> Demonstrations:
        return Demonstrations(self.task, self.trajectories[self.bad], self.trajectories[self.good])

    def observations_only(self) -> StateOnlyDemos:
        return self.training_view().observations_only()

    def check_task(self, task: str, observation_shape: tuple[int, ...], source: str) -> None:
        """Raise :class:`DataError` unless this set belongs to ``task`` with that observation shape."""
        if self.task != task:
            raise DataError(f"{source} holds demos of task {self.task!r}, not {task!r}; pass the matching file")
        if self.observation_shape != tuple(observation_shape):
            raise DataError(
                f"{source} has observations of shape {self.observation_shape}, but task {task!r} "
                f"produces {tuple(observation_shape)}; regenerate the demos with `python -m genil demos --task {task}`"
            )

    def save(self, path: Path) -> Path:
        """Write the set atomically to ``path`` (a ``.npz``)."""
        header = {
            "format": FORMAT_NAME,
            "version": FORMAT_VERSION,
            "task": self.task,
            "observation_shape": list(self.observation_shape),
            "bad": self.bad,
            "good": self.good,
            "unseen": list(self.unseen),
            "metadata": self.metadata,
            "trajectories": [
                {
                    "checkpoint": t.checkpoint,
                    "episode": t.episode,
                    "seed": t.seed,
                    "terminated": t.terminated,
                    "label": t.label,
                }
                for t in self.trajectories
            ],
        }
        arrays: dict[str, np.ndarray] = {
            "header": np.frombuffer(json.dumps(header, default=str).encode(), dtype=np.uint8)
        }
        for k, t in enumerate(self.trajectories):
            arrays[f"observations_{k}"] = t.observations
            arrays[f"actions_{k}"] = t.actions
            arrays[f"rewards_{k}"] = t.rewards
        return atomic_write(Path(path), lambda tmp: np.savez_compressed(tmp, **arrays))

    @classmethod
    def load(cls, path: Path, remedy: str = REGENERATE) -> DemoSet:
        """Read a set written by :meth:`save`; malformed files raise :class:`DataError` ending with ``remedy``."""
        path = Path(path)
        if path.exists() and not path.is_file():
            raise DataError(f"demo file {path} is a directory, not a demo file; move it away (or delete it) so that "
                            "the demos can be recorded there")
        if not path.is_file():
            raise DataError(f"demo file {path} does not exist; create it with `python -m genil demos`")
        try:
            with np.load(path, allow_pickle=False) as archive:
                header = json.loads(archive["header"].tobytes().decode())
                if header.get("format") != FORMAT_NAME:
                    raise DataError(f"{path} is not a genil demo file (format {header.get('format')!r})")
                if header.get("version") != FORMAT_VERSION:
                    raise DataError(
                        f"{path} has demo format version {header.get('version')}, this code reads version "
                        f"{FORMAT_VERSION}; {remedy}"
                    )
                _check_header(header, path, remedy)
                trajectories = tuple(
                    Trajectory(
                        observations=archive[f"observations_{k}"],
                        actions=archive[f"actions_{k}"],
                        rewards=archive[f"rewards_{k}"],
                        **info,
                    )
                    for k, info in enumerate(header["trajectories"])
                )
        except DataError:
            raise
        except (zipfile.BadZipFile, EOFError, OSError, KeyError, ValueError, json.JSONDecodeError) as error:
            raise DataError(
                f"demo file {path} is truncated or corrupt ({type(error).__name__}: {error}); "
                f"delete it and {remedy}"
            ) from None
        demo_set = cls(
            task=header["task"],
            trajectories=trajectories,
            bad=header["bad"],
            good=header["good"],
            unseen=tuple(header["unseen"]),
            metadata=header.get("metadata", {}),
        )
        if list(demo_set.observation_shape) != header["observation_shape"]:
            raise DataError(f"demo file {path}: header and arrays disagree on the observation shape; {remedy}")
        return demo_set


_HEADER = {"task": str, "observation_shape": list, "bad": int, "good": int, "unseen": list, "trajectories": list}
_TRAJECTORY_HEADER = {"checkpoint": int, "episode": int, "seed": int, "terminated": bool, "label": str}


def _type_name(kind: type) -> str:
    return {str: "a string", int: "an integer", bool: "true or false", list: "a list"}[kind]


def _is(value: Any, kind: type) -> bool:
    return isinstance(value, kind) and (kind is bool or not isinstance(value, bool))


def _check_header(header: Any, path: Path, remedy: str) -> None:
    """Every header key a reader uses is present and of its type; no trajectory entry has unknown keys."""
    regenerate = f"; {remedy}"
    if not isinstance(header, dict):
        raise DataError(f"demo file {path}: its header is not a mapping{regenerate}")
    for key, kind in _HEADER.items():
        if key not in header:
            raise DataError(f"demo file {path}: its header has no {key!r}{regenerate}")
        if not _is(header[key], kind):
            raise DataError(f"demo file {path}: header {key!r} must be {_type_name(kind)}, got {header[key]!r}{regenerate}")
    for key in ("observation_shape", "unseen"):
        if not all(_is(v, int) for v in header[key]):
            raise DataError(f"demo file {path}: header {key!r} must list integers, got {header[key]!r}{regenerate}")
    for k, info in enumerate(header["trajectories"]):
        if not isinstance(info, dict) or set(info) != set(_TRAJECTORY_HEADER):
            keys = sorted(info) if isinstance(info, dict) else info
            raise DataError(f"demo file {path}: trajectory {k}'s header has keys {keys}, expected "
                            f"{sorted(_TRAJECTORY_HEADER)}{regenerate}")
        for key, kind in _TRAJECTORY_HEADER.items():
            if not _is(info[key], kind):
                raise DataError(f"demo file {path}: trajectory {k}'s {key!r} must be {_type_name(kind)}, "
                                f"got {info[key]!r}{regenerate}")
