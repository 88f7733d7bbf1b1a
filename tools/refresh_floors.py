"""Re-measure the extrapolation regression floors (and, on request, the demo fixtures); print the diff.

Never run by the test suite. Usage, from the repository root::

    python tools/refresh_floors.py                 # measure 20 seeds, print old vs new floors
    python tools/refresh_floors.py --write         # ... and rewrite tests/regression_floors.toml and .md
    python tools/refresh_floors.py --fixtures hopper_small --methods genil   # a dry run of one pair
    python tools/refresh_floors.py --regenerate-fixtures [--write]
                                                   # re-record tests/data/*.npz with `python -m genil demos`,
                                                   # compare contents, and (with --write) replace changed ones and
                                                   # tests/data/manifest.json; refresh the floors afterwards

For every guarded (fixture, method) (each committed fixture x each learned-reward
method) each seed 0..N-1 is a fresh run on the committed fixture through
:func:`genil.runs.runner.execute`; the floor of each metric is
``min(mean - max(k * sd, min_margin), lowest value)`` over the seeds (sample sd,
ddof=1; k and min_margin are pinned in ``regression_guard``), rounded down to 3
decimals. Each sabotage that applies to the method is measured at the guard
seed; a metric that no sabotage pushes a margin below its floor is dropped
(listed with the reason). Files are written atomically. ~15 minutes on one core.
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

sys.path[:0] = [str(Path(__file__).resolve().parent.parent)]  # the repository root

from genil.core.tasks import get_task  # noqa: E402
from genil.demos.training import DEMOS_CODE_VERSION, demos_key  # noqa: E402
from genil.infra.provenance import code_version  # noqa: E402
from genil.infra.store import atomic_write, file_sha256, write_json  # noqa: E402
from genil.methods.registry import preset  # noqa: E402
from tools import regression_guard as guard  # noqa: E402
from tools import sabotages  # noqa: E402

DEFAULT_SEEDS = 20
SABOTAGE_SEEDS = 5
"""Each sabotage is measured at seeds 0..4 (the guard seed among them) and proves a band only at all five."""
TABLE = guard.TESTS_DIR / "regression_floors.md"


# ----------------------------------------------------------------------------- floors


def measure_pair(name: str, method: str, seeds, sabotage_seeds, log) -> tuple[dict, dict]:
    """(bands, dropped) of one (fixture, method): every guarded metric over ``seeds``, each sabotage over ``sabotage_seeds``.

    A metric keeps its band only if some sabotage of the method lands ``margin`` outside it; otherwise it is
    dropped, with its values and the reason.
    """
    metrics = guard.GUARDED[name][method]
    per_seed = []
    for seed in seeds:
        started = time.perf_counter()
        per_seed.append(guard.measure(name, method, seed))
        log(f"{name}/{method} seed {seed}: " + ", ".join(f"{m} {per_seed[-1][m]:.3f}" for m in metrics)
            + f" ({time.perf_counter() - started:.1f}s)")
    entry = {m: guard.band_of([s[m] for s in per_seed]) for m in metrics}
    for sabotage in sabotages.sabotages_of(method):
        broken = []
        for seed in sabotage_seeds:
            with sabotages.SABOTAGES[sabotage].make():
                broken.append(guard.measure(name, method, seed))
            log(f"{name}/{method} seed {seed} sabotaged ({sabotage}): " + ", ".join(f"{m} {broken[-1][m]:.3f}" for m in metrics))
        for m in metrics:
            entry[m][f"sabotaged_{sabotage}"] = [float(b[m]) for b in broken]
    bands, dropped = {}, {}
    for m, fields in entry.items():
        fields["proven_by"] = guard.proving_sabotages(method, fields)
        fields["tripped_by"] = guard.tripping_sabotages(method, fields)
        if fields["proven_by"]:
            bands[m] = fields
        else:
            shown = ", ".join(f"{n} {min(guard.distance_outside(v, fields) for v in fields[f'sabotaged_{n}']):+.3f}"
                              for n in sabotages.sabotages_of(method))
            fields["reason"] = (f"no sabotage lands {fields['margin']:.3f} outside the band [{fields['floor']:.3f}, "
                                f"{fields['ceiling']:.3f}] at every sabotage seed (mean {fields['mean']:.3f}, sd "
                                f"{fields['sd']:.3f}); least distance outside: {shown}")
            dropped[m] = fields
    return bands, dropped


HEADER = """\
# Extrapolation regression floors, read by tests/test_regression_guard.py (never written by a test).
# Written by tools/refresh_floors.py, with the table tests/regression_floors.md (a view of this file).
#
# What is guarded: regression_guard.GUARDED, fixture (tests/data/manifest.json: <task>_<preset>) -> method ->
# metrics, every learned-reward method on each task: correlations of learned vs true return on the unseen
# trajectories (on Hopper's small fixture only the length-controlled ones, since there counting steps ranks the
# trajectories about as well as any reward), and heldout_pair_accuracy, the reward learner's accuracy on its own
# held-out snippet pairs (fit.json), scored against the true labels. Each is measured by a fresh run of the production
# path (genil.runs.runner.execute at the fixture's preset, stage extrapolation) on the committed demo set.
# CI runs seed `guard_seed`.
#
# How each band was set: the metric was measured at every seed in measured_seeds (a seed changes the GA,
# snippet sampling, net initialisation and shuffling; CPU float differences act like a small change of
# seed). margin = max(k * sd, min_margin), sample sd (ddof=1), k = {k}, min_margin = {m} (pinned in
# regression_guard.py and the tests); floor = min(mean - margin, lowest seed value), ceiling = max(mean + margin,
# highest seed value), rounded outward to 3 decimals. The floor says the method still learns what it learned, the
# ceiling that it still behaves as it did. `values` are the per-seed values, unrounded: the tests recompute
# every band from them, so a band edited by hand (loosened) fails.
#
# How each band is proven: sabotaged_<name> are the metric's values at sabotage_seeds with one defining step
# broken (tools.sabotages.SABOTAGES, each for the methods it applies to). proven_by lists the sabotages whose
# values all lie at least `margin` outside the band (so that the proof holds at the guard seed on another CPU,
# which moves a value about as a change of seed would); every band has one. tripped_by lists the sabotages whose
# values all lie outside the band, by less than the margin at some seed. tests/test_regression_guard.py re-runs each
# sabotage at guard_seed and asserts that the bands it proves fail by at least their margin, those it trips fail,
# and no band its recorded guard-seed value left alone fails by a margin. A metric no sabotage proves is not
# guarded: it is listed under [dropped.<fixture>.<method>.<metric>] with its values and the reason.
#
# measured_sources are the files a guarded run executes; measured_source_sha256 is their hash. A change to any
# of them fails tests/test_regression_guard.py until the floors are re-measured.
#
# Refresh (prints old vs new; writes only with --write):  python tools/refresh_floors.py [--seeds {n}] --write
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
        "version", "guard_seed", "sabotage_seeds", "sd_multiplier", "min_margin", "measured_seeds", "measured_code_version",
        "measured_source_sha256", "measured_sources", "measured_on", "measured_packages")]
    for section in ("bands", "dropped"):
        for name, methods in data[section].items():
            for method, metrics in methods.items():
                for metric, fields in metrics.items():
                    lines += ["", f"[{section}.{name}.{method}.{metric}]"]
                    lines += [f"{key} = {toml_value(v)}" for key, v in fields.items()]
    return "\n".join(lines) + "\n"


