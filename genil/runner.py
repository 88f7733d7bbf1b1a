"""One run = (task, method, demonstrator, seed, preset[, overrides]) through fit, extrapolation and policy stages.

The statistical unit is (demonstrator, seed): the run learns from the two
demos of demonstrator ``demonstrator`` (by default ``seed mod
demos.n_demonstrators``), and every method on that demonstrator sees the
same demos. Each run has a directory in the cache, keyed by the config
sections the method reads, the demo set and the seed::

    <cache>/runs/<preset>/<task>/<method>/demo<demonstrator>-seed<seed>-<key>/
        config.json  command.txt  environment.json  log.txt
        fit.json + reward.pt | policy.pt         (the learned result)
        extrapolation.json                       (metrics + per-trajectory points, reward probes included)
        ppo_<k>.zip + policy_<k>.json            (PPO model k on the learned reward, its true-return evaluation)
        vecnormalize_<k>.pkl                     (its observation statistics, with policy.normalize_observations)
        curve_<k>.json                           (its training episodes: learned and true returns, genil.curves)

Every file is written atomically and each stage's file is written last, so a
killed run resumes at the first missing piece and a finished one is skipped.
Rows then go to the tidy tables in the results directory (see
:mod:`genil.results`).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from genil.arguments import STAGES
from genil.config import ExperimentConfig, resolve_config, to_dict
from genil.curves import CURVE_COLUMNS, CURVE_KEY, CURVES_FILE, IDENTITY, curve_rows
from genil.data import DemoSet
from genil.demos import demos_key, load_or_create_demos
from genil.devices import selected_device
from genil.errors import GenilError, unknown_name
from genil.imports import load_imported_demos
from genil.methods import Learned, LearnedPolicy, LearnedReward, Method, get_method, load_learned
from genil.metrics import extrapolation_metrics, normalise_returns
from genil.probes import probe_results
from genil.progress import Log, make_log
from genil.provenance import HARDWARE_COLUMNS, UNRECORDED, code_version, hardware, record_run
from genil.results import POINT_COLUMNS, POINT_KEY, POINTS_FILE, RUN_COLUMNS, RUN_KEY, check_results, table_path, upsert
from genil.rl import evaluate, train_policy
from genil.seeding import derive_seed, make_rng
from genil.stages import CorruptStage, read_extrapolation, read_fit_report, read_policy_record
from genil.store import content_hash, write_json
from genil.tasks import Task, get_task
from genil.variants import check_variant, register_variant


def check_stage(stage: str) -> None:
    if stage not in STAGES:
        raise GenilError(unknown_name("stage", stage, STAGES))


RUN_CODE_VERSION = 1


@dataclass(frozen=True)
class RunSpec:
    """What identifies one run. ``overrides`` are ``section.field=value`` strings.

    ``demonstrator`` is the demonstrator seed; None means ``seed mod
    demos.n_demonstrators`` (see :meth:`resolved`). ``demos`` names an imported
    demo set (``python -m genil demos import``) used instead of the preset's
    demonstrators; it counts as demonstrator 0.
    """

    task: str
    method: str
    seed: int
    preset: str
    overrides: tuple[str, ...] = ()
    variant: str = "default"
    demonstrator: int | None = None
    demos: str | None = None

    def __post_init__(self) -> None:
        if self.demonstrator is not None and self.demonstrator < 0:
            raise GenilError(f"demonstrator seed {self.demonstrator} of {self.task} is negative; give one >= 0")

    def config(self) -> ExperimentConfig:
        return resolve_config(self.preset, self.task, self.overrides)

    def resolved(self, config: ExperimentConfig) -> RunSpec:
        """This spec with its demonstrator seed filled in from ``config`` when it was left to the default."""
        if self.demonstrator is not None:
            return self
        return replace(self, demonstrator=0 if self.demos else self.seed % config.demos.n_demonstrators)

    def label(self) -> str:
        extra = "" if self.variant == "default" else f" [{self.variant}]"
        demo = "" if self.demonstrator is None else f"demo{self.demonstrator}/"
        return f"{self.task}/{self.method}/{demo}seed{self.seed}/{self.preset}{extra}"


@dataclass
class RunResult:
    spec: RunSpec
    directory: Path
    rows: pd.DataFrame
    points: pd.DataFrame
    cached_stages: list[str] = field(default_factory=list)


def _run_key(spec: RunSpec, config: ExperimentConfig, task: Task, method: Method, imported_sha256: str | None) -> str:
    """The content hash naming a run's cache directory: what its results depend on, nothing else.

    ``spec`` resolved; ``imported_sha256``: the demo file's sha256 when ``spec.demos`` names an imported set.
    """
    if spec.demonstrator is None:
        raise ValueError(f"run {spec.label()}: resolve its demonstrator first (RunSpec.resolved)")
    if spec.demos is not None and imported_sha256 is None:
        raise ValueError(f"run {spec.label()} uses imported demos {spec.demos!r}: pass their sha256")
    demos = (demos_key(task, config.demos, spec.demonstrator) if spec.demos is None
             else {"imported": spec.demos, "sha256": imported_sha256})
    return content_hash(
        {
            "task": spec.task,
            "method": spec.method,
            "seed": spec.seed,
            "demos": demos,
            "sections": {name: to_dict(config.section(name)) for name in method.sections},
            "policy": to_dict(config.policy),
            "code": RUN_CODE_VERSION,
        }
    )


def run_directory(cache_dir: Path, spec: RunSpec, key: str) -> Path:
    """``spec`` must be resolved (:meth:`RunSpec.resolved`): its demonstrator names the directory."""
    if spec.demonstrator is None:
        raise ValueError(f"run {spec.label()}: resolve its demonstrator first (RunSpec.resolved)")
    return Path(cache_dir) / "runs" / spec.preset / spec.task / spec.method / f"demo{spec.demonstrator}-seed{spec.seed}-{key}"


def _usable(read: Any, log: Log, label: str) -> Any | None:
    """A stage file's checked content (:mod:`genil.stages`), or None (logged when corrupt): then the stage reruns."""
    if isinstance(read, CorruptStage):
        log(f"{label}: {read}; running that stage again")
        return None
    return read


