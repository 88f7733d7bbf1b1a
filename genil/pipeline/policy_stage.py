"""The policy stage: PPO on the learned reward (or the BC policy), evaluated on the true return."""

from __future__ import annotations

import time

import numpy as np

from genil.infra.devices import selected_device
from genil.infra.progress import Log
from genil.infra.provenance import hardware
from genil.infra.seeding import derive_seed
from genil.infra.store import write_json
from genil.methods.base import Learned, LearnedPolicy, LearnedReward
from genil.pipeline.rl import evaluate, train_policy
from genil.pipeline.run_spec import RunContext
from genil.pipeline.stages import read_policy_record, usable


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
        if isinstance(learned, LearnedPolicy):
            act = learned.policy.act
        else:
            seed = derive_seed("ppo", spec.task, spec.method, spec.seed, trial)
            reward_fn = learned.model.to(selected_device()).member_rewards if isinstance(learned, LearnedReward) else None
            trained = train_policy(task, config.policy, seed, log, reward_fn=reward_fn)
            trained.save(directory, trial)
            act = trained.act(deterministic)
        evaluation = evaluate(
            task,
            act,
            config.policy.eval_episodes,
            derive_seed("evaluate", spec.task, spec.seed, trial),
            config.policy.max_episode_steps,
        )
        record = {
            "trial": trial,
            "returns": evaluation.returns.tolist(),
            "lengths": evaluation.lengths.tolist(),
            "seconds": round(time.perf_counter() - started, 2),
            "hardware": hardware(selected_device()),
        }
        write_json(path, record)
        log(f"{spec.label()}: model {trial}: true return {np.mean(evaluation.returns):.1f} ± {np.std(evaluation.returns):.1f}")
        results.append(record)
    return results
