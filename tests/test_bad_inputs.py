"""Bad input: each is refused with one clear ``error:`` line naming the input and the fix (CLI: exit 2, no
traceback; API: a ``GenilError``), before any compute where the input allows, and nothing stored changes
(checksums of every stored file before and after). Also: what is not an error but is stored correctly
(extra table columns kept, the umask honoured, missing Table 1 values named).

Every run here uses the committed demo fixture (``tests/data``) pre-seeded in a fresh cache.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import stat
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from test_imports import write_folder
from test_reliability import TASK, workspace

from ablations import sweep
from genil.cli import main
from genil.core.data import DemoSet, StateOnlyDemos, Trajectory
from genil.core.tasks import get_task
from genil.demos.importers import import_demos, imported_dir
from genil.infra.errors import GenilError
from genil.infra.progress import make_log
from genil.infra.results import RUN_COLUMNS, RUN_KEY, read_table, table_path, upsert
from genil.infra.store import file_sha256
from genil.methods.genil import GenIL
from genil.methods.registry import preset, resolve_config
from genil.runs.runner import check_horizon
from genil.runs.variants import register_variant
from paper_figures.__main__ import main as figures_main
from tools import regression_guard as guard


def _edit_demo_file(source: Path, target: Path, edit: Callable[[dict, dict], None]) -> Path:
    """Copy a demo file with ``edit(header, arrays)`` applied (the arrays are writable copies)."""
    with np.load(source) as archive:
        arrays = {k: np.array(v) for k, v in archive.items()}
    header = json.loads(arrays["header"].tobytes())
    edit(header, arrays)
    arrays["header"] = np.frombuffer(json.dumps(header).encode(), dtype=np.uint8)
    target.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(target, **arrays)
    return target


def _set(header, arrays, **changes):
    for key, change in changes.items():
        arrays[key] = change(arrays[key])


def _demo_file(edit: Callable[[dict, dict], None]) -> Callable[[Path], None]:
    def load(store: Path) -> None:
        path = _edit_demo_file(guard.fixture_path(f"{TASK}_smoke"), store / "inputs" / "demos.npz", edit)
        DemoSet.load(path)

    return load


def _truncated(store: Path) -> None:
    path = store / "inputs" / "demos.npz"
    path.parent.mkdir(parents=True, exist_ok=True)
    data = guard.fixture_path(f"{TASK}_smoke").read_bytes()
    path.write_bytes(data[: len(data) * 2 // 3])
    DemoSet.load(path)


def _with_value(array: np.ndarray, index: tuple, value: float) -> np.ndarray:
    array[index] = value
    return array


def _mismatched_demos_to_genil(store: Path) -> None:
    committed = DemoSet.load(guard.fixture_path(f"{TASK}_smoke"))
    bad = committed.trajectories[committed.bad].observations
    good = committed.trajectories[committed.good].observations[:, :11]
    GenIL().fit(StateOnlyDemos(TASK, bad, good), get_task(TASK), preset("smoke", TASK), np.random.default_rng(0),
                make_log(quiet=True))


def _other_task(store: Path) -> None:
    path = store / "inputs" / "hopper.npz"
    path.parent.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(guard.fixture_path("hopper_smoke"), path)
    DemoSet.load(path).check_task(TASK, get_task(TASK).observation_shape, str(path))


def _table_without(column: str) -> Callable[[Path], None]:
    def corrupt(store: Path) -> None:
        path = table_path(store / "results", "smoke")
        read_table(path).drop(columns=[column]).to_parquet(path, index=False)

    return corrupt


def _garbage_table(store: Path) -> None:
    table_path(store / "results", "smoke").write_bytes(b"PAR1 this is not a parquet file")


def _under_a_file(store: Path) -> None:
    (store / "a-file").write_text("a regular file, so nothing can be created below it (even as root)")


RUN = ["run", "--task", TASK, "--method", "genil", "--seed", "0", "--preset", "smoke"]
TREX = ["run", "--task", TASK, "--method", "trex", "--preset", "smoke"]


def _runs(store: Path) -> Path:
    return table_path(store / "results", "smoke")


def _rewrite_table(edit: Callable[[pd.DataFrame], pd.DataFrame]) -> Callable[[Path], None]:
    """Rewrite the stored runs table (not its CSV view) as a hand edit or another tool would."""
    def damage(store: Path) -> None:
        edit(read_table(_runs(store), ())).to_parquet(_runs(store), index=False)

    return damage


def _into_directory(path: Path) -> None:
    path.unlink(missing_ok=True)
    path.mkdir()
    (path / "left-here").write_text("a directory where a file is expected")


def _cached_demos(store: Path) -> Path:
    return next((store / "cache" / "demos").rglob("demos.npz"))


def _run_stored_under_another_config(store: Path) -> None:
    row = {"preset": "smoke", "task": TASK, "method": "genil", "variant": "default", "demonstrator": 0, "seed": 0, "trial": 0,
           "stage": "extrapolation", "metric": "spearman", "value": 0.9, "config_hash": "older-code", "code_version": "old"}
    upsert(_runs(store), pd.DataFrame([row], columns=list(RUN_COLUMNS)), RUN_KEY, RUN_COLUMNS)


def _variant_registered(store: Path) -> None:
    config = resolve_config("smoke", TASK, ["genetic.n_offspring=24"])
    register_variant(store / "results", "mine", config, ("genetic", "snippets", "reward", "demos", "policy"))


def _trajectory(rewards: Sequence[float], checkpoint: int) -> Trajectory:
    r = np.asarray(rewards, dtype=np.float64)
    return Trajectory(np.zeros((len(r), 3), np.float32), np.zeros((len(r), 1), np.float32), r, checkpoint=checkpoint)


def _inverting_horizon(store: Path) -> None:
    """A bad demo that scores early, a good one that scores steadily: over 10 steps the bad one looks better."""
    demos = DemoSet(TASK, (_trajectory([10.0] * 5 + [0.0] * 95, 8), _trajectory([1.0] * 100, 36),
                           _trajectory([0.5] * 100, 0)), bad=0, good=1, unseen=(2,))
    check_horizon(demos, 10)


def _import_folder(edit: Callable[[Path, dict], None]) -> Callable[[Path], None]:
    """Import a folder of the fixture's episodes as set ``probe``, with ``edit(folder, manifest)`` applied first."""
    def attempt(store: Path) -> None:
        folder = write_folder(store / "inputs" / "episodes", DemoSet.load(guard.fixture_path(f"{TASK}_smoke")), 3)
        manifest = json.loads((folder / "manifest.json").read_text())
        edit(folder, manifest)
        (folder / "manifest.json").write_text(json.dumps(manifest))
        import_demos(TASK, str(folder), "probe", store / "cache")

    return attempt


