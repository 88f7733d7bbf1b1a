"""Re-measure the extrapolation regression floors (and, on request, the demo fixtures); print the diff.

Never run by the test suite. Usage, from the repository root::

    python tests/refresh_floors.py                 # measure 20 seeds, print old vs new floors
    python tests/refresh_floors.py --write         # ... and rewrite tests/regression_floors.toml and .md
    python tests/refresh_floors.py --seeds 30 --sd-multiplier 3
    python tests/refresh_floors.py --regenerate-fixtures [--write]
                                                   # re-record tests/data/*.npz with `python -m genil demos`,
                                                   # compare contents, and (with --write) replace changed ones and
                                                   # tests/data/manifest.json; refresh the floors afterwards

For every guarded (task, method) (each committed fixture x each learned-reward
method; ``--tasks`` / ``--methods`` narrow a dry run) each seed 0..N-1 is a
fresh run on the committed fixture through :func:`genil.pipeline.runner.execute`; the
floor of each metric is ``min(mean - max(k * sd, min_margin), lowest value)``
over the seeds (sample sd, ddof=1; k = ``--sd-multiplier``, default 3; ``--min-margin``,
default 0.05), rounded down to 3 decimals. Each sabotage of
``regression_guard.SABOTAGES`` is measured at the guard seed; a metric that no
sabotage pushes a margin below its floor is dropped (listed with the reason).
Files are written atomically. ~1 minute on one core.
"""

from __future__ import annotations

import argparse
import json
import math
import platform
import shutil
import subprocess
import sys
import tempfile
import time
from importlib import metadata
from pathlib import Path

import numpy as np

sys.path[:0] = [str(Path(__file__).resolve().parent), str(Path(__file__).resolve().parent.parent)]  # tests/, repo root

import regression_guard as guard  # noqa: E402

from genil.configuration.config import preset  # noqa: E402
from genil.core.tasks import get_task  # noqa: E402
from genil.infra.provenance import code_version  # noqa: E402
from genil.infra.store import atomic_write, file_sha256, write_json  # noqa: E402
from genil.pipeline.demos import DEMOS_CODE_VERSION, demos_key  # noqa: E402

#: Smallest allowed gap between a floor and the measured mean (some sd are ~0, e.g. T-REX's 100% pair accuracy).
DEFAULT_MIN_MARGIN = 0.05
DEFAULT_SEEDS = 20
ROOT = guard.TESTS_DIR.parent
TABLE = guard.TESTS_DIR / "regression_floors.md"


# ----------------------------------------------------------------------------- floors


def measure_pair(task: str, method: str, seeds, k: float, min_margin: float, guard_seed: int, log) -> tuple[dict, dict]:
    """(floors, dropped) of one (task, method): every guarded metric over ``seeds``, plus each sabotage at the guard seed.

    A metric keeps its floor only if some sabotage lands ``margin`` below it; otherwise it is dropped,
    with its values and the reason.
    """
    metrics = guard.GUARDED_METRICS[task]
    per_seed = []
    for seed in seeds:
        started = time.perf_counter()
        per_seed.append(guard.measure(task, method, seed))
        log(f"{task}/{method} seed {seed}: " + ", ".join(f"{m} {per_seed[-1][m]:.3f}" for m in metrics)
            + f" ({time.perf_counter() - started:.1f}s)")
    entry = {m: guard.floor_of([s[m] for s in per_seed], k, min_margin) for m in metrics}
    for name, sabotage in guard.SABOTAGES.items():
        with sabotage():
            broken = guard.measure(task, method, guard_seed)
        log(f"{task}/{method} seed {guard_seed} sabotaged ({name}): " + ", ".join(f"{m} {broken[m]:.3f}" for m in metrics))
        for m in metrics:
            entry[m][f"sabotaged_{name}"] = float(broken[m])
    floors, dropped = {}, {}
    for m, fields in entry.items():
        fields["proven_by"] = guard.proving_sabotages(fields)
        if fields["proven_by"]:
            floors[m] = fields
        else:
            closest = min(guard.SABOTAGES, key=lambda n: fields[f"sabotaged_{n}"])
            fields["reason"] = (f"no sabotage lands {fields['margin']:.3f} below the floor {fields['floor']:.3f} "
                                f"(mean {fields['mean']:.3f}, sd {fields['sd']:.3f}); lowest: {closest} "
                                f"{fields[f'sabotaged_{closest}']:.3f}")
            dropped[m] = fields
    return floors, dropped