def sabotage_table(data: dict) -> list[str]:
    """Markdown rows: each floor with each sabotage that proves it (floor, seed mean, margin, sabotaged value, gap)."""
    lines = [
        "| fixture | method | metric | band | mean ± sd (seeds) | margin | sabotage | sabotaged values | least outside by |",
        "| --- | --- | --- | ---: | ---: | ---: | --- | ---: | ---: |",
    ]
    for name, methods in data["bands"].items():
        for method, metrics in methods.items():
            for metric, f in metrics.items():
                for sabotage in [*f["proven_by"], *f["tripped_by"]]:
                    values = f[f"sabotaged_{sabotage}"]
                    side = "below" if values[0] < f["floor"] else "above"
                    kind = "" if sabotage in f["proven_by"] else " (trips, < margin)"
                    lines.append(f"| {name} | {method} | {metric} | [{f['floor']:.3f}, {f['ceiling']:.3f}] | "
                                 f"{f['mean']:.3f} ± {f['sd']:.3f} ({len(f['values'])}) | {f['margin']:.3f} | "
                                 f"{sabotage}{kind} | {min(values):.3f} – {max(values):.3f} | "
                                 f"{min(guard.distance_outside(v, f) for v in values):.3f} {side} |")
    return lines


def render_table(data: dict) -> str:
    """tests/regression_floors.md: the sabotage table, then the metrics no sabotage proves."""
    n = len(data["measured_seeds"])
    lines = [
        "# Extrapolation regression bands and the sabotages that prove them",
        "",
        "Generated by `python tools/refresh_floors.py --write` from `tests/regression_floors.toml` (how each",
        "band was set is written there); `tests/test_regression_guard.py` checks this table is that file's view.",
        f"Band = [min(mean - margin, lowest seed), max(mean + margin, highest seed)] over {n} seeds, margin = "
        f"max({data['sd_multiplier']} sd, {data['min_margin']});",
        f"each sabotage is run at seeds {data['sabotage_seeds']} with one defining step broken, and proves the band when",
        "the metric lands at least one margin outside it at every one of them (CI reruns seed "
        f"{data['guard_seed']}); one marked \"trips\" lands outside at every seed, by less than the margin at some.",
        "",
        *sabotage_table(data),
        "",
        "Sabotages: " + "; ".join(f"`{name}`: {s.what}" for name, s in sabotages.SABOTAGES.items()) + ".",
        "",
        "Not guarded (no sabotage lands a margin outside a band that holds):",
        "",
        "| fixture | method | metric | mean | sd | would-be band | reason |",
        "| --- | --- | --- | ---: | ---: | ---: | --- |",
    ]
    for name, methods in data["dropped"].items():
        for method, metrics in methods.items():
            for metric, f in metrics.items():
                lines.append(f"| {name} | {method} | {metric} | {f['mean']:.3f} | {f['sd']:.3f} | "
                             f"[{f['floor']:.3f}, {f['ceiling']:.3f}] | {f['reason']} |")
    return "\n".join(lines) + "\n"