def _complex_observations(folder: Path, manifest: dict) -> None:
    path = folder / manifest["episodes"][0]["file"]
    with np.load(path) as archive:
        arrays = dict(archive)
    np.savez(path, **{**arrays, "observations": arrays["observations"].astype(np.complex64)})


def _copied_episode(folder: Path, manifest: dict) -> None:
    """The third episode again, under another file name and another (checkpoint, episode)."""
    shutil.copyfile(folder / manifest["episodes"][2]["file"], folder / "copy.npz")
    manifest["episodes"].append({**manifest["episodes"][2], "file": "copy.npz", "episode": 99})


def _truncated_import(store: Path) -> None:
    _import_folder(lambda folder, manifest: None)(store)
    path = imported_dir(store / "cache", TASK, "probe") / "demos.npz"
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])


def _genil(argv: list[str], cache: str, results: str) -> int:
    views = ("leaderboard", "compare")  # they read the tables only: no cache
    return main([*argv, *(() if argv[0] in views else ("--cache-dir", cache)), "--results-dir", results, "--quiet"])


def _sweep(argv: list[str], cache: str, results: str) -> int:
    return sweep.main([*argv, "--cache-dir", cache, "--results-dir", results, "--quiet"])


def _figures(argv: list[str], cache: str, results: str) -> int:
    return figures_main([*argv, "--results-dir", results, "--out", str(Path(results).parent / "figures")])


