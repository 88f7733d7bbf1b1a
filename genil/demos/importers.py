"""Demo sets from outside: a folder of per-episode ``.npz`` files or a local Minari dataset.

``import_demos`` reads, validates and stores trajectories a user already has
as an ordinary demo set (:meth:`genil.core.data.DemoSet.save`) under
``<cache>/demos/<task>/imported/<name>/`` (``demos.npz`` + ``summary.json``);
``run``/``grid --demos <name>`` then learn from it instead of training a
demonstrator. Everything is validated before anything is written, so a
malformed import changes nothing stored.

A folder holds one ``.npz`` per episode with arrays ``observations``
``(T, *obs_shape)``, ``actions`` ``(T, *act_shape)`` and ``rewards`` ``(T,)``
(true per-step rewards), plus ``manifest.json``::

    {"task": "halfcheetah",                       # optional; must match --task
     "episodes": [{"file": "a.npz", "role": "bad", "checkpoint": 8, "episode": 0}, ...]}

``role`` is ``bad``, ``good`` or ``unseen``; ``checkpoint`` (default -1),
``episode`` (default: the entry's position) and ``terminated`` (default false)
are optional. A Minari dataset (``minari:<dataset id>``) is read from the local
Minari data path (``$MINARI_DATASETS_PATH``, default ``~/.minari/datasets``);
the user names its two demos with ``bad_episode``/``good_episode`` (episode
ids) and every other episode is unseen.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import re
import zipfile
from pathlib import Path
from typing import Any

import numpy as np

from genil.core.data import DemoSet, Trajectory
from genil.core.tasks import Task, get_task
from genil.demos.training import summarise
from genil.infra.errors import DataError, GenilError
from genil.infra.store import file_sha256, write_json

MINARI_PREFIX = "minari:"
MANIFEST = "manifest.json"
DEMOS_FILE = "demos.npz"
ROLES = ("bad", "good", "unseen")
MIN_UNSEEN = 3
ENTRY_FIELDS = {"file", "role", "checkpoint", "episode", "terminated"}
MANIFEST_FIELDS = {"task", "episodes", "description"}
INT64_MAX = 2**63 - 1
INTEGER_RANGES = {"checkpoint": (-1, INT64_MAX), "episode": (0, INT64_MAX)}
"""Manifest integers and their ranges: -1 is an unknown checkpoint; both go to int64 columns of the tidy tables."""
NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]{0,63}")
MANIFEST_EXAMPLE = '{"episodes": [{"file": "ep0.npz", "role": "bad"}, {"file": "ep1.npz", "role": "good"}, ...]}'

Labelled = list[tuple[str, Trajectory]]


def check_name(name: str) -> None:
    if not NAME.fullmatch(name):
        raise DataError(f"demo set name {name!r} is not allowed; use letters, digits, '.', '_' or '-' (at most 64)")


def imported_dir(cache_dir: Path, task: str, name: str) -> Path:
    return Path(cache_dir) / "demos" / task / "imported" / name


def imported_names(cache_dir: Path, task: str) -> list[str]:
    root = Path(cache_dir) / "demos" / task / "imported"
    return sorted(p.parent.name for p in root.glob(f"*/{DEMOS_FILE}"))


def load_imported_demos(cache_dir: Path, task: str, name: str) -> DemoSet:
    """The set stored by :func:`import_demos`; ``metadata["sha256"]`` is its file's sha256 (runs key on it)."""
    check_name(name)
    path = imported_dir(cache_dir, task, name) / DEMOS_FILE
    if not path.is_file():
        names = ", ".join(imported_names(cache_dir, task)) or "none"
        raise DataError(
            f"no imported demo set {name!r} for task {task} in {Path(cache_dir) / 'demos' / task / 'imported'} "
            f"(imported sets of {task}: {names}); import it with "
            f"`python -m genil demos import --task {task} --from PATH --name {name}`"
        )
    remedy = f"import it again with `python -m genil demos import --task {task} --from PATH --name {name} --replace`"
    demo_set = DemoSet.load(path, remedy=remedy)
    spec = get_task(task)
    demo_set.check_task(spec.name, spec.observation_shape, str(path))
    return dataclasses.replace(demo_set, metadata={**demo_set.metadata, "sha256": file_sha256(path)})