def fit_or_load(run: RunContext, demo_set: DemoSet, log: Log) -> tuple[Learned, bool]:
    report = _usable(read_fit_report(run.directory / "fit.json"), log, run.spec.label())
    if report is not None:
        learned = load_learned(run.directory, report)
        if learned is not None:
            return learned, True
        log(f"{run.spec.label()}: the cached fit in {run.directory} is unreadable or incomplete; fitting again")
    spec = run.spec
    demos = demo_set.observations_only() if run.method.observation_only else demo_set.training_view()
    started = time.perf_counter()
    learned = run.method.fit(demos, run.task, run.config, make_rng("fit", spec.task, spec.method, spec.seed), log)
    learned.report["seconds"] = round(time.perf_counter() - started, 2)
    learned.save(run.directory)
    write_json(run.directory / "fit.json", learned.report)
    return learned, False


def extrapolation_stage(run: RunContext, learned: Learned, demo_set: DemoSet, log: Log) -> dict | None:
    """Learned vs true return on the demos and the unseen trajectories (reward methods only)."""
    if not isinstance(learned, LearnedReward):
        return None
    cached = _usable(read_extrapolation(run.directory / "extrapolation.json"), log, run.spec.label())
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


def policy_stage(run: RunContext, learned: Learned, log: Log) -> list[dict]:
    """True-return evaluation of PPO on the learned reward (``n_models`` models), or of the BC policy."""
    spec, config, task, directory = run.spec, run.config, run.task, run.directory
    n_models = 1 if isinstance(learned, LearnedPolicy) else config.policy.n_models
    deterministic = task.domain == "mujoco"
    results = []
    for trial in range(n_models):
        path = directory / f"policy_{trial}.json"
        cached = _usable(read_policy_record(path, trial), log, spec.label())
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