@dataclass(frozen=True)
class BadInput:
    """One bad input: ``cli`` arguments (exit 2 expected) or an ``api`` call (GenilError expected)."""

    name: str
    message: str  # regex the error must match
    cli: list[str] | None = None
    api: Callable[[Path], None] | None = None
    setup: Callable[[Path], None] | None = None  # damage made before the "stored" snapshot (it is the bad input)
    dirs: tuple[str, str] = ("cache", "results")  # --cache-dir and --results-dir, relative to the store
    entry: Callable[[list[str], str, str], int] = _genil  # the command line ``cli`` is given to


def _ga(field: str, value: str, message: str) -> BadInput:
    return BadInput(f"genetic.{field}={value}", re.escape(f"genetic.{field} {message}"), cli=[*RUN, "--set", f"genetic.{field}={value}"])


BAD_INPUTS = [
    BadInput("truncated demo file", r"demo file .* is truncated or corrupt .*regenerate it with `python -m genil demos`", api=_truncated),
    BadInput("wrong-version demo file", r"has demo format version 99, this code reads version 1; regenerate it",
             api=_demo_file(lambda h, a: h.update(version=99))),
    BadInput("not a demo file", r"is not a genil demo file", api=_demo_file(lambda h, a: h.update(format="something-else"))),
    BadInput("mismatched observation shapes between the two demos (file)", r"mixes observation shapes \[\(11,\), \(17,\)\]",
             api=_demo_file(lambda h, a: _set(h, a, observations_1=lambda x: x[:, :11]))),
    BadInput("mismatched observation shapes between the two demos (given to a method)",
             r"has observations of shape \(11,\).*all trajectories must come from one task", api=_mismatched_demos_to_genil),
    BadInput("demos of another task", r"holds demos of task 'hopper', not 'halfcheetah'", api=_other_task),
    BadInput("NaN state", r"has a NaN or infinite observation at step 5",
             api=_demo_file(lambda h, a: _set(h, a, observations_0=lambda x: _with_value(x, (5, 3), np.nan)))),
    BadInput("inf state", r"has a NaN or infinite observation at step 10",
             api=_demo_file(lambda h, a: _set(h, a, observations_4=lambda x: _with_value(x, (10, 0), np.inf)))),
    BadInput("empty trajectory", r"trajectory .* is empty; record at least one step",
             api=_demo_file(lambda h, a: _set(h, a, observations_2=lambda x: x[:0], actions_2=lambda x: x[:0],
                                               rewards_2=lambda x: x[:0]))),
    BadInput("trajectories shorter than the snippet length", r"snippets\.min_length 5000 is longer than all but 0 of the 14 trajectories",
             cli=[*RUN, "--set", "snippets.min_length=5000", "--set", "snippets.max_length=5000"]),
    BadInput("unknown task", r"unknown task 'humanoid'", cli=["run", "--task", "humanoid", "--method", "genil"]),
    BadInput("unknown method", r"unknown method 'gail'", cli=["run", "--task", TASK, "--method", "gail"]),
    BadInput("unknown preset", r"unknown preset 'tiny'; choose one of: smoke, small, paper",
             cli=["run", "--task", TASK, "--method", "genil", "--preset", "tiny"]),
    _ga("n_offspring", "0", "must be an integer >= 1, got 0"),
    _ga("n_ranks", "1", "must be an integer >= 2, got 1"),
    _ga("crossover_step", "0", "must be an integer >= 1, got 0"),
    _ga("p_crossover", "1.5", "must be a finite number in [0, 1], got 1.5"),
    _ga("p_mutation", "-0.1", "must be a finite number in [0, 1], got -0.1"),
    _ga("interval_halfwidth", "0.75",
        "must be a finite number in (0, 0.5] (so that the intervals [k - h, k + h] do not overlap), got 0.75"),
    _ga("max_attempts", "0", "must be an integer >= 1, got 0"),
    BadInput("reward.hidden_size too wide for any machine", r"reward\.hidden_size must be an integer in \[1, 65536\]",
             cli=[*RUN, "--set", "reward.hidden_size=99999999999999999999999"]),
    BadInput("genetic.p_crossover=0 (in range, but breeds nothing)", r"genetic\.p_crossover is 0, so no offspring can ever be made",
             cli=[*RUN, "--set", "genetic.p_crossover=0"]),
    BadInput("genetic.max_attempts too small to fill the intervals", r"genetic selection accepted \d+ of 12 offspring in 1 attempts; unfilled intervals",
             cli=[*RUN, "--set", "genetic.max_attempts=1"]),
    BadInput("mistyped value", r"override genetic\.n_offspring='twelve': expected a value of type int",
             cli=[*RUN, "--set", "genetic.n_offspring=twelve"]),
    BadInput("reward.learning_rate=0", r"reward\.learning_rate must be a finite number > 0, got 0\.0",
             cli=[*RUN, "--set", "reward.learning_rate=0"]),
    BadInput("unwritable results directory", r"results directory .*/a-file/results is not writable \(Not a directory\)",
             cli=RUN, setup=_under_a_file, dirs=("cache", "a-file/results")),
    BadInput("unwritable cache directory", r"cache directory .*/a-file/cache is not writable \(Not a directory\)",
             cli=RUN, setup=_under_a_file, dirs=("a-file/cache", "results")),
    BadInput("results table with a missing column", r"runs\.parquet is missing column\(s\) \['value'\]",
             cli=["run", "--task", TASK, "--method", "trex", "--preset", "smoke"], setup=_table_without("value")),
    BadInput("unreadable results table", r"results table .*runs\.parquet cannot be read .*restore it or delete it",
             cli=["run", "--task", TASK, "--method", "trex", "--preset", "smoke"], setup=_garbage_table),
    # Tracebacks an outside probe found (now refused before any compute):
    BadInput("seed beyond int64", r"--seed: a seed must be an integer in 0\.\.\d+, got 99999999999999999999999",
             cli=[*RUN, "--seed", "99999999999999999999999"]),
    BadInput("policy.ppo.batch_size=1", r"policy\.ppo\.batch_size must be an integer >= 2 \(SB3 normalises advantages per batch\), got 1", cli=[*RUN, "--set", "policy.ppo.batch_size=1"]),
    BadInput("policy.ppo.n_steps=1", r"policy\.ppo\.n_steps must be an integer >= 2 \(a rollout needs more than one step\), got 1", cli=[*RUN, "--set", "policy.ppo.n_steps=1"]),
    BadInput("policy.ppo.learning_rate=inf", r"policy\.ppo\.learning_rate must be a finite number > 0, got inf",
             cli=[*RUN, "--set", "policy.ppo.learning_rate=inf"]),
    BadInput("demos.ppo.clip_range=nan", r"demos\.ppo\.clip_range must be a finite number > 0, got nan",
             cli=[*RUN, "--set", "demos.ppo.clip_range=nan"]),
    BadInput("policy.control_cost_weight=inf", r"policy\.control_cost_weight must be a finite number >= 0, got inf",
             cli=[*RUN, "--set", "policy.control_cost_weight=inf"]),
    BadInput("bc.learning_rate=inf", r"bc\.learning_rate must be a finite number > 0, got inf",
             cli=[*RUN, "--set", "bc.learning_rate=inf"]),
    BadInput("demo header without unseen", r"header has no 'unseen'; regenerate it",
             api=_demo_file(lambda h, a: h.pop("unseen"))),
    BadInput("demo header without observation_shape", r"header has no 'observation_shape'; regenerate it",
             api=_demo_file(lambda h, a: h.pop("observation_shape"))),
    BadInput("trajectory header with an extra key", r"trajectory 2's header has keys \[.*'extra'.*\], expected",
             api=_demo_file(lambda h, a: h["trajectories"][2].update(extra=1))),
    BadInput("trajectory checkpoint 'eight'", r"trajectory 3's 'checkpoint' must be an integer, got 'eight'",
             api=_demo_file(lambda h, a: h["trajectories"][3].update(checkpoint="eight"))),
    BadInput("cached demos.npz is a directory", r"the cached demo file .*demos\.npz is a directory; move it away",
             cli=RUN, setup=lambda store: _into_directory(_cached_demos(store))),
    BadInput("text in the value column (run)", r"column\(s\) \['value'\] must hold numbers, found e\.g\.",
             cli=TREX, setup=_rewrite_table(lambda t: t.assign(value=t["value"].astype(str)))),
    BadInput("text in the value column (leaderboard)", r"column\(s\) \['value'\] must hold numbers",
             cli=["leaderboard", "--preset", "smoke"], setup=_rewrite_table(lambda t: t.assign(value=t["value"].astype(str)))),
    BadInput("text in the value column (compare)", r"column\(s\) \['value'\] must hold numbers",
             cli=["compare", "--a", "genil", "--b", "trex", "--metric", "spearman", "--preset", "smoke"],
             setup=_rewrite_table(lambda t: t.assign(value=t["value"].astype(str)))),
    BadInput("text in the value column (paper_figures)", r"column\(s\) \['value'\] must hold numbers",
             cli=["table1", "--preset", "smoke"], entry=_figures,
             setup=_rewrite_table(lambda t: t.assign(value=t["value"].astype(str)))),
    BadInput("runs.parquet is a directory", r"results table .*runs\.parquet is a directory, not a table",
             cli=TREX, setup=lambda store: _into_directory(_runs(store))),
    BadInput("compare --bootstrap-seed -1", r"--bootstrap-seed: a seed must be an integer in 0\.\.\d+, got -1",
             cli=["compare", "--a", "genil", "--b", "trex", "--preset", "smoke", "--bootstrap-seed", "-1"]),
    BadInput("leaderboard --bootstrap-seed -1", r"--bootstrap-seed: a seed must be an integer in 0\.\.\d+, got -1",
             cli=["leaderboard", "--preset", "smoke", "--bootstrap-seed", "-1"]),
    BadInput("sweep --heartbeat inf", r"--heartbeat must be a number of seconds in \(0, 3600\], got inf",
             cli=["--task", TASK, "--heartbeat", "inf"], entry=_sweep),
    BadInput("sweep --set on a searched parameter", r"--set genetic\.n_offspring=10: the sweep searches genetic\.n_offspring",
             cli=["--task", TASK, "--set", "genetic.n_offspring=10"], entry=_sweep),
    # Silent nonsense an outside probe found (now refused):
    BadInput("changed config labelled default", r"variant 'default' names the preset's own configuration, but this run "
             r"changes genetic\.n_offspring=24", cli=[*RUN, "--set", "genetic.n_offspring=24", "--variant", "default"]),
    BadInput("the same --set key twice", r"override genetic\.n_offspring is given twice \('24' and '12'\); give it once",
             cli=[*RUN, "--set", "genetic.n_offspring=24", "--set", "genetic.n_offspring=12"]),
    BadInput("a variant label given to another config", r"variant 'mine' of halfcheetah already names another "
             r"configuration .*genetic\.n_offspring=24.*this run has genetic\.n_offspring=16",
             cli=[*RUN, "--set", "genetic.n_offspring=16", "--variant", "mine"], setup=_variant_registered),
    BadInput("a run stored under another config hash", r"holds variant 'default' of smoke/halfcheetah/genil/0/0 with config "
             r"hash older-code, but this run has config hash \w+: one variant label names one configuration",
             cli=RUN, setup=_run_stored_under_another_config),
    BadInput("--seeds 11 11", r"--seeds lists 11 more than once; give each once",
             cli=["grid", "--tasks", TASK, "--methods", "genil", "--seeds", "11", "11", "--jobs", "2", "--preset", "smoke"]),
    BadInput("snippets.n_pairs=1", r"snippets\.n_pairs must be an integer >= 10", cli=[*RUN, "--set", "snippets.n_pairs=1"]),
    BadInput("policy.max_episode_steps=1", r"policy\.max_episode_steps must be an integer >= 10 or None",
             cli=[*RUN, "--set", "policy.max_episode_steps=1"]),
    BadInput("an evaluation horizon that inverts the normalised score", r"over policy\.max_episode_steps=10 steps the good "
             r"demo's return \(10\.0\) is not above the bad demo's \(50\.0\)", api=_inverting_horizon),
    BadInput("demos.unseen_checkpoints=0,12,12,12", r"demos\.unseen_checkpoints must not repeat a checkpoint",
             cli=[*RUN, "--set", "demos.unseen_checkpoints=0,12,12,12"]),
    BadInput("a duplicated unseen index in a demo file", r"the bad, good and unseen trajectories must be distinct .*each "
             r"index may appear once", api=_demo_file(lambda h, a: h.update(unseen=[2, 3, 3]))),
    BadInput("duplicate rows in runs.parquet", r"runs\.parquet has 4 rows that share a key .*drop_duplicates",
             cli=["leaderboard", "--preset", "smoke"], setup=_rewrite_table(lambda t: pd.concat([t, t.head(2)]))),
    # Faults an outside probe found (now refused, nothing changed):
    BadInput("LEADERBOARD.md is a directory", r"results/smoke/LEADERBOARD\.md is a directory, so the file cannot be "
             r"written there; move it away", cli=["leaderboard", "--preset", "smoke"],
             setup=lambda store: _into_directory(store / "results" / "smoke" / "LEADERBOARD.md")),
    BadInput("imported checkpoint beyond int64", r"manifest\.json episode 2: checkpoint 10{30} is out of range; it must "
             r"be an integer in -1\.\.9223372036854775807",
             api=_import_folder(lambda folder, manifest: manifest["episodes"][2].update(checkpoint=10**30))),
    BadInput("imported complex64 observations", r"ck\d+_ep\d+\.npz: observations must be a real numeric \(integer or "
             r"float\) array, got an array of dtype complex64", api=_import_folder(_complex_observations)),
    BadInput("the same episode imported under two file names", r"copy\.npz and ck\d+_ep\d+\.npz hold the same episode "
             r"\(identical observations, actions and rewards\); copies would be scored as different trajectories",
             api=_import_folder(_copied_episode)),
    BadInput("a truncated imported demos.npz", r"imported/probe/demos\.npz is truncated or corrupt .*import it again with "
             r"`python -m genil demos import --task halfcheetah --from PATH --name probe --replace`",
             cli=[*TREX, "--demos", "probe"], setup=_truncated_import),
    # Data that was lost (now refused, nothing overwritten):
    BadInput("runs.csv present but runs.parquet missing", r"runs\.parquet is missing but its CSV view runs\.csv is there",
             cli=TREX, setup=lambda store: _runs(store).unlink()),
    BadInput("parameters.csv present but parameters.parquet missing", r"parameters\.parquet is missing but its CSV view "
             r"parameters\.csv is there", cli=[*RUN, "--set", "genetic.n_offspring=24"],
             setup=lambda store: _runs(store).with_name("parameters.csv").write_text("preset,task\n")),
    BadInput("a fractional demonstrator in runs.parquet", r"column\(s\) \['demonstrator'\] must hold whole numbers, found "
             r"e\.g\. \{'demonstrator': \[0\.5\]\}", cli=["leaderboard", "--preset", "smoke"],
             setup=_rewrite_table(lambda t: t.assign(demonstrator=t["demonstrator"].astype(float).where(t.index > 0, 0.5)))),
]