def import_demos(task_name: str, source: str, name: str, cache_dir: Path, *, bad_episode: int | None = None,
                 good_episode: int | None = None, replace: bool = False) -> tuple[DemoSet, Path]:
    """Validate the trajectories at ``source`` and store them as demo set ``name``; returns it and its path."""
    check_name(name)
    task = get_task(task_name)
    directory = imported_dir(cache_dir, task.name, name)
    if (directory / DEMOS_FILE).exists() and not replace:
        raise DataError(f"imported demo set {name!r} of {task.name} already exists in {directory}; "
                        "choose another --name, or pass --replace to overwrite it")
    if source.startswith(MINARI_PREFIX):
        dataset_id = source[len(MINARI_PREFIX):]
        labelled, metadata = read_minari(dataset_id, task, bad_episode, good_episode)
    else:
        if bad_episode is not None or good_episode is not None:
            raise DataError("--bad-episode/--good-episode pick the demos of a Minari dataset; "
                            f"for a folder, give each file its role in its {MANIFEST}")
        labelled, metadata = read_npz_folder(Path(source), task)
    demo_set = assemble(task, labelled, {"imported": {"name": name, **metadata}})
    demo_set.save(directory / DEMOS_FILE)
    write_json(directory / "summary.json", summarise(demo_set))
    return demo_set, directory / DEMOS_FILE


def make_trajectory(observations: Any, actions: Any, rewards: Any, label: str, **info: Any) -> Trajectory:
    """A validated :class:`Trajectory`; float observations become float32, rewards float64 (as recorded demos)."""
    arrays = {"observations": observations, "actions": actions, "rewards": rewards}
    for key, value in arrays.items():
        real = isinstance(value, np.ndarray) and (np.issubdtype(value.dtype, np.integer)
                                                  or np.issubdtype(value.dtype, np.floating))
        if not real:
            kind = f"an array of dtype {value.dtype}" if isinstance(value, np.ndarray) else type(value).__name__
            raise DataError(f"{label}: {key} must be a real numeric (integer or float) array, got {kind}")
        if value.ndim == 0:
            raise DataError(f"{label}: {key} is a scalar; it must have one entry per step")
    if rewards.ndim != 1:
        raise DataError(f"{label}: rewards have shape {rewards.shape}; they must be (T,), one true reward per step")
    if np.issubdtype(actions.dtype, np.floating) and not np.isfinite(actions).all():
        raise DataError(f"{label} has a NaN or infinite action; re-record it or drop the trajectory")
    if np.issubdtype(observations.dtype, np.floating):
        too_large = np.isfinite(observations) & (np.abs(observations) > np.finfo(np.float32).max)
        if too_large.any():
            step = int(np.argwhere(too_large.reshape(len(observations), -1))[0, 0])
            raise DataError(f"{label} has an observation at step {step} beyond float32's range (|x| > 3.4e38), which "
                            "the demo format stores; rescale the observations or drop the trajectory")
        observations = observations.astype(np.float32)
    return Trajectory(observations=observations, actions=actions, rewards=rewards.astype(np.float64), label=label, **info)


def _content_digest(trajectory: Trajectory) -> str:
    """sha256 of a trajectory's arrays (shapes, dtypes and bytes): equal for two copies of one episode."""
    digest = hashlib.sha256()
    for array in (trajectory.observations, trajectory.actions, trajectory.rewards):
        digest.update(f"{array.dtype.str}{array.shape}".encode())
        digest.update(np.ascontiguousarray(array).tobytes())
    return digest.hexdigest()


def assemble(task: Task, labelled: Labelled, metadata: dict) -> DemoSet:
    """Check roles, shapes against ``task`` and bad < good; order the set bad, good, unseen."""
    by_role = {role: [t for r, t in labelled if r == role] for role in ROLES}
    if len(by_role["bad"]) != 1 or len(by_role["good"]) != 1 or len(by_role["unseen"]) < MIN_UNSEEN:
        counts = ", ".join(f"{len(by_role[r])} {r}" for r in ROLES)
        raise DataError(f"an imported demo set needs exactly 1 bad, 1 good and at least {MIN_UNSEEN} unseen "
                        f"trajectories; got {counts}: fix the roles")
    observation_shape = tuple(task.observation_shape)
    env = task.make_env()
    action_shape = tuple(env.action_space.shape)
    env.close()
    seen: dict[tuple[int, int], str] = {}
    contents: dict[str, str] = {}
    for _, t in labelled:
        if tuple(t.observations.shape[1:]) != observation_shape:
            raise DataError(f"{t.label} has observations of shape {tuple(t.observations.shape[1:])}, but task "
                            f"{task.name!r} ({task.env_id}) produces {observation_shape}; import it with the --task "
                            "it was recorded on")
        if tuple(t.actions.shape[1:]) != action_shape:
            raise DataError(f"{t.label} has actions of shape {tuple(t.actions.shape[1:])}, but task {task.name!r} "
                            f"takes {action_shape}; store one action per step as the environment takes it")
        other = seen.setdefault((t.checkpoint, t.episode), t.label)
        if other != t.label:
            raise DataError(f"{t.label} and {other} both have checkpoint {t.checkpoint} episode {t.episode}; "
                            "give each trajectory its own (checkpoint, episode)")
        other = contents.setdefault(_content_digest(t), t.label)
        if other != t.label:
            raise DataError(f"{t.label} and {other} hold the same episode (identical observations, actions and "
                            "rewards); copies would be scored as different trajectories, so list it once")
    bad, good = by_role["bad"][0], by_role["good"][0]
    if not bad.episode_return < good.episode_return:
        raise DataError(f"the bad demo {bad.label} has true return {bad.episode_return:.1f}, not below the good demo "
                        f"{good.label}'s {good.episode_return:.1f}; swap their roles or choose other demos")
    trajectories = (bad, good, *by_role["unseen"])
    return DemoSet(task=task.name, trajectories=trajectories, bad=0, good=1,
                   unseen=tuple(range(2, len(trajectories))), metadata=metadata)


