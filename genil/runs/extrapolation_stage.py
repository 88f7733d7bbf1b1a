"""The extrapolation stage: learned vs true return on the demos and the unseen trajectories, reward probes included."""

from __future__ import annotations

import numpy as np

from genil.core.data import DemoSet
from genil.core.metrics import extrapolation_metrics, normalise_returns
from genil.infra.devices import selected_device
from genil.infra.progress import Log
from genil.infra.provenance import hardware
from genil.infra.store import write_json
from genil.methods.base import Learned, LearnedReward
from genil.rl.probes import probe_results
from genil.runs.run_spec import RunContext
from genil.runs.stages import read_extrapolation, usable


def extrapolation_stage(run: RunContext, learned: Learned, demo_set: DemoSet, log: Log) -> dict | None:
    """Learned vs true return on the demos and the unseen trajectories (reward methods only)."""
    if not isinstance(learned, LearnedReward):
        return None
    cached = usable(read_extrapolation(run.directory / "extrapolation.json"), log, run.spec.label())
    if cached is not None:
        return cached
    roles = [("bad", demo_set.bad), ("good", demo_set.good)] + [("unseen", i) for i in demo_set.unseen]
    per_step = [learned.model.per_step_rewards(demo_set.trajectories[i].observations) for _, i in roles]
    trajectories = [demo_set.trajectories[i] for _, i in roles]
    true = np.array([t.episode_return for t in trajectories])
    predicted = np.array([r.sum() for r in per_step])
    lengths = np.array([len(t) for t in trajectories])
    unseen = np.array([role == "unseen" for role, _ in roles])
    common = int(lengths[unseen].min())
    metrics = extrapolation_metrics(
        true[unseen],
        predicted[unseen],
        lengths[unseen],
        true_common=np.array([t.rewards[:common].sum() for t, u in zip(trajectories, unseen, strict=False) if u]),
        predicted_common=np.array([r[:common].sum() for r, u in zip(per_step, unseen, strict=False) if u]),
        reference_true=true,
        reference_predicted=predicted,
        demo_true=(true[0], true[1]),  # roles[:2] are the bad and good demos
        demo_predicted=(predicted[0], predicted[1]),
    )
    true_norm, predicted_norm = normalise_returns(true, predicted)
    points = [
        {
            "role": role, "checkpoint": t.checkpoint, "episode": t.episode, "length": int(n),
            "true_return": float(tr), "predicted_return": float(pr), "true_norm": float(tn), "predicted_norm": float(pn),
        }
        for (role, _), t, n, tr, pr, tn, pn in zip(roles, trajectories, lengths, true, predicted, true_norm, predicted_norm, strict=False)
    ]
    probe_metrics, probe_points = probe_results(run.task, learned.model.per_step_rewards, demo_set,
                                                run.spec.seed, true, predicted)
    metrics, points = {**metrics, **probe_metrics}, points + probe_points
    result = {"metrics": {k: float(v) for k, v in metrics.items()}, "common_length": common, "points": points,
              "hardware": hardware(selected_device())}
    write_json(run.directory / "extrapolation.json", result)
    return result