@pytest.fixture(scope="module")
def store_template(tmp_path_factory):
    """A cache with the fixture demos and a results table holding earlier rows: what must never be lost."""
    root = tmp_path_factory.mktemp("store")
    space = workspace(root)
    earlier = pd.DataFrame(
        [{"preset": "smoke", "task": "hopper", "method": m, "variant": "default", "demonstrator": 0, "seed": s, "trial": 0,
          "stage": "extrapolation", "metric": "spearman", "value": 0.5 + 0.1 * s, "config_hash": "earlier",
          "code_version": "earlier"} for m in ("genil", "trex") for s in range(3)],
        columns=list(RUN_COLUMNS),
    )
    upsert(table_path(space.results, "smoke"), earlier, RUN_KEY, RUN_COLUMNS)
    return root


def _snapshot(root: Path) -> dict[str, str]:
    return {str(p.relative_to(root)): file_sha256(p) for p in root.rglob("*") if p.is_file() and not p.name.endswith(".lock")}


def test_the_bad_input_table_has_every_kind_the_issue_lists():
    assert len(BAD_INPUTS) >= 55 and len({case.name for case in BAD_INPUTS}) == len(BAD_INPUTS)
    genetic_fields = {"n_offspring", "n_ranks", "crossover_step", "p_crossover", "p_mutation", "interval_halfwidth", "max_attempts"}
    assert genetic_fields <= {case.name.split("=")[0].removeprefix("genetic.") for case in BAD_INPUTS}


