"""A cached demo set written out in the import format: the inverse of ``demos import``.

``python -m genil demos export --task T --demo-seed D --preset P --to DIR`` writes demonstrator
``D``'s demo set of preset ``P`` (as cached by ``python -m genil demos`` or a run) to the folder
``DIR``: one ``.npz`` per trajectory (``observations``, ``actions``, ``rewards``, the arrays as
stored) and a ``manifest.json`` naming each file's role, checkpoint, episode and whether it
terminated (see :mod:`genil.demos.importers`). ``demos import --from DIR`` on any machine then stores the
same arrays, so runs there learn from the exact demos behind the exporting machine's rows
(demonstrators retrained on another CPU differ; see docs/reproducibility.md, "What reproduces where").

Only a cached set is exported: training a missing demonstrator here would export this machine's
demonstrator under the preset's name, which is not what a shared set promises. The folder must be
new or empty; it is written whole in a temporary folder beside it, then renamed.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from pathlib import Path

import numpy as np

from genil.configuration.config import ExperimentConfig
from genil.core.data import DemoSet, Trajectory
from genil.core.tasks import get_task
from genil.demos.importers import MANIFEST
from genil.demos.training import demos_dir, demos_key
from genil.infra.errors import DataError
from genil.infra.provenance import HARDWARE_COLUMNS, UNRECORDED


def _role(demo_set: DemoSet, index: int) -> str:
    return "bad" if index == demo_set.bad else "good" if index == demo_set.good else "unseen"


def _file_name(role: str, trajectory: Trajectory) -> str:
    return f"{role}_checkpoint{trajectory.checkpoint}_episode{trajectory.episode}.npz"


def cached_demo_set(config: ExperimentConfig, cache_dir: Path, demonstrator: int) -> DemoSet:
    """Demonstrator ``demonstrator``'s cached demo set for ``config``; DataError naming the command when absent."""
    task = get_task(config.task)
    path = demos_dir(cache_dir, task, config.demos, demonstrator) / "demos.npz"
    if not path.is_file():
        raise DataError(
            f"demonstrator {demonstrator} of {config.task} at preset {config.preset!r} is not in the cache ({path}); "
            f"make it first with `python -m genil demos --task {config.task} --demo-seeds {demonstrator} --preset "
            f"{config.preset}` (a demonstrator trained on another machine's CPU has other arrays than the one "
            "behind its committed rows), or point --cache-dir at the cache that holds it"
        )
    demo_set = DemoSet.load(path)
    demo_set.check_task(task.name, task.observation_shape, str(path))
    return demo_set


def export_demos(config: ExperimentConfig, cache_dir: Path, demonstrator: int, to: Path) -> Path:
    """Write the cached demo set of ``(config, demonstrator)`` to the new folder ``to``; returns its manifest."""
    to = Path(to)
    if to.exists() and (not to.is_dir() or any(to.iterdir())):
        raise DataError(f"{to} exists and is not an empty folder; give --to a new folder (nothing was written)")
    demo_set = cached_demo_set(config, cache_dir, demonstrator)
    key = demos_key(get_task(config.task), config.demos, demonstrator)
    made_on = demo_set.metadata.get("hardware")
    where = " / ".join(made_on.get(c, UNRECORDED) for c in HARDWARE_COLUMNS) if isinstance(made_on, dict) else UNRECORDED
    order = [demo_set.bad, demo_set.good, *demo_set.unseen]
    to.parent.mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(prefix=f".{to.name}.", dir=to.parent))
    os.chmod(staging, 0o755)  # mkdtemp's 0700 would keep the shared folder from others
    try:
        episodes = []
        for index in order:
            trajectory, role = demo_set.trajectories[index], _role(demo_set, index)
            name = _file_name(role, trajectory)
            np.savez(staging / name, observations=trajectory.observations, actions=trajectory.actions,
                     rewards=trajectory.rewards)
            episodes.append({"file": name, "role": role, "checkpoint": trajectory.checkpoint,
                             "episode": trajectory.episode, "terminated": bool(trajectory.terminated)})
        manifest = {"task": config.task, "episodes": episodes,
                    "description": f"{config.task} demonstrator {demonstrator} of preset {config.preset} "
                                   f"(demos key {key}; CPU / torch / device: {where}), written by `python -m genil demos export`"}
        (staging / MANIFEST).write_text(json.dumps(manifest, indent=1) + "\n")
        if to.exists():
            to.rmdir()  # empty, checked above
        staging.rename(to)
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise
    return to / MANIFEST
