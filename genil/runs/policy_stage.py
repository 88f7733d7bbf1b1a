"""The policy stage: PPO on the learned reward (or the BC policy), evaluated on the true return.

A trained-and-evaluated PPO model is also cached by the content of everything it depends on (task,
policy config, PPO and evaluation seeds, device and the reward: the true one, or the reward net's
parameters), under ``<cache>/ppo/<task>/<key>/``. Runs whose PPO inputs are identical therefore train
it once: the calibration rows (``oracle`` reads no demos; ``random_reward``'s net depends on the seed
only) of one seed on twenty demonstrators are one PPO run each, copied into every run directory. A
learned reward differs from demonstrator to demonstrator, so its runs share nothing.
"""

from __future__ import annotations

import hashlib
import shutil
import time
from pathlib import Path

import numpy as np

from genil.configuration.config import key_data, to_dict
from genil.infra.devices import selected_device
from genil.infra.progress import Log
from genil.infra.provenance import hardware
from genil.infra.seeding import derive_seed
from genil.infra.store import atomic_write, content_hash, locked, write_json
from genil.methods.base import Learned, LearnedPolicy, LearnedReward
from genil.rl.policy_training import evaluate, train_policy
from genil.runs.run_spec import RunContext, shared_ppo_directory
from genil.runs.stages import read_policy_record, usable

PPO_FILES = ("curve_{}.json", "vecnormalize_{}.pkl", "ppo_{}.zip", "policy_{}.json")
"""A PPO model's files in a run directory, the record (written last) last."""


def ppo_key(run: RunContext, learned: Learned, seed: int, eval_seed: int) -> str:
    """Content key of one PPO model's training and evaluation inputs."""
    reward = "true reward"
    if isinstance(learned, LearnedReward):
        digest = hashlib.sha256(repr((learned.model.kind, learned.model.obs_shape, learned.model.mask is None)).encode())
        if learned.model.mask is not None:
            digest.update(np.ascontiguousarray(learned.model.mask).tobytes())
        for name, tensor in learned.model.state_dict().items():
            digest.update(name.encode())
            digest.update(tensor.detach().cpu().contiguous().numpy().tobytes())
        reward = digest.hexdigest()
    return content_hash({"task": to_dict(run.task), "policy": key_data(run.config.policy),
                         "reward_config": key_data(run.config.reward), "reward": reward, "seed": seed,
                         "eval_seed": eval_seed, "device": selected_device()})


def _copy_model(source: Path, target: Path, trial: int, source_trial: int) -> bool:
    """Copy one model's files from run-like directory ``source`` to ``target``; whether ``source`` had them."""
    if not (source / PPO_FILES[-1].format(source_trial)).is_file():
        return False
    for pattern in PPO_FILES:
        origin = source / pattern.format(source_trial)
        if origin.is_file():
            atomic_write(target / pattern.format(trial), lambda tmp, origin=origin: shutil.copyfile(origin, tmp))
    return True


def policy_stage(run: RunContext, learned: Learned, log: Log) -> list[dict]:
    """True-return evaluation of PPO on the learned reward (``n_models`` models), or of the BC policy."""
    spec, config, task, directory = run.spec, run.config, run.task, run.directory
    n_models = 1 if isinstance(learned, LearnedPolicy) else config.policy.n_models
    deterministic = task.domain == "mujoco"
    results = []
    for trial in range(n_models):
        path = directory / f"policy_{trial}.json"
        cached = usable(read_policy_record(path, trial), log, spec.label())
        if cached is not None:
            results.append(cached)
            continue
        started = time.perf_counter()
        eval_seed = derive_seed("evaluate", spec.task, spec.seed, trial)
        shared, level = None, None
        if isinstance(learned, LearnedPolicy):
            act = learned.policy.act
        else:
            seed = derive_seed("ppo", spec.task, spec.method, spec.seed, trial)
            shared = shared_ppo_directory(directory, task.name, ppo_key(run, learned, seed, eval_seed))
            with locked(shared):
                if _copy_model(shared, directory, trial, 0):
                    record = read_policy_record(path, trial)
                    log(f"{spec.label()}: model {trial}: the same PPO inputs were trained and evaluated before "
                        f"({shared}); copied, true return {np.mean(record['returns']):.1f}")
                    results.append(record)
                    continue
            reward_fn = learned.model.to(selected_device()).member_rewards if isinstance(learned, LearnedReward) else None
            trained = train_policy(task, config.policy, seed, log, reward_fn=reward_fn)
            trained.save(directory, trial)
            act = trained.act(deterministic)
            level = trained.late_reward_per_step()
        evaluation = evaluate(task, act, config.policy.eval_episodes, eval_seed, config.policy.max_episode_steps)
        record = {
            "trial": trial,
            "returns": evaluation.returns.tolist(),
            "lengths": evaluation.lengths.tolist(),
            "seconds": round(time.perf_counter() - started, 2),
            "hardware": hardware(selected_device()),
        }
        if level is not None:
            record["ppo_reward_per_step"] = level
        write_json(path, record)
        if shared is not None:
            with locked(shared):
                _copy_model(directory, shared, 0, trial)
        log(f"{spec.label()}: model {trial}: true return {np.mean(evaluation.returns):.1f} ± {np.std(evaluation.returns):.1f}")
        results.append(record)
    return results