@pytest.mark.parametrize("case", BAD_INPUTS, ids=[case.name for case in BAD_INPUTS])
def test_bad_input_is_refused_clearly_and_nothing_stored_is_lost(case, store_template, tmp_path, capsys):
    store = tmp_path / "store"
    shutil.copytree(store_template, store)
    if case.setup:
        case.setup(store)
    before = _snapshot(store)
    try:
        rows_before = read_table(_runs(store), ())
    except GenilError:  # the damaged table is the bad input
        rows_before = None
    if case.cli is not None:
        cache, results = (str(store / d) for d in case.dirs)
        code = case.entry(case.cli, cache, results)
        err = capsys.readouterr().err
        assert code == 2, err
        assert err.startswith("error: ") and err.count("\n") == 1 and "Traceback" not in err
        message = err.removeprefix("error: ").strip()
    else:
        with pytest.raises(GenilError) as raised:
            case.api(store)
        message = str(raised.value)
    print(f"| {case.name} | {message} |")
    assert re.search(case.message, message), message
    after = _snapshot(store)
    lost = {path for path, digest in before.items() if after.get(path) != digest}
    assert not lost, f"{case.name}: stored files lost or changed: {sorted(lost)}"
    if rows_before is not None:
        pd.testing.assert_frame_equal(read_table(_runs(store), ()), rows_before)


