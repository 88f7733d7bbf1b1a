"""The fit stage: a method's ``fit`` on the run's demos, or its cached result (``fit.json`` + the learned file)."""

from __future__ import annotations

import time

from genil.core.data import DemoSet
from genil.infra.progress import Log
from genil.infra.seeding import make_rng
from genil.infra.store import write_json
from genil.methods.base import Learned, load_learned
from genil.runs.run_spec import RunContext
from genil.runs.stages import read_fit_report, usable


def fit_or_load(run: RunContext, demo_set: DemoSet, log: Log) -> tuple[Learned, bool]:
    report = usable(read_fit_report(run.directory / "fit.json"), log, run.spec.label())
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
