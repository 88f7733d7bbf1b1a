"""What names one run: its spec, resolved once into a :class:`RunContext` (config, task, method, key, directory).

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
        curve_<k>.json                           (its training episodes: learned and true returns, genil.rl.curves)
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path

from genil.configuration.config import ExperimentConfig, key_data
from genil.core.data import DemoSet
from genil.core.tasks import Task, get_task
from genil.demos.importers import load_imported_demos
from genil.demos.training import demos_key
from genil.infra.errors import GenilError
from genil.infra.store import content_hash
from genil.methods.base import Method
from genil.methods.registry import get_method, resolve_config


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


RUN_CODE_VERSION = 1


def run_key(spec: RunSpec, config: ExperimentConfig, task: Task, method: Method, imported_sha256: str | None) -> str:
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
            "sections": {name: key_data(config.section(name)) for name in method.sections},
            "policy": key_data(config.policy),
            "code": RUN_CODE_VERSION,
        }
    )


def shared_ppo_directory(run_dir: Path, task: str, key: str) -> Path:
    """``<cache>/ppo/<task>/<key>/`` in the cache that holds run directory ``run_dir`` (laid out by :func:`run_directory`)."""
    return Path(run_dir).parents[4] / "ppo" / task / key


def run_directory(cache_dir: Path, spec: RunSpec, key: str) -> Path:
    """``spec`` must be resolved (:meth:`RunSpec.resolved`): its demonstrator names the directory."""
    if spec.demonstrator is None:
        raise ValueError(f"run {spec.label()}: resolve its demonstrator first (RunSpec.resolved)")
    return Path(cache_dir) / "runs" / spec.preset / spec.task / spec.method / f"demo{spec.demonstrator}-seed{spec.seed}-{key}"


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
    key = run_key(spec, config, task, method, None if imported is None else imported.metadata["sha256"])
    return RunContext(spec, config, task, method, key, run_directory(cache_dir, spec, key), imported)