def _entries(folder: Path, task: Task) -> list[dict]:
    path = folder / MANIFEST
    if not path.is_file():
        raise DataError(f"{folder} has no {MANIFEST}; add one naming each .npz file's role, e.g. {MANIFEST_EXAMPLE}")
    try:
        manifest = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as error:
        raise DataError(f"{path} is not valid JSON ({error}); write it as e.g. {MANIFEST_EXAMPLE}") from None
    if not isinstance(manifest, dict) or not isinstance(manifest.get("episodes"), list) or not manifest["episodes"]:
        raise DataError(f"{path} must be an object with a non-empty list \"episodes\", e.g. {MANIFEST_EXAMPLE}")
    if unknown := sorted(set(manifest) - MANIFEST_FIELDS):
        raise DataError(f"{path} has unknown key(s) {unknown}; it may have {sorted(MANIFEST_FIELDS)}")
    if manifest.get("task", task.name) != task.name:
        raise DataError(f"{path} says its episodes are of task {manifest['task']!r}, not {task.name!r}; "
                        "pass the matching --task")
    types = {"file": str, "role": str, "checkpoint": int, "episode": int, "terminated": bool}
    for k, entry in enumerate(manifest["episodes"]):
        where = f"{path} episode {k}"
        if not isinstance(entry, dict) or "file" not in entry or "role" not in entry:
            raise DataError(f"{where} must be an object with \"file\" and \"role\", e.g. {{\"file\": \"ep0.npz\", \"role\": \"bad\"}}")
        if unknown := sorted(set(entry) - ENTRY_FIELDS):
            raise DataError(f"{where} has unknown key(s) {unknown}; it may have {sorted(ENTRY_FIELDS)}")
        for key, value in entry.items():
            # bool is an int subclass: a checkpoint of true is a typo, not 1.
            if not isinstance(value, types[key]) or (types[key] is int and isinstance(value, bool)):
                raise DataError(f"{where}: {key} must be a {types[key].__name__}, got {value!r}")
            if key in INTEGER_RANGES and not INTEGER_RANGES[key][0] <= value <= INTEGER_RANGES[key][1]:
                low, high = INTEGER_RANGES[key]
                raise DataError(f"{where}: {key} {value} is out of range; it must be an integer in {low}..{high} "
                                "(stored in int64 table columns)")
        if Path(entry["file"]).name != entry["file"] or not (folder / entry["file"]).is_file():
            raise DataError(f"{where}: file {entry['file']!r} is not a file in {folder}; list the folder's own .npz files")
        if entry["role"] not in ROLES:
            raise DataError(f"{where}: role {entry['role']!r} is not one of {', '.join(ROLES)}")
    files = [e["file"] for e in manifest["episodes"]]
    if duplicates := sorted({f for f in files if files.count(f) > 1}):
        raise DataError(f"{path} lists {duplicates} more than once; list each file once")
    if unlisted := sorted({p.name for p in folder.glob("*.npz")} - set(files)):
        raise DataError(f"{folder} has .npz file(s) {unlisted} that {MANIFEST} does not list; "
                        "give each a role or move it out of the folder")
    return manifest["episodes"]


MAX_EPISODE_BYTES = 2 * 2**30
"""The most one imported episode's arrays may unpack to (an Atari episode of 10,000 frame stacks is ~0.3 GiB)."""