HEADER = """\
# Extrapolation regression floors, read by tests/test_regression_guard.py (never written by a test).
# Written by tests/refresh_floors.py, with the table tests/regression_floors.md (a view of this file).
#
# What is guarded: every task with a committed fixture (tests/data/manifest.json) x every method with a
# learned reward (genil.configuration.registry: a `reward` section, calibration rows excluded); per task the metrics
# regression_guard.GUARDED_METRICS: held-out (unseen-trajectory) Spearman and Kendall correlation of
# learned vs true return (on Hopper also partial_spearman_length, since there survival length alone
# predicts return), and heldout_pair_accuracy, the reward learner's accuracy on its own held-out snippet
# pairs (fit.json), scored against the true labels. Each is measured by a fresh run of the production path
# (genil.pipeline.runner.execute, --preset smoke, stage extrapolation) on the committed demo fixture
# tests/data/<task>_smoke_demos.npz. CI runs seed `guard_seed`.
#
# How each floor was set: the metric was measured at every seed in measured_seeds (a seed changes the GA,
# snippet sampling, net initialisation and shuffling; CPU float differences act like a small change of
# seed). margin = max(k * sd, min_margin), sample sd (ddof=1), k = {k}, min_margin = {m};
# floor = min(mean - margin, lowest seed value), rounded down to 3 decimals. A code change that only
# reshuffles random streams stays above the floor unless it lands > {k} sd below the mean (or below every
# measured seed); min_margin keeps near-zero sds from making floors that any harmless change trips. `values` are the per-seed values, unrounded: the tests recompute
# every floor from them, so a floor edited by hand (loosened) fails.
#
# How each floor is proven: sabotaged_<name> is the metric of the same run at guard_seed with the learner
# broken (regression_guard.SABOTAGES): flipped_labels (the loss reads every pair's label inverted),
# shuffled_ranks (trajectory ranks deranged), zero_learning_rate (Adam at lr 0: the net stays at its
# initialisation). proven_by lists the sabotages whose value lies at least `margin` below the floor;
# every floor has one, and tests/test_regression_guard.py re-runs each of them and asserts that exactly
# those metrics trip, by that margin. A metric no sabotage can push that far below is not guarded: it is
# listed under [dropped.<task>.<method>.<metric>] with its values and the reason (D-REX's correlations:
# at smoke size its noise-ranked rollouts give a reward anti-correlated with the true return on
# HalfCheetah, and one whose sign changes with the seed on Hopper, so no floor both holds and is tripped).
# Note zero_learning_rate: an untrained reward net can correlate strongly with the true return (its summed
# output tracks how vigorous the states are, with a random sign), so it proves only accuracy floors.
#
# Refresh (prints old vs new; writes only with --write):  python tests/refresh_floors.py [--seeds {n}] --write
"""


def toml_value(v) -> str:
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(toml_value(x) for x in v) + "]"
    if isinstance(v, float) and math.isnan(v):
        return "nan"
    return repr(v)


def render(data: dict) -> str:
    """The floors file, comments included (tomllib only reads; this writes the small subset we use)."""
    lines = HEADER.format(k=data["sd_multiplier"], m=data["min_margin"], n=DEFAULT_SEEDS).splitlines()
    lines.append("")
    lines += [f"{name} = {toml_value(data[name])}" for name in (
        "version", "preset", "guard_seed", "sd_multiplier", "min_margin", "measured_seeds", "measured_code_version",
        "measured_source_sha256", "measured_on", "measured_packages")]
    for section in ("floors", "dropped"):
        for task, methods in data[section].items():
            for method, metrics in methods.items():
                for metric, fields in metrics.items():
                    lines += ["", f"[{section}.{task}.{method}.{metric}]"]
                    lines += [f"{name} = {toml_value(v)}" for name, v in fields.items()]
    return "\n".join(lines) + "\n"