# ----------------------------------------------------------------------------- not errors, but stored correctly


def _rows(n: int, value: float, metric: str = "spearman", task: str = TASK) -> pd.DataFrame:
    return pd.DataFrame([{"preset": "smoke", "task": task, "method": "genil", "variant": "default", "demonstrator": 0,
                          "seed": s,
                          "trial": 0, "stage": "extrapolation", "metric": metric, "value": value,
                          "config_hash": f"h{s}", "code_version": "test"} for s in range(n)], columns=list(RUN_COLUMNS))


def test_an_extra_column_in_the_table_is_kept_by_the_next_upsert(tmp_path):
    path = table_path(tmp_path, "smoke")
    upsert(path, _rows(3, 0.5), RUN_KEY, RUN_COLUMNS)
    read_table(path).assign(note=["checked", "", "odd seed"]).to_parquet(path, index=False)
    merged = upsert(path, _rows(3, 0.7, "kendall"), RUN_KEY, RUN_COLUMNS)
    assert list(merged.columns) == [*RUN_COLUMNS, "note"] and len(merged) == 6
    kept = read_table(path).set_index(["metric", "seed"])["note"]
    assert [kept[("spearman", s)] for s in range(3)] == ["checked", "", "odd seed"]
    assert kept.loc["kendall"].isna().all()
    assert "note" in pd.read_csv(path.with_suffix(".csv")).columns


