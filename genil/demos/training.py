"""Demonstrators: PPO on the true reward, checkpointed, and the trajectories recorded from them.

A demonstrator is identified by (task, demo config, demonstrator seed).
``load_or_create_demos`` trains it once with SB3 PPO (built, and its
checkpoints rolled out, by :mod:`genil.rl.ppo`), saving every
checkpoint (counted in PPO updates; with ``demos.normalize`` also the
``VecNormalize`` statistics of that moment), then rolls the checkpoints the
config names out with the *stochastic* policy (a deterministic rollout of an
untrained HalfCheetah policy stands still and outscores early checkpoints).
The bad and good checkpoints give one episode each: the two demonstrations.
The other checkpoints give ``episodes_per_checkpoint`` unseen trajectories
each, worse than, between and better than the demos, for evaluation only.
Recorded observations are the raw environment's, never normalised ones.

Everything is cached under ``<cache>/demos/<task>/<key>/`` keyed by the demo
config, the demonstrator seed and :data:`DEMOS_CODE_VERSION`; a finished set
is never retrained, and a killed demonstrator resumes at its last saved
checkpoint with the same result as an uninterrupted one (see
:func:`train_demonstrator`).
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from pathlib import Path

from genil.configuration.config import DemoConfig, ExperimentConfig, key_data, to_dict
from genil.core.data import DemoSet, Trajectory
from genil.core.tasks import Task, get_task
from genil.demos.demonstrator_table import room_ratio
from genil.infra.devices import selected_device
from genil.infra.errors import DataError
from genil.infra.progress import Log, Progress, make_log
from genil.infra.provenance import hardware
from genil.infra.seeding import derive_seed
from genil.infra.store import atomic_write, content_hash, locked, write_json
from genil.infra.workers import WorkerPool, in_worker, stoppable
from genil.rl.ppo import make_ppo, ppo_class, ppo_device
from genil.rl.rollouts import record_episodes

DEMOS_CODE_VERSION = 2


NOT_IN_KEY = ("n_demonstrators", "min_room_above_good", "misordered")
"""Demo-config fields that do not change what one demonstrator is (how many there are, how its report warns)."""


def demos_key(task: Task, config: DemoConfig, demonstrator: int) -> str:
    demos = {k: v for k, v in key_data(config).items() if k not in NOT_IN_KEY}
    return content_hash({"task": task.name, "task_spec": to_dict(task), "demos": demos, "demonstrator": demonstrator,
                         "code": DEMOS_CODE_VERSION})


def demos_dir(cache_dir: Path, task: Task, config: DemoConfig, demonstrator: int) -> Path:
    return Path(cache_dir) / "demos" / task.name / demos_key(task, config, demonstrator)


def checkpoint_path(directory: Path, update: int) -> Path:
    return Path(directory) / "checkpoints" / f"update_{update:06d}.zip"


def normalizer_path(directory: Path, update: int) -> Path:
    """The ``VecNormalize`` statistics saved with checkpoint ``update`` (``demos.normalize`` only)."""
    return Path(directory) / "checkpoints" / f"update_{update:06d}.vecnormalize.pkl"


def train_demonstrator(task: Task, config: DemoConfig, demonstrator: int, directory: Path, log: Log) -> int | None:
    """Train PPO on the true reward, saving every checkpoint; after a kill, resume at the last one saved.

    Training runs in segments of ``checkpoint_every`` updates. Each segment
    starts the same way whether it follows the previous one in memory or a
    checkpoint loaded from disk: the random streams are re-seeded from
    (task, demonstrator, update) and the envs reset. So a resumed demonstrator
    is identical to an uninterrupted one (tested). A checkpoint counts as saved
    when its model file exists; its ``VecNormalize`` statistics are written first.
    Returns the update training resumed from (None when it started at 0 or was cached).
    """
    from stable_baselines3.common.vec_env import VecNormalize

    saved = [c for c in config.checkpoints if checkpoint_path(directory, c).is_file()]
    if saved and saved[-1] == config.checkpoints[-1]:
        log(f"demos {task.name}/demonstrator {demonstrator}: all {len(saved)} checkpoints cached")
        return None
    start = saved[-1] if saved else 0
    seed = derive_seed("demonstrator", task.name, demonstrator)
    venv = task.make_vec_env(config.n_envs, seed, training=True, max_episode_steps=config.max_episode_steps)
    if config.normalize:
        venv = (VecNormalize.load(str(normalizer_path(directory, start)), venv) if start
                else VecNormalize(venv, norm_obs=True, norm_reward=True, gamma=config.ppo.gamma))
    model = (ppo_class(config.ppo).load(checkpoint_path(directory, start), env=venv, device=ppo_device(config.ppo))
             if start
             else make_ppo(task, venv, config.ppo, seed))

    def save(update: int) -> None:
        if config.normalize:
            atomic_write(normalizer_path(directory, update), lambda tmp: venv.save(str(tmp)))
        atomic_write(checkpoint_path(directory, update), lambda tmp: model.save(tmp))

    remaining = config.updates - start
    resumed = f", resumed after update {start}" if start else ""
    log(f"demos {task.name}/demonstrator {demonstrator}: training PPO for {remaining} updates "
        f"({remaining * config.steps_per_update:,} steps{resumed})")
    started = time.perf_counter()
    if not start:
        save(0)
    progress = Progress(f"demonstrator {task.name}/{demonstrator}", remaining, log, unit="updates",
                        steps_per_unit=config.steps_per_update)
    for segment_start in range(start, config.updates, config.checkpoint_every):
        model.set_random_seed(derive_seed("demonstrator", task.name, demonstrator, segment_start))
        model.learn(total_timesteps=config.checkpoint_every * config.steps_per_update, reset_num_timesteps=True)
        save(segment_start + config.checkpoint_every)
        progress.update(segment_start + config.checkpoint_every - start)
    venv.close()
    log(f"demos {task.name}/demonstrator {demonstrator}: trained in {time.perf_counter() - started:.0f}s")
    return start or None


def record_checkpoint(task: Task, directory: Path, checkpoint: int, n_episodes: int, seed: int,
                      max_episode_steps: int | None) -> list[Trajectory]:
    """Stochastic-policy episodes of one saved checkpoint on the true reward, raw observations recorded.

    With saved ``VecNormalize`` statistics the policy acts on observations
    normalised by them, frozen as they were at that checkpoint.
    """
    from stable_baselines3 import PPO
    from stable_baselines3.common.vec_env import VecNormalize

    model = PPO.load(checkpoint_path(directory, checkpoint), device=selected_device())
    venv = task.make_vec_env(1, seed, max_episode_steps=max_episode_steps)
    normalize = lambda obs: obs  # noqa: E731
    if normalizer_path(directory, checkpoint).is_file():
        statistics = VecNormalize.load(str(normalizer_path(directory, checkpoint)), venv)
        statistics.training = False
        normalize = statistics.normalize_obs
    try:
        return record_episodes(
            venv,
            lambda obs: model.predict(normalize(obs), deterministic=False)[0],
            n_episodes,
            checkpoint=checkpoint,
            seed=seed,
            label=f"checkpoint {checkpoint}",
        )
    finally:
        venv.close()


def load_or_create_demos(config: ExperimentConfig, cache_dir: Path, log: Log, demonstrator: int = 0, *,
                         check: bool = True) -> tuple[DemoSet, Path]:
    """Demonstrator ``demonstrator``'s demo set for this config: from the cache, or trained and recorded now.

    Holds a lock on the cache entry, so concurrent processes on one host train
    a demonstrator once and the others wait for it. With ``check``, raises
    :class:`DataError` when the bad and good demos do not order as bad < good
    (see :func:`check_order`); a set that fails is still cached, for the report.
    """
    directory = demos_dir(cache_dir, get_task(config.task), config.demos, demonstrator)
    with locked(directory):
        demo_set, path = _load_or_create_demos(config, demonstrator, directory, log)
    if check:
        check_order(demo_set, config.demos, log, demonstrator)
    return demo_set, path


def _load_or_create_demos(config: ExperimentConfig, demonstrator: int, directory: Path, log: Log) -> tuple[DemoSet, Path]:
    task = get_task(config.task)
    demo_config = config.demos
    path = directory / "demos.npz"
    if path.exists() and not path.is_file():  # before the training, whose result could not be saved there
        raise DataError(f"the cached demo file {path} is a directory; move it away (or delete it) and rerun")
    if path.is_file():
        try:
            demo_set = DemoSet.load(path)
            demo_set.check_task(task.name, task.observation_shape, str(path))
            log(f"demos {task.name}/demonstrator {demonstrator}: cached at {path}")
            return demo_set, path
        except DataError as error:
            # A corrupt cache entry is moved aside, never silently trusted or deleted.
            aside = path.with_suffix(f".corrupt-{int(time.time())}.npz")
            path.rename(aside)
            log(f"demos {task.name}: {error}; moved it to {aside.name} and recording again")
    started = time.perf_counter()
    resumed_from = train_demonstrator(task, demo_config, demonstrator, directory, log)
    episodes = {demo_config.bad_checkpoint: 1, demo_config.good_checkpoint: 1}
    episodes.update({c: demo_config.episodes_per_checkpoint for c in demo_config.unseen_checkpoints})
    recorded: dict[int, list[Trajectory]] = {}
    for checkpoint, n_episodes in sorted(episodes.items()):
        seed = derive_seed("rollout", task.name, demonstrator, checkpoint)
        recorded[checkpoint] = record_checkpoint(task, directory, checkpoint, n_episodes, seed, demo_config.max_episode_steps)
        returns = ", ".join(f"{t.episode_return:.1f}" for t in recorded[checkpoint])
        log(f"demos {task.name}/demonstrator {demonstrator}: checkpoint {checkpoint}: {n_episodes} episode(s), return {returns}")
    trajectories = [recorded[demo_config.bad_checkpoint][0], recorded[demo_config.good_checkpoint][0]]
    for checkpoint in demo_config.unseen_checkpoints:
        trajectories.extend(recorded[checkpoint])
    demo_set = DemoSet(
        task=task.name,
        trajectories=tuple(trajectories),
        bad=0,
        good=1,
        unseen=tuple(range(2, len(trajectories))),
        metadata={
            "demos_config": to_dict(demo_config),
            "demonstrator": demonstrator,
            "key": demos_key(task, demo_config, demonstrator),
            "code_version": DEMOS_CODE_VERSION,
            "resumed_from": resumed_from,
            "hardware": hardware(selected_device()),  # where it was recorded: demonstrators differ across CPUs
            "seconds": round(time.perf_counter() - started, 1),
        },
    )
    demo_set.save(path)
    write_json(directory / "summary.json", summarise(demo_set))
    log(f"demos {task.name}/demonstrator {demonstrator}: saved {len(trajectories)} trajectories to {path}")
    return demo_set, path


def room_above_good(demo_set: DemoSet) -> float:
    """:func:`genil.demos.demonstrator_table.room_ratio` of ``demo_set``'s best unseen trajectory and its good demo."""
    return room_ratio(max(t.episode_return for t in demo_set.unseen_trajectories),
                      demo_set.trajectories[demo_set.good].episode_return)