def print_diff(old: dict | None, new: dict) -> None:
    print(f"{'fixture/method':<24} {'metric':<24} {'old floor':>9} {'new floor':>9} {'change':>8}   mean ± sd (seeds)   proven by")
    for section in ("bands", "dropped"):
        for name, methods in new[section].items():
            for method, metrics in methods.items():
                for metric, fields in metrics.items():
                    try:
                        before = float(old["bands"][name][method][metric]["floor"])  # type: ignore[index]
                    except (KeyError, TypeError):
                        before = None
                    now = f"{fields['floor']:>9.3f}" if section == "bands" else f"{'dropped':>9}"
                    change = "new" if before is None else "" if section == "dropped" else f"{fields['floor'] - before:+.3f}"
                    proof = ", ".join(f"{n} {min(fields[f'sabotaged_{n}']):.2f}..{max(fields[f'sabotaged_{n}']):.2f}"
                                      for n in fields["proven_by"]) or fields["reason"]
                    print(f"{name + '/' + method:<24} {metric:<24} {'-' if before is None else f'{before:.3f}':>9} {now} "
                          f"{change:>8}   {fields['mean']:.3f} ± {fields['sd']:.3f} ({len(fields['values'])})   {proof}")


def packages() -> str:
    names = ("torch", "numpy", "mujoco", "gymnasium", "stable-baselines3")
    return ", ".join(f"{n} {metadata.version(n)}" for n in names)


# ----------------------------------------------------------------------------- fixtures


def demos_command(entry: dict) -> str:
    return f"python -m genil demos --task {entry['task']} --preset {entry['preset']} --demo-seeds {entry['demo_seed']} --cache-dir <tmp>"


def manifest_entry(old: dict, path: Path, generated_by: str) -> dict:
    """The manifest entry of the demo file ``path`` made for fixture entry ``old`` (task, preset, demo_seed kept)."""
    from genil.core.data import DemoSet

    demo_set = DemoSet.load(path)
    task, preset_name, demo_seed = old["task"], old["preset"], old["demo_seed"]
    entry = {key: old[key] for key in ("task", "preset", "demo_seed", "file", "why") if key in old}
    entry.update({
        "bytes": path.stat().st_size,
        "sha256": file_sha256(path),
        "command": demos_command(old),
        "demos_key": demos_key(get_task(task), preset(preset_name, task).demos, demo_seed),
        "demos_code_version": DEMOS_CODE_VERSION,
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
    })
    return dict(sorted(entry.items()))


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


