"""Re-measure the extrapolation regression floors (and, on request, the demo fixtures); print the diff.

Never run by the test suite. Usage, from the repository root::

    python tests/refresh_floors.py                 # measure 5 seeds, print old vs new floors
    python tests/refresh_floors.py --write         # ... and rewrite tests/regression_floors.toml
    python tests/refresh_floors.py --seeds 10 --sd-multiplier 3
    python tests/refresh_floors.py --regenerate-fixtures [--write]
                                                   # re-record tests/data/*.npz with `python -m genil demos`,
                                                   # compare contents, and (with --write) replace changed ones and
                                                   # tests/data/manifest.json; refresh the floors afterwards

For every (task, method) in the floors file (or ``--tasks`` x ``--methods``)
each seed 0..N-1 is a fresh run on the committed fixture through
:func:`genil.runner.execute`; the floor of each metric is
``mean - max(k * sd, min_margin)`` over the seeds (sample sd, ddof=1;
k = ``--sd-multiplier``, default 3; ``--min-margin``, default 0.05), rounded
down to 3 decimals. The sabotaged learners of
``tests/test_regression_guard.py`` are measured too, so the file shows the
margin between a working and a broken learner. Files are written atomically.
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

from genil.config import preset  # noqa: E402
from genil.demos import DEMOS_CODE_VERSION, demos_key  # noqa: E402
from genil.provenance import code_version  # noqa: E402
from genil.store import atomic_write, file_sha256, write_json  # noqa: E402
from genil.tasks import get_task  # noqa: E402

DEFAULT_TASKS = ("halfcheetah", "hopper")
DEFAULT_METHODS = ("genil", "trex")
#: Guarded metrics per task. Hopper adds the length-controlled Spearman: there a better policy also
#: survives longer, so plain correlations reward any positive per-step reward (README, "Length confound").
#: Every entry also guards the learner's held-out pair accuracy (see regression_guard.HELDOUT_ACCURACY).
DEFAULT_METRICS = {
    "halfcheetah": ("spearman", "kendall", guard.HELDOUT_ACCURACY),
    "hopper": ("spearman", "kendall", "partial_spearman_length", guard.HELDOUT_ACCURACY),
}
#: Smallest allowed gap between a floor and the measured mean (5 seeds estimate sd poorly; some sd are ~0).
DEFAULT_MIN_MARGIN = 0.05
ROOT = guard.TESTS_DIR.parent


# ----------------------------------------------------------------------------- floors


def floor_of(values: list[float], k: float, min_margin: float) -> dict:
    array = np.asarray(values, dtype=np.float64)
    mean = float(array.mean())
    sd = float(array.std(ddof=1)) if len(array) > 1 else 0.0
    floor = max(-1.0, math.floor((mean - max(k * sd, min_margin)) * 1000) / 1000)
    return {"floor": floor, "mean": round(mean, 4), "sd": round(sd, 4), "min": round(float(array.min()), 4),
            "values": [round(float(v), 4) for v in array]}


def metrics_for(old: dict | None, task: str, method: str) -> list[str]:
    try:
        return list(old["floors"][task][method])  # type: ignore[index]
    except (KeyError, TypeError):
        return list(DEFAULT_METRICS.get(task, ("spearman", "kendall")))


def measure_all(pairs, seeds, old, k, min_margin, guard_seed, log) -> dict:
    entries: dict = {}
    for task, method in pairs:
        metrics = metrics_for(old, task, method)
        per_seed = []
        for seed in seeds:
            started = time.perf_counter()
            measured = guard.measure(task, method, seed)
            per_seed.append(measured)
            log(f"{task}/{method} seed {seed}: " + ", ".join(f"{m} {measured[m]:.3f}" for m in metrics)
                + f" ({time.perf_counter() - started:.1f}s)")
        entry = {m: floor_of([s[m] for s in per_seed], k, min_margin) for m in metrics}
        for name, sabotage in guard.SABOTAGES.items():
            with sabotage():
                broken = guard.measure(task, method, guard_seed)
            log(f"{task}/{method} seed {guard_seed} sabotaged ({name}): " + ", ".join(f"{m} {broken[m]:.3f}" for m in metrics))
            for m in metrics:
                entry[m][f"sabotaged_{name}"] = round(broken[m], 4)
        entries.setdefault(task, {})[method] = entry
    return entries


def render(data: dict) -> str:
    """The floors file, comments included (tomllib only reads; this writes the small subset we use)."""

    def value(v):
        if isinstance(v, str):
            return json.dumps(v)
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, (list, tuple)):
            return "[" + ", ".join(value(x) for x in v) + "]"
        return repr(v)

    k = data["sd_multiplier"]
    m = data["min_margin"]
    lines = [
        "# Extrapolation regression floors, read by tests/test_regression_guard.py (never written by a test).",
        "#",
        "# What is guarded, per [floors.<task>.<method>.<metric>]: held-out (unseen-trajectory) Spearman and Kendall",
        "# correlation of learned vs true return (on Hopper also partial_spearman_length, since there survival",
        "# length alone predicts return), and heldout_pair_accuracy, the reward learner's accuracy on its own",
        "# held-out snippet pairs (fit.json). Each is measured by a fresh run of the production path",
        "# (genil.runner.execute, --preset smoke, stage extrapolation) on the committed demo fixture",
        "# tests/data/<task>_smoke_demos.npz (checksums in tests/data/manifest.json). CI runs seed `guard_seed`.",
        "#",
        f"# Tolerance: each metric was measured over seeds {data['measured_seeds']} (a seed changes the GA, snippet",
        "# sampling, net initialisation and shuffling). floor = mean - max(k * sd, min_margin), sample sd (ddof=1),",
        f"# k = {k}, min_margin = {m}, rounded down to 3 decimals. A code change that only reshuffles random streams",
        f"# acts like a new seed and stays above the floor unless it lands > {k} sd below the mean (~0.1% if",
        "# roughly normal); min_margin keeps near-zero sds (e.g. T-REX's 100% pair accuracy) from making floors",
        "# that any harmless change trips. With k >= 2 the guard seed, one of the measured seeds, always clears",
        "# its floor (no sample value lies more than (n-1)/sqrt(n) sd below the mean).",
        "#",
        "# sabotaged_shuffled_ranks / sabotaged_zero_learning_rate: the same run at guard_seed with the ranks",
        "# permuted among the ranked trajectories / with the reward optimiser's learning rate forced to 0",
        "# (tests/test_regression_guard.py asserts that the guard trips on both). Note the zero-learning-rate",
        "# correlations: an untrained reward net can correlate strongly with the true return (its summed output",
        "# tracks how vigorous the states are, with a random sign), so on HalfCheetah the correlation floors",
        "# alone do not catch a learner that stopped learning; heldout_pair_accuracy does.",
        "#",
        "# Refresh (prints old vs new; writes only with --write):  python tests/refresh_floors.py [--seeds 5] --write",
        "",
        f"version = {value(data['version'])}",
        f"preset = {value(data['preset'])}",
        f"guard_seed = {value(data['guard_seed'])}",
        f"sd_multiplier = {value(k)}",
        f"min_margin = {value(data['min_margin'])}",
        f"measured_seeds = {value(data['measured_seeds'])}",
        f"measured_code_version = {value(data['measured_code_version'])}",
        f"measured_source_sha256 = {value(data['measured_source_sha256'])}  # genil/ + baselines/ *.py, see refresh_floors.source_hash",
        f"measured_on = {value(data['measured_on'])}",
        f"measured_packages = {value(data['measured_packages'])}",
    ]
    for task, methods in data["floors"].items():
        for method, metrics in methods.items():
            for metric, fields in metrics.items():
                lines += ["", f"[floors.{task}.{method}.{metric}]"]
                lines += [f"{name} = {value(v)}" for name, v in fields.items()]
    return "\n".join(lines) + "\n"


def print_diff(old: dict | None, new: dict) -> None:
    print(f"{'task/method':<20} {'metric':<9} {'old floor':>9} {'new floor':>9} {'change':>8}   mean ± sd (seeds)   sabotaged")
    for task, methods in new["floors"].items():
        for method, metrics in methods.items():
            for metric, fields in metrics.items():
                try:
                    before = float(old["floors"][task][method][metric]["floor"])  # type: ignore[index]
                except (KeyError, TypeError):
                    before = None
                change = "new" if before is None else f"{fields['floor'] - before:+.3f}"
                old_text = "-" if before is None else f"{before:.3f}"
                sabotaged = ", ".join(f"{v:.2f}" for n, v in fields.items() if n.startswith("sabotaged_"))
                print(f"{task + '/' + method:<20} {metric:<9} {old_text:>9} {fields['floor']:>9.3f} {change:>8}   "
                      f"{fields['mean']:.3f} ± {fields['sd']:.3f} ({len(fields['values'])})   {sabotaged}")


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
    from genil.data import DemoSet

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
    parser.add_argument("--seeds", type=int, default=5, help="seeds 0..N-1 measured per (task, method) (default 5)")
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
    if args.seeds < 2:
        parser.error("--seeds must be >= 2 to measure a spread")
    if args.tasks or args.methods or old is None:
        tasks = args.tasks or list(DEFAULT_TASKS)
        methods = args.methods or list(DEFAULT_METHODS)
        pairs = [(t, m) for t in tasks for m in methods]
    else:
        pairs = guard.floor_entries(old)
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
        "floors": measure_all(pairs, range(args.seeds), old, k, min_margin, guard_seed, log),
    }
    if old and old.get("measured_source_sha256") not in (None, new["measured_source_sha256"]):
        print(f"sources changed since the last measurement ({old['measured_source_sha256']} -> {new['measured_source_sha256']})")
    print_diff(old, new)
    if args.write:
        atomic_write(guard.FLOORS, lambda tmp: tmp.write_text(render(new)))
        print(f"wrote {guard.FLOORS} (version {new['version']})")
    else:
        print("(not written; pass --write to replace tests/regression_floors.toml)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