def check_order(demo_set: DemoSet, config: DemoConfig, log: Log, demonstrator: int) -> None:
    """Refuse demos that do not order as bad < good (or only warn, ``demos.misordered=warn``);
    warn when the room above the good demo is below ``demos.min_room_above_good``."""
    bad = demo_set.trajectories[demo_set.bad].episode_return
    good = demo_set.trajectories[demo_set.good].episode_return
    who = f"{demo_set.task} demonstrator {demonstrator}"
    if not bad < good:
        message = (f"{who}: the bad demo's true return {bad:.1f} is not below the good demo's {good:.1f} "
                   f"(good / bad = {good / bad if bad else float('nan'):.2f}), so ranking by checkpoint is wrong here; "
                   "choose other checkpoints (--set demos.bad_checkpoint=... demos.good_checkpoint=...), train longer "
                   "(demos.updates) or use other demonstrator seeds (--demo-seeds)")
        if config.misordered == "error":
            raise DataError(message)
        log(f"warning: {message}")
    room = room_above_good(demo_set)
    if not room >= config.min_room_above_good:
        log(f"warning: {who}: best unseen / good demo true return = {room:.2f}, below demos.min_room_above_good = "
            f"{config.min_room_above_good}; the unseen set hardly tests extrapolation above the good demo "
            "(train longer, or take the good demo from an earlier checkpoint)")