def read_npz_folder(folder: Path, task: Task) -> tuple[Labelled, dict]:
    """The folder's episodes with their manifest roles (see the module docstring for the format)."""
    if not folder.is_dir():
        raise DataError(f"{folder} is not a folder; pass a folder of .npz episodes with a {MANIFEST}, "
                        f"or {MINARI_PREFIX}<dataset id>")
    labelled: Labelled = []
    for k, entry in enumerate(_entries(folder, task)):
        path = folder / entry["file"]
        try:
            with np.load(path, allow_pickle=False) as archive:
                if missing := [key for key in ("observations", "actions", "rewards") if key not in archive.files]:
                    raise DataError(f"{path} has no {missing}; each episode file needs observations, actions and rewards")
                unpacked = sum(archive.zip.getinfo(f"{key}.npy").file_size for key in ("observations", "actions", "rewards"))
                if unpacked > MAX_EPISODE_BYTES:
                    raise DataError(f"{path} unpacks to {unpacked / 2**20:,.1f} MiB, more than one episode may hold "
                                    f"({MAX_EPISODE_BYTES / 2**20:,.1f} MiB); split it into episodes, one per file")
                arrays = {key: archive[key] for key in ("observations", "actions", "rewards")}
        except DataError:
            raise
        except MemoryError:
            raise DataError(f"{path} does not fit in this machine's memory; split it into smaller episodes") from None
        except (zipfile.BadZipFile, EOFError, OSError, ValueError) as error:
            raise DataError(f"{path} cannot be read as an .npz ({type(error).__name__}: {error}); "
                            "write it with numpy.savez(observations=..., actions=..., rewards=...)") from None
        info = {"checkpoint": entry.get("checkpoint", -1), "episode": entry.get("episode", k),
                "terminated": entry.get("terminated", False)}
        labelled.append((entry["role"], make_trajectory(**arrays, label=entry["file"], **info)))
    return labelled, {"kind": "npz", "source": str(folder.resolve())}


def read_minari(dataset_id: str, task: Task, bad_episode: int | None, good_episode: int | None) -> tuple[Labelled, dict]:
    """Every episode of a local Minari dataset: ``bad_episode`` and ``good_episode`` are the demos, the rest unseen."""
    try:
        import minari
        from minari.storage.datasets_root_dir import get_dataset_path
    except ImportError:
        raise GenilError("importing a Minari dataset needs the minari package: pip install 'genil-bench[minari]'") from None
    source = f"{MINARI_PREFIX}{dataset_id}"
    try:
        dataset = minari.load_dataset(dataset_id)
    except FileNotFoundError:
        raise DataError(f"Minari dataset {dataset_id!r} is not in the local Minari data path {get_dataset_path()}; "
                        f"download it (`minari download {dataset_id}`) or point MINARI_DATASETS_PATH at its folder") from None
    env_id = dataset.env_spec.id if dataset.env_spec is not None else None
    if env_id is not None and env_id != task.env_id:
        raise DataError(f"{source} was recorded on {env_id}, but task {task.name!r} is {task.env_id}; "
                        "pass the matching --task")
    episodes = list(dataset.iterate_episodes())
    if bad_episode is None or good_episode is None:
        ranked = sorted(episodes, key=lambda e: float(np.sum(e.rewards)))
        listing = ", ".join(f"{e.id}: {float(np.sum(e.rewards)):.1f}" for e in ranked[:12])
        more = f" (and {len(ranked) - 12} more)" if len(ranked) > 12 else ""
        raise DataError(f"{source}: choose its two demos with --bad-episode ID --good-episode ID; the other episodes "
                        f"are unseen. Episode returns, lowest first: {listing}{more}")
    ids = [int(e.id) for e in episodes]
    for flag, value in (("--bad-episode", bad_episode), ("--good-episode", good_episode)):
        if value not in ids:
            raise DataError(f"{source} has no episode {value} ({flag}); its episode ids are {min(ids)}..{max(ids)}")
    if bad_episode == good_episode:
        raise DataError(f"{source}: --bad-episode and --good-episode are both {bad_episode}; choose two episodes")
    roles = {bad_episode: "bad", good_episode: "good"}
    labelled: Labelled = []
    for e in episodes:
        label = f"{source} episode {e.id}"
        if not isinstance(e.observations, np.ndarray) or not isinstance(e.actions, np.ndarray):
            raise DataError(f"{label} has {type(e.observations).__name__} observations; only array (Box or "
                            "Discrete) observations and actions can be imported")
        if len(e.observations) != len(e.actions) + 1:
            raise DataError(f"{label} has {len(e.observations)} observations for {len(e.actions)} actions; "
                            "a Minari episode holds one more observation than actions")
        terminated = bool(e.terminations[-1]) if len(e.terminations) else False
        # Minari keeps the observation after the last step; a demo step is the observation acted on.
        trajectory = make_trajectory(e.observations[:-1], e.actions, np.asarray(e.rewards), label,
                                     episode=int(e.id), terminated=terminated)
        labelled.append((roles.get(int(e.id), "unseen"), trajectory))
    return labelled, {"kind": "minari", "source": source, "env_id": env_id, "minari_version": dataset.minari_version}