def demo_returns(demo_set: DemoSet, horizon: int | None) -> tuple[float, float]:
    """True returns of the bad and good demos over their first ``horizon`` steps.

    The normalised score compares a policy evaluated over at most ``horizon``
    steps with the demos over the same horizon, never a capped evaluation
    with full-length demos.
    """
    bad, good = demo_set.trajectories[demo_set.bad], demo_set.trajectories[demo_set.good]
    return float(bad.rewards[:horizon].sum()), float(good.rewards[:horizon].sum())


def stage_hardware(record: dict) -> dict[str, str]:
    """The hardware a stage file's numbers were computed on (stage files older than the record: unrecorded)."""
    return record.get("hardware") or dict.fromkeys(HARDWARE_COLUMNS, UNRECORDED)


def tidy_rows(spec: RunSpec, key: str, code: str, demo_set: DemoSet, extrapolation: dict | None,
              policies: list[dict], horizon: int | None) -> pd.DataFrame:
    """Tidy rows of one run; each stage's rows name the hardware that computed that stage, even when cached."""
    rows = []
    base = {"preset": spec.preset, "task": spec.task, "method": spec.method, "variant": spec.variant,
            "demonstrator": spec.demonstrator, "seed": spec.seed, "config_hash": key, "code_version": code}
    if extrapolation is not None:
        made_on = stage_hardware(extrapolation)
        for metric, value in sorted(extrapolation["metrics"].items()):
            rows.append({**base, **made_on, "trial": 0, "stage": "extrapolation", "metric": metric,
                         "value": float(value)})
    bad, good = demo_returns(demo_set, horizon)
    for record in policies:
        returns = np.asarray(record["returns"])
        values = {
            "return_mean": returns.mean(),
            "return_std": returns.std(),
            "normalized_score": (returns.mean() - bad) / (good - bad) if good != bad else np.nan,
            "episode_length_mean": float(np.mean(record["lengths"])),
        }
        for metric, value in values.items():
            rows.append({**base, **stage_hardware(record), "trial": record["trial"], "stage": "policy",
                         "metric": metric, "value": float(value)})
    return pd.DataFrame(rows, columns=list(RUN_COLUMNS))


def point_rows(spec: RunSpec, key: str, extrapolation: dict | None) -> pd.DataFrame:
    if extrapolation is None:
        return pd.DataFrame(columns=list(POINT_COLUMNS))
    base = {"preset": spec.preset, "task": spec.task, "method": spec.method, "variant": spec.variant,
            "demonstrator": spec.demonstrator, "seed": spec.seed, "config_hash": key}
    return pd.DataFrame([{**base, **p} for p in extrapolation["points"]], columns=list(POINT_COLUMNS))


@dataclass(frozen=True)
class RunContext:
    """One run resolved once and handed to every stage: the spec (demonstrator filled in), its config, task,
    method, run key and cache directory, and its imported demo set (None: the preset's demonstrators)."""

    spec: RunSpec
    config: ExperimentConfig
    task: Task
    method: Method
    key: str
    directory: Path
    imported: DemoSet | None


def resolve_run(spec: RunSpec, cache_dir: Path) -> RunContext:
    config = spec.config()
    spec = spec.resolved(config)
    imported = None if spec.demos is None else load_imported_demos(cache_dir, spec.task, spec.demos)
    task, method = get_task(spec.task), get_method(spec.method)
    key = _run_key(spec, config, task, method, None if imported is None else imported.metadata["sha256"])
    return RunContext(spec, config, task, method, key, run_directory(cache_dir, spec, key), imported)


def preflight(spec: RunSpec, results_dir: Path, cache_dir: Path) -> None:
    """Refuse, before any compute, a run whose rows could not be stored (see :func:`check_storable`)."""
    run = resolve_run(spec, cache_dir)
    check_storable(run, results_dir)