@pytest.mark.parametrize(("umask", "mode"), [(0o022, 0o644), (0o002, 0o664), (0o077, 0o600)])
def test_atomic_writes_honour_the_umask(tmp_path, umask, mode):
    previous = os.umask(umask)
    try:
        upsert(table_path(tmp_path, "smoke"), _rows(2, 0.5), RUN_KEY, RUN_COLUMNS)
    finally:
        os.umask(previous)
    written = [table_path(tmp_path, "smoke"), table_path(tmp_path, "smoke").with_suffix(".csv")]
    assert [stat.S_IMODE(p.stat().st_mode) for p in written] == [mode, mode]


def test_table1_names_the_policies_without_a_finite_value(tmp_path, capsys):
    rows = pd.concat([_rows(2, 100.0, "return_mean"), _rows(2, np.nan, "return_mean", "hopper")], ignore_index=True)
    upsert(table_path(tmp_path, "smoke"), rows.assign(stage="policy"), RUN_KEY, RUN_COLUMNS)
    assert figures_main(["table1", "--preset", "smoke", "--results-dir", str(tmp_path), "--out", str(tmp_path / "f")]) == 0
    text = (tmp_path / "f" / "table1_smoke.md").read_text()
    assert "Not counted in n (no finite value): hopper/genil: 2 of 2 policies have no finite return_mean (seeds 0, 1)" in text
    assert "table1: hopper/genil: 2 of 2 policies" in capsys.readouterr().err