def render_table(data: dict) -> str:
    """tests/regression_floors.md: each floor with each sabotage that proves it, then the dropped metrics."""
    n = len(data["measured_seeds"])
    lines = [
        "# Extrapolation regression floors and the sabotages that prove them",
        "",
        "Generated by `python tests/refresh_floors.py --write` from `tests/regression_floors.toml` (how each",
        "floor was set is written there); `tests/test_regression_guard.py` checks this table is that file's view.",
        f"Floor = min(mean - margin, lowest seed) over {n} seeds, margin = max({data['sd_multiplier']} sd, {data['min_margin']});",
        f"each sabotage is a run at seed {data['guard_seed']} with the learner broken, and proves the floor when",
        "the metric lands at least one margin below it (gap = floor - tripped value, also in seed sd).",
        "",
        "| task | method | metric | floor | mean | sd | seeds | margin | sabotage | tripped value | gap | gap / sd |",
        "| --- | --- | --- | ---: | ---: | ---: | ---: | ---: | --- | ---: | ---: | ---: |",
    ]
    for task, methods in data["floors"].items():
        for method, metrics in methods.items():
            for metric, f in metrics.items():
                for name in f["proven_by"]:
                    value = f[f"sabotaged_{name}"]
                    gap = f["floor"] - value
                    per_sd = f"{gap / f['sd']:.0f}" if f["sd"] > 0 else "∞"
                    lines.append(f"| {task} | {method} | {metric} | {f['floor']:.3f} | {f['mean']:.3f} | {f['sd']:.3f} | "
                                 f"{len(f['values'])} | {f['margin']:.3f} | {name} | {value:.3f} | {gap:.3f} | {per_sd} |")
    lines += ["", "Not guarded (no sabotage lands a margin below a floor that holds):", "",
              "| task | method | metric | mean | sd | would-be floor | reason |", "| --- | --- | --- | ---: | ---: | ---: | --- |"]
    for task, methods in data["dropped"].items():
        for method, metrics in methods.items():
            for metric, f in metrics.items():
                lines.append(f"| {task} | {method} | {metric} | {f['mean']:.3f} | {f['sd']:.3f} | {f['floor']:.3f} | {f['reason']} |")
    return "\n".join(lines) + "\n"


def print_diff(old: dict | None, new: dict) -> None:
    print(f"{'task/method':<20} {'metric':<24} {'old floor':>9} {'new floor':>9} {'change':>8}   mean ± sd (seeds)   proven by")
    for section in ("floors", "dropped"):
        for task, methods in new[section].items():
            for method, metrics in methods.items():
                for metric, fields in metrics.items():
                    try:
                        before = float(old["floors"][task][method][metric]["floor"])  # type: ignore[index]
                    except (KeyError, TypeError):
                        before = None
                    now = f"{fields['floor']:>9.3f}" if section == "floors" else f"{'dropped':>9}"
                    change = "new" if before is None else "" if section == "dropped" else f"{fields['floor'] - before:+.3f}"
                    proof = ", ".join(f"{n} {fields[f'sabotaged_{n}']:.2f}" for n in fields["proven_by"]) or fields["reason"]
                    print(f"{task + '/' + method:<20} {metric:<24} {'-' if before is None else f'{before:.3f}':>9} {now} "
                          f"{change:>8}   {fields['mean']:.3f} ± {fields['sd']:.3f} ({len(fields['values'])})   {proof}")


def source_hash() -> str:
    """sha256 over genil/ and baselines/ sources: tells whether the code changed since the floors were measured."""
    import hashlib

    digest = hashlib.sha256()
    for path in sorted([*ROOT.glob("genil/**/*.py"), *ROOT.glob("baselines/**/*.py")]):
        digest.update(f"{path.relative_to(ROOT)}\0{file_sha256(path)}\n".encode())
    return digest.hexdigest()[:16]