def check_storable(run: RunContext, results_dir: Path) -> None:
    """Refuse a run whose variant label names another configuration, or whose tables are unreadable
    or hold this run under another config hash."""
    spec = run.spec
    check_variant(results_dir, spec.variant, run.config)
    check_results(results_dir, spec.preset, {"preset": spec.preset, "task": spec.task, "method": spec.method,
                                             "variant": spec.variant, "demonstrator": spec.demonstrator,
                                             "seed": spec.seed, "config_hash": run.key})


def check_horizon(demo_set: DemoSet, horizon: int | None) -> None:
    """Refuse an evaluation horizon over which the good demo does not beat the bad one: it would invert the score."""
    full_bad, full_good = demo_returns(demo_set, None)
    bad, good = demo_returns(demo_set, horizon)
    if full_good > full_bad and good <= bad:
        raise GenilError(
            f"over policy.max_episode_steps={horizon} steps the good demo's return ({good:.1f}) is not above the bad "
            f"demo's ({bad:.1f}), so the normalised score would rank policies backwards; raise policy.max_episode_steps "
            f"(the demos last {len(demo_set.trajectories[demo_set.bad])} and {len(demo_set.trajectories[demo_set.good])} steps) or leave it unset"
        )


def execute(
    spec: RunSpec,
    stage: str,
    *,
    results_dir: Path,
    cache_dir: Path,
    command: str = "",
    quiet: bool = False,
) -> RunResult:
    """Run (or resume, or skip) one run's stages and upsert its rows into the tidy tables."""
    check_stage(stage)
    run = resolve_run(spec, cache_dir)
    spec, config, imported, key, directory = run.spec, run.config, run.imported, run.key, run.directory
    check_storable(run, results_dir)
    directory.mkdir(parents=True, exist_ok=True)
    log = make_log(directory / "log.txt", quiet=quiet)
    imported_demos = None if imported is None else {"name": spec.demos, "sha256": imported.metadata["sha256"]}
    record_run(directory, {"spec": to_dict(spec), "config": config.to_dict(), "key": key, "imported_demos": imported_demos},
               selected_device(), command)
    log(f"{spec.label()}: stage {stage}, run directory {directory}")

    demo_set = imported if imported is not None else load_or_create_demos(config, cache_dir, log, spec.demonstrator)[0]
    if stage in ("policy", "all"):
        check_horizon(demo_set, config.policy.max_episode_steps)
    learned, fit_cached = fit_or_load(run, demo_set, log)
    cached = ["fit"] if fit_cached else []
    extrapolation = None
    if stage in ("extrapolation", "all"):
        stored = read_extrapolation(directory / "extrapolation.json")
        cached += ["extrapolation"] if stored is not None and not isinstance(stored, CorruptStage) else []
        extrapolation = extrapolation_stage(run, learned, demo_set, log)
        if extrapolation is not None:
            m = extrapolation["metrics"]
            log(f"{spec.label()}: unseen spearman {m['spearman']:.3f}, kendall {m['kendall']:.3f}, "
                f"length-controlled {m['partial_spearman_length']:.3f}")
    policies: list[dict] = []
    if stage in ("policy", "all"):
        policies = policy_stage(run, learned, log)

    rows = tidy_rows(spec, key, code_version(), demo_set, extrapolation, policies, config.policy.max_episode_steps)
    points = point_rows(spec, key, extrapolation)
    register_variant(results_dir, spec.variant, config)
    if not rows.empty:
        upsert(table_path(results_dir, spec.preset), rows, RUN_KEY, RUN_COLUMNS)
    if not points.empty:
        upsert(table_path(results_dir, spec.preset, POINTS_FILE), points, POINT_KEY, POINT_COLUMNS)
    curves = curve_rows({c: rows[c].iloc[0] for c in IDENTITY}, directory, [p["trial"] for p in policies]) if policies else None
    if curves is not None and not curves.empty:
        upsert(table_path(results_dir, spec.preset, CURVES_FILE), curves, CURVE_KEY, CURVE_COLUMNS)
    return RunResult(spec, directory, rows, points, cached)