def regenerate_fixtures(names, write: bool, log) -> int:
    """Record each fixture's demos afresh in a temporary cache; compare with (and optionally replace) the committed file."""
    fixtures = dict(guard.manifest()["fixtures"])
    changed = 0
    with tempfile.TemporaryDirectory(prefix="genil-fixtures-") as tmp:
        for name in names:
            old = fixtures[name]
            log(f"{name}: {demos_command(old)}")
            subprocess.run([sys.executable, "-m", "genil", "demos", "--task", old["task"], "--preset", old["preset"],
                            "--demo-seeds", str(old["demo_seed"]), "--cache-dir", str(Path(tmp) / "cache"),
                            "--results-dir", str(Path(tmp) / "results"), "--quiet"], check=True, cwd=guard.ROOT)
            made = next((Path(tmp) / "cache" / "demos" / old["task"]).glob(f"{old['demos_key']}*/demos.npz"), None)
            made = made or next((Path(tmp) / "cache" / "demos" / old["task"]).glob("*/demos.npz"))
            entry = manifest_entry(old, made, code_version())
            committed = guard.DATA_DIR / old["file"]
            same = committed.is_file() and same_content(made, committed)
            changed += not same
            print(f"{name}: recorded {entry['sha256'][:16]}… ({entry['bytes']} bytes) — "
                  + ("same arrays and header as the committed fixture (only the recording time differs); kept"
                     if same else "DIFFERS from the committed fixture"))
            if write and not same:
                atomic_write(committed, lambda t, made=made: shutil.copyfile(made, t))
                committed.chmod(0o644)
                fixtures[name] = entry
    if write and changed:
        write_json(guard.MANIFEST, {"format": "genil-test-fixtures", "version": 2, "fixtures": fixtures})
        print(f"wrote {guard.MANIFEST}; now refresh the floors: {guard.REMEASURE}")
    return 0


# ----------------------------------------------------------------------------- main


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=DEFAULT_SEEDS,
                        help=f"seeds 0..N-1 measured per (fixture, method) (default {DEFAULT_SEEDS}, at least 10)")
    parser.add_argument("--fixtures", nargs="+", default=None, help="measure only these fixtures (a dry run)")
    parser.add_argument("--methods", nargs="+", default=None, help="measure only these methods (a dry run)")
    parser.add_argument("--write", action="store_true", help="write the new floors (or fixtures) instead of only printing")
    parser.add_argument("--regenerate-fixtures", action="store_true", help="re-record tests/data/*.npz instead of floors")
    parser.add_argument("--readme-table", action="store_true",
                        help="print docs/ci-guard.md's sabotage table from the floors file (paste it between its markers)")
    args = parser.parse_args(argv)
    if args.readme_table:
        print("\n".join(sabotage_table(guard.load_floors())))
        return 0

    import torch

    torch.set_num_threads(1)

    def log(message: str) -> None:
        print(message, file=sys.stderr, flush=True)

    old = guard.load_floors() if guard.FLOORS.is_file() else None
    if args.regenerate_fixtures:
        return regenerate_fixtures(args.fixtures or guard.fixture_names(), args.write, log)
    if args.seeds < 10:
        parser.error("--seeds must be >= 10: the floors rest on the seed-to-seed sd")
    guarded = guard.guarded_pairs()
    pairs = [(f, m) for f, m in guarded if (not args.fixtures or f in args.fixtures) and (not args.methods or m in args.methods)]
    if args.write and pairs != guarded:
        parser.error("--write needs every guarded (fixture, method): drop --fixtures / --methods")
    guard_seed = int((old or {}).get("guard_seed", 0))
    sabotage_seeds = list(range(SABOTAGE_SEEDS))
    new = {
        "version": int((old or {}).get("version", 0)) + 1,
        "guard_seed": guard_seed,
        "sabotage_seeds": sabotage_seeds,
        "sd_multiplier": guard.SD_MULTIPLIER,
        "min_margin": guard.MIN_MARGIN,
        "measured_seeds": list(range(args.seeds)),
        "measured_code_version": code_version(),
        "measured_on": f"{time.strftime('%Y-%m-%d')}, {platform.machine()}, {platform.processor() or 'cpu'}, "
                       f"python {platform.python_version()}",
        "measured_packages": packages(),
        "bands": {},
        "dropped": {},
    }
    for name, method in pairs:
        bands, dropped = measure_pair(name, method, range(args.seeds), sabotage_seeds, log)
        for section, entry in (("bands", bands), ("dropped", dropped)):
            if entry:
                new[section].setdefault(name, {})[method] = entry
    new["measured_sources"] = guard.guarded_sources()
    new["measured_source_sha256"] = guard.sources_hash(new["measured_sources"])
    if old and old.get("measured_source_sha256") not in (None, new["measured_source_sha256"]):
        print(f"sources changed since the last measurement ({old['measured_source_sha256']} -> {new['measured_source_sha256']})")
    print_diff(old, new)
    if args.write:
        atomic_write(guard.FLOORS, lambda tmp: tmp.write_text(render(new)))
        atomic_write(TABLE, lambda tmp: tmp.write_text(render_table(new)))
        print(f"wrote {guard.FLOORS} (version {new['version']}) and {TABLE}")
    else:
        print("(not written; pass --write to replace tests/regression_floors.toml and .md)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
