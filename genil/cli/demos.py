"""``python -m genil demos`` and its subcommands: train and report demonstrators; import, export, archive, restore demo sets."""

from __future__ import annotations

import argparse
from pathlib import Path

from genil.cli.arguments import (
    DEMONSTRATOR_SEED,
    add_cache_dir,
    add_device,
    add_overrides,
    add_preset,
    add_results_dir,
    add_run_options,
    add_tasks,
    whole_number,
)
from genil.infra.errors import GenilError


def cmd_demos(args: argparse.Namespace) -> int:
    import pandas as pd

    from genil.core.tasks import get_task
    from genil.demos import demonstrator_table
    from genil.demos.training import check_order, demos_key, make_demo_sets, summarise
    from genil.infra.errors import check_unique
    from genil.infra.progress import make_log
    from genil.infra.provenance import code_version
    from genil.infra.store import check_writable
    from genil.methods.registry import resolve_config

    if args.task is None:
        raise GenilError("demos needs --task T (or `demos import --task T --from PATH --name NAME`)")
    config = resolve_config(args.preset, args.task, args.overrides)
    seeds = args.demo_seeds if args.demo_seeds is not None else list(range(config.demos.n_demonstrators))
    check_unique("--demo-seeds", seeds)
    check_writable(args.results_dir, "results directory")
    demo_sets = make_demo_sets([(config, d) for d in seeds], args.cache_dir, jobs=args.jobs,
                               torch_threads=args.torch_threads, quiet=args.quiet, check=False)
    task, version, log = get_task(args.task), code_version(), make_log(quiet=args.quiet)
    rows = [demonstrator_table.demonstrator_rows(args.preset, demo_set, config.demos, d,
                                            demos_key(task, config.demos, d), version)
            for d, demo_set in zip(seeds, demo_sets, strict=True)]
    demonstrator_table.record(args.results_dir, args.preset, pd.concat(rows, ignore_index=True))
    failures = []
    for d, demo_set in zip(seeds, demo_sets, strict=True):
        summary = summarise(demo_set)
        print(f"demonstrator {d}: bad checkpoint {summary['bad']['checkpoint']} return {summary['bad']['return']:.1f}; "
              f"good checkpoint {summary['good']['checkpoint']} return {summary['good']['return']:.1f}; "
              f"best unseen {max(u['return'] for u in summary['unseen']):.1f}; "
              f"best unseen / good {summary['room_above_good']:.2f}")
        print("  curve: " + ", ".join(f"{u['checkpoint']}: {u['return']:.0f}" for u in sorted(
            [summary["bad"], summary["good"], *summary["unseen"]], key=lambda u: (u["checkpoint"], u["episode"]))))
        try:
            check_order(demo_set, config.demos, log, d)
        except GenilError as error:
            failures.append(str(error))
    demonstrator_table.write_report(args.results_dir, args.preset)
    print(f"report: {args.results_dir / args.preset / 'demonstrators.md'}; figure: "
          f"python -m paper_figures demonstrators --preset {args.preset}")
    if failures:
        raise GenilError("; ".join(failures))
    return 0


def cmd_demos_import(args: argparse.Namespace) -> int:
    from genil.demos.importers import import_demos

    demo_set, path = import_demos(args.task, args.source, args.name, args.cache_dir, bad_episode=args.bad_episode,
                                  good_episode=args.good_episode, replace=args.replace)
    print(path)
    for role, t in (("bad", demo_set.trajectories[demo_set.bad]), ("good", demo_set.trajectories[demo_set.good])):
        print(f"{role:<4} {t.label}: return {t.episode_return:10.1f} ({len(t)} steps)")
    returns = [t.episode_return for t in demo_set.unseen_trajectories]
    print(f"unseen: {len(returns)} trajectories, returns {min(returns):.1f} to {max(returns):.1f}")
    print(f"use it with: python -m genil run --task {args.task} --method genil --demos {args.name}")
    return 0


def cmd_demos_export(args: argparse.Namespace) -> int:
    from genil.demos.export import export_demos
    from genil.methods.registry import resolve_config

    config = resolve_config(args.preset, args.task, args.overrides)
    manifest = export_demos(config, args.cache_dir, args.demo_seed, args.to)
    print(manifest.parent)
    print(f"import it elsewhere with: python -m genil demos import --task {args.task} --from {manifest.parent} "
          f"--name {args.task}-{args.preset}-demo{args.demo_seed}")
    return 0