def summarise(demo_set: DemoSet) -> dict:
    """Returns and lengths per role and the room above the good demo, for the log and ``summary.json``."""

    def describe(index: int) -> dict:
        t = demo_set.trajectories[index]
        return {"checkpoint": t.checkpoint, "episode": t.episode, "return": t.episode_return, "length": len(t)}

    return {
        "task": demo_set.task,
        "bad": describe(demo_set.bad),
        "good": describe(demo_set.good),
        "unseen": [describe(i) for i in demo_set.unseen],
        "room_above_good": room_above_good(demo_set),
    }


def _make_demos(config: ExperimentConfig, demonstrator: int, cache_dir: Path, quiet: bool, check: bool) -> DemoSet:
    return load_or_create_demos(config, cache_dir, make_log(quiet=quiet), demonstrator, check=check)[0]


def make_demo_sets(requests: Sequence[tuple[ExperimentConfig, int]], cache_dir: Path, *, jobs: int = 1,
                   torch_threads: int = 1, quiet: bool = False, check: bool = True) -> list[DemoSet]:
    """The demo set of each (config, demonstrator), trained where missing, in ``jobs`` processes; in order."""
    n = len(requests)
    if jobs <= 1 or n <= 1:
        return [_make_demos(config, d, cache_dir, quiet, check) for config, d in requests]
    with WorkerPool(min(jobs, n), torch_threads) as pool, stoppable(pool):
        configs, demonstrators = zip(*requests, strict=True)
        return list(pool.map(in_worker, [_make_demos] * n, configs, demonstrators, [cache_dir] * n, [quiet] * n,
                             [check] * n))