def packages() -> str:
    names = ("torch", "numpy", "mujoco", "gymnasium", "stable-baselines3")
    return ", ".join(f"{n} {metadata.version(n)}" for n in names)


# ----------------------------------------------------------------------------- fixtures


def manifest_entry(task: str, path: Path, command: str, generated_by: str) -> dict:
    from genil.core.data import DemoSet

    demo_set = DemoSet.load(path)
    config = preset(guard.PRESET, task)
    return {
        "file": path.name,
        "bytes": path.stat().st_size,
        "sha256": file_sha256(path),
        "command": command,
        "demos_key": demos_key(get_task(task), config.demos, guard.DEMONSTRATORS[task]),
        "demos_code_version": DEMOS_CODE_VERSION,
        "demo_seed": guard.DEMONSTRATORS[task],
        "seeds_note": "demonstrator PPO: env seed derive_seed('demonstrator', task, demo_seed), each segment of "
                      "checkpoint_every updates re-seeded with derive_seed('demonstrator', task, demo_seed, first update "
                      "of the segment); rollout seed per checkpoint = derive_seed('rollout', task, demo_seed, checkpoint)",
        "code_version": generated_by,
        "trajectories": len(demo_set.trajectories),
        "lengths": [len(t) for t in demo_set.trajectories],
        "bad": {"checkpoint": demo_set.trajectories[demo_set.bad].checkpoint,
                "return": round(demo_set.trajectories[demo_set.bad].episode_return, 3)},
        "good": {"checkpoint": demo_set.trajectories[demo_set.good].checkpoint,
                 "return": round(demo_set.trajectories[demo_set.good].episode_return, 3)},
        "unseen": len(demo_set.unseen),
    }


def same_content(a: Path, b: Path) -> bool:
    """Whether two demo files hold the same arrays and header, ignoring ``metadata.seconds`` (recording time).

    (The bytes, hence the sha256, differ between recordings only through that field.)
    """
    with np.load(a) as x, np.load(b) as y:
        if set(x.files) != set(y.files):
            return False
        for name in x.files:
            if name == "header":
                hx, hy = (json.loads(h["header"].tobytes()) for h in (x, y))
                for h in (hx, hy):
                    h.get("metadata", {}).pop("seconds", None)
                if hx != hy:
                    return False
            elif not np.array_equal(x[name], y[name]):
                return False
    return True


def regenerate_fixtures(tasks, write: bool, log) -> int:
    """Record each task's demos afresh in a temporary cache; compare with (and optionally replace) the fixtures."""
    old = guard.manifest() if guard.MANIFEST.is_file() else {"fixtures": {}}
    fixtures = dict(old.get("fixtures", {}))
    changed = 0
    with tempfile.TemporaryDirectory(prefix="genil-fixtures-") as tmp:
        for task in tasks:
            command = (f"python -m genil demos --task {task} --preset {guard.PRESET} --demo-seeds {guard.DEMONSTRATORS[task]} "
                       "--cache-dir <tmp>")
            log(f"{task}: {command}")
            subprocess.run([sys.executable, "-m", "genil", "demos", "--task", task, "--preset", guard.PRESET,
                            "--demo-seeds", str(guard.DEMONSTRATORS[task]), "--cache-dir", str(Path(tmp) / "cache"),
                            "--results-dir", str(Path(tmp) / "results"), "--quiet"], check=True, cwd=ROOT)
            made = next((Path(tmp) / "cache" / "demos" / task).glob("*/demos.npz"))
            entry = manifest_entry(task, made, command, code_version())
            committed = guard.DATA_DIR / f"{task}_{guard.PRESET}_demos.npz"
            same = committed.is_file() and same_content(made, committed)
            changed += not same
            print(f"{task}: recorded {entry['sha256'][:16]}… ({entry['bytes']} bytes) — "
                  + ("same arrays and header as the committed fixture (only the recording time differs); kept"
                     if same else "DIFFERS from the committed fixture"))
            if write and not same:
                target = guard.DATA_DIR / f"{task}_{guard.PRESET}_demos.npz"
                atomic_write(target, lambda t, made=made: shutil.copyfile(made, t))
                target.chmod(0o644)
                entry["file"] = target.name
                fixtures[task] = entry
    if write and changed:
        write_json(guard.MANIFEST, {"format": "genil-test-fixtures", "version": 1, "fixtures": fixtures})
        print(f"wrote {guard.MANIFEST}; now refresh the floors: python tests/refresh_floors.py --write")
    return 0