def cmd_demos_archive(args: argparse.Namespace) -> int:
    from genil.demos.archive import archive_demos
    from genil.infra.errors import check_unique
    from genil.methods.registry import resolve_config

    check_unique("--demo-seeds", args.demo_seeds)
    config = resolve_config(args.preset, args.task, args.overrides)
    for path in archive_demos(config, args.cache_dir, args.results_dir, args.demo_seeds):
        print(path)
    print(f"commit them with the rows; elsewhere, `python -m genil demos restore --preset {args.preset} "
          f"--results-dir {args.results_dir}` puts them in the cache")
    return 0


def cmd_demos_restore(args: argparse.Namespace) -> int:
    from genil.demos.archive import restore_demos

    restored = restore_demos(args.cache_dir, args.results_dir, args.preset, None if args.task is None else [args.task])
    for path, copied in restored:
        print(f"{path}: {'restored' if copied else 'already cached, the same bytes'}")
    print(f"{sum(c for _, c in restored)} of {len(restored)} archived demo sets restored to {args.cache_dir}")
    return 0


def add_demos(sub) -> None:
    demos = sub.add_parser("demos", help="train the PPO demonstrators, record their demo sets (cached), report them")
    add_tasks(demos, "--task", help="the task (required)")
    demos.add_argument("--demo-seeds", nargs="+", type=DEMONSTRATOR_SEED, default=None,
                       help="demonstrator seeds (default: 0 .. demos.n_demonstrators - 1)")
    demos.add_argument("--jobs", type=whole_number("--jobs", 1, 1024), default=1,
                       help="demonstrators trained at once (default: 1)")
    add_run_options(demos)
    add_device(demos)
    add_overrides(demos)
    demos.set_defaults(func=cmd_demos)
    demos_sub = demos.add_subparsers(dest="demos_command", metavar="import | export | archive | restore")
    imports = demos_sub.add_parser("import", help="store trajectories you already have as a demo set NAME")
    add_tasks(imports, "--task", required=True)
    imports.add_argument("--from", dest="source", required=True, metavar="PATH",
                         help="a folder of .npz episodes with a manifest.json, or minari:<dataset id>")
    imports.add_argument("--name", required=True, help="the set's name, for run/grid --demos NAME")
    imports.add_argument("--bad-episode", type=int, default=None, help="Minari: the bad demo's episode id")
    imports.add_argument("--good-episode", type=int, default=None, help="Minari: the good demo's episode id")
    imports.add_argument("--replace", action="store_true", help="overwrite an imported set of the same name")
    add_cache_dir(imports)
    imports.set_defaults(func=cmd_demos_import)
    exports = demos_sub.add_parser("export", help="write a cached demo set as a folder `demos import` reads")
    add_tasks(exports, "--task", required=True)
    exports.add_argument("--demo-seed", type=DEMONSTRATOR_SEED, default=0, help="the demonstrator seed (default: 0)")
    add_preset(exports)
    add_overrides(exports, "the demos.* overrides the set was made with (repeatable)")
    exports.add_argument("--to", type=Path, required=True, metavar="DIR", help="a new (or empty) folder")
    add_cache_dir(exports)
    exports.set_defaults(func=cmd_demos_export)
    archive = demos_sub.add_parser("archive", help="copy cached demo sets to <results>/<preset>/demo_sets/, to commit "
                                                   "beside the rows they make")
    add_tasks(archive, "--task", required=True)
    archive.add_argument("--demo-seeds", nargs="+", type=DEMONSTRATOR_SEED, required=True, help="the demonstrator seeds")
    add_preset(archive)
    add_overrides(archive, "the demos.* overrides the sets were made with (repeatable)")
    add_results_dir(archive)
    add_cache_dir(archive)
    archive.set_defaults(func=cmd_demos_archive)
    restore = demos_sub.add_parser("restore", help="put the archived demo sets of --results-dir into the cache")
    add_tasks(restore, "--task", help="that task's only (default: every archived task)")
    add_preset(restore)
    add_results_dir(restore)
    add_cache_dir(restore)
    restore.set_defaults(func=cmd_demos_restore)