# ----------------------------------------------------------------------------- main


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=DEFAULT_SEEDS,
                        help=f"seeds 0..N-1 measured per (task, method) (default {DEFAULT_SEEDS}, at least 10)")
    parser.add_argument("--sd-multiplier", type=float, default=None, help="k in floor = mean - k*sd (default: file's, else 3)")
    parser.add_argument("--min-margin", type=float, default=None,
                        help=f"smallest mean - floor gap (default: file's, else {DEFAULT_MIN_MARGIN})")
    parser.add_argument("--tasks", nargs="+", default=None)
    parser.add_argument("--methods", nargs="+", default=None)
    parser.add_argument("--write", action="store_true", help="write the new floors (or fixtures) instead of only printing")
    parser.add_argument("--regenerate-fixtures", action="store_true", help="re-record tests/data/*.npz instead of floors")
    args = parser.parse_args(argv)

    import torch

    torch.set_num_threads(1)

    def log(message: str) -> None:
        print(message, file=sys.stderr, flush=True)

    old = guard.load_floors() if guard.FLOORS.is_file() else None
    if args.regenerate_fixtures:
        return regenerate_fixtures(args.tasks or list(guard.manifest()["fixtures"]), args.write, log)
    if args.seeds < 10:
        parser.error("--seeds must be >= 10: the floors rest on the seed-to-seed sd")
    guarded = guard.guarded_pairs()
    pairs = [(t, m) for t, m in guarded if (not args.tasks or t in args.tasks) and (not args.methods or m in args.methods)]
    k = args.sd_multiplier if args.sd_multiplier is not None else float((old or {}).get("sd_multiplier", 3.0))
    min_margin = args.min_margin if args.min_margin is not None else float((old or {}).get("min_margin", DEFAULT_MIN_MARGIN))
    guard_seed = int((old or {}).get("guard_seed", 0))
    new = {
        "version": int((old or {}).get("version", 0)) + 1,
        "preset": guard.PRESET,
        "guard_seed": guard_seed,
        "sd_multiplier": k,
        "min_margin": min_margin,
        "measured_seeds": list(range(args.seeds)),
        "measured_code_version": code_version(),
        "measured_source_sha256": source_hash(),
        "measured_on": f"{time.strftime('%Y-%m-%d')}, {platform.machine()}, python {platform.python_version()}",
        "measured_packages": packages(),
        "floors": {},
        "dropped": {},
    }
    for task, method in pairs:
        floors, dropped = measure_pair(task, method, range(args.seeds), k, min_margin, guard_seed, log)
        for section, entry in (("floors", floors), ("dropped", dropped)):
            if entry:
                new[section].setdefault(task, {})[method] = entry
    if old and old.get("measured_source_sha256") not in (None, new["measured_source_sha256"]):
        print(f"sources changed since the last measurement ({old['measured_source_sha256']} -> {new['measured_source_sha256']})")
    print_diff(old, new)
    if args.write:
        if pairs != guarded:
            parser.error("--write needs every guarded (task, method): drop --tasks / --methods")
        atomic_write(guard.FLOORS, lambda tmp: tmp.write_text(render(new)))
        atomic_write(TABLE, lambda tmp: tmp.write_text(render_table(new)))
        print(f"wrote {guard.FLOORS} (version {new['version']}) and {TABLE}")
    else:
        print("(not written; pass --write to replace tests/regression_floors.toml and .md)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
