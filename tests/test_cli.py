"""Bad input at the command line: one clear error line, exit status 2, nothing stored lost."""

import subprocess
import sys

import pytest

from genil.cli import main


def run_cli(capsys, *argv):
    code = main(list(argv))
    captured = capsys.readouterr()
    return code, captured.out, captured.err


@pytest.mark.parametrize(
    "argv,message",
    [
        (["run", "--task", "walker", "--method", "genil"], "unknown task 'walker'"),
        (["run", "--task", "hopper", "--method", "gnil"], "unknown method 'gnil' (did you mean 'genil'?)"),
        (["run", "--task", "hopper", "--method", "genil", "--preset", "huge"], "unknown preset 'huge'"),
        (["run", "--task", "hopper", "--method", "genil", "--stage", "train"], "unknown stage 'train'"),
        (["run", "--task", "hopper", "--method", "genil", "--set", "genetic.n_offspring=0"], "genetic.n_offspring must be an integer >= 1, got 0"),
        (["run", "--task", "hopper", "--method", "genil", "--set", "genetic.crossover_step=0"], "genetic.crossover_step"),
        (["run", "--task", "hopper", "--method", "genil", "--set", "genetic.p_mutation=2"], "genetic.p_mutation"),
        (["run", "--task", "hopper", "--method", "genil", "--set", "snippets.max_lenght=3"], "has no field 'max_lenght'"),
        (["grid", "--tasks", "hopper", "cheetah"], "unknown task 'cheetah'"),
        (["demos", "--task", "pong"], "unknown task 'pong'"),
    ],
)
def test_bad_input_is_one_line_and_exit_2(capsys, tmp_path, argv, message):
    code, out, err = run_cli(capsys, *argv, "--results-dir", str(tmp_path / "r"), "--cache-dir", str(tmp_path / "c"))
    assert code == 2
    assert message in err
    assert "Traceback" not in err and err.count("\n") == 1


def test_unwritable_results_directory_fails_before_any_compute(capsys, tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("not a directory")
    code, _, err = run_cli(capsys, "run", "--task", "hopper", "--method", "genil",
                           "--results-dir", str(blocker / "results"), "--cache-dir", str(tmp_path / "c"))
    assert code == 2 and "results directory" in err and "not writable" in err
    assert not (tmp_path / "c").exists() or not any((tmp_path / "c").rglob("*.npz"))


def test_module_entry_point_reports_errors_without_traceback(tmp_path):
    result = subprocess.run(
        [sys.executable, "-m", "genil", "run", "--task", "halfchetah", "--method", "genil", "--cache-dir", str(tmp_path)],
        capture_output=True, text=True,
    )
    assert result.returncode == 2
    assert result.stderr.strip().startswith("error: argument --task: unknown task 'halfchetah' (did you mean 'halfcheetah'?)")
    assert "Traceback" not in result.stderr


def test_argument_names_match_the_registries():
    from genil.cli.arguments import STAGES
    from genil.core.tasks import PAPER_TASKS, TASKS
    from genil.runs.runner import STAGES as RUN_STAGES

    assert set(PAPER_TASKS) <= set(TASKS) and STAGES is RUN_STAGES


@pytest.mark.parametrize("argv,message", [
    (["grid", "--tasks", "halfcheetah", "--jobs", "0"], "argument --jobs: --jobs must be an integer in 1..1024, got 0"),
    (["grid", "--tasks", "halfcheetah", "--jobs", "-3"], "--jobs must be an integer in 1..1024, got -3"),
    (["grid", "--tasks", "hopper", "--jobs", "٣"], "--jobs must be an integer, got '٣'"),
    (["run", "--task", "hopper", "--method", "genil", "--torch-threads", "-5"], "--torch-threads must be an integer in 1..1024"),
    (["demos", "--task", "hopper", "--jobs", "0"], "--jobs must be an integer in 1..1024, got 0"),
    (["demos", "--task", "hopper", "--demo-seeds", "-2"], "a demonstrator seed must be an integer in 0.."),
    (["demos", "export", "--task", "hopper", "--demo-seed", "-1", "--to", "x"], "a demonstrator seed must be an integer in 0.."),
    (["run", "--task", "hopper", "--method", "genil", "--demo-seed", "-1"], "a demonstrator seed must be an integer in 0.."),
    (["grid", "--tasks", "hopper", "--demo-seeds", "1_000"], "a demonstrator seed must be an integer, got '1_000'"),
    (["demos", "archive", "--task", "hopper", "--demo-seeds", "0", "0"], "--demo-seeds lists 0 more than once; give each once"),
    (["plan", "--a", "genil", "--b", "genil"], "plan compares two methods; --a and --b are both 'genil'"),
    (["plan", "--a", "genil", "--b", "trex", "--seeds-per-demonstrator", "99999999999999999999999"],
     "--seeds-per-demonstrator must be an integer in 1..1000000"),
])
def test_counts_and_seeds_out_of_range_are_one_error_before_anything_runs(argv, message, tmp_path, capsys):
    assert main([*argv, *(["--results-dir", str(tmp_path)] if argv[0] != "demos" or argv[1] == "archive" else [])]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: ") and message in err and len(err.splitlines()) == 1, err
    assert not any(tmp_path.iterdir()), "nothing is written"


@pytest.mark.parametrize(("overrides", "labels"), [
    ([" genetic.n_offspring = 24 "], {"genil": "genetic.n_offspring=24", "trex": "default"}),
    (["genetic.n_offspring=024"], {"genil": "genetic.n_offspring=24", "trex": "default"}),
    (["genetic.n_offspring=12"], {"genil": "default", "trex": "default"}),  # the smoke preset's own value
    (["reward.epochs=\u0663"], {"genil": "reward.epochs=3", "trex": "reward.epochs=3"}),  # an Arabic-Indic 3
    (["reward.hidden_size=1_000", "reward.epochs=3"], {"genil": "reward.epochs=3,reward.hidden_size=1000",
                                                        "trex": "reward.epochs=3,reward.hidden_size=1000"}),
    (["drex.rollouts_per_level=3"], {"genil": "default", "trex": "default"}),
])
def test_every_spelling_of_one_configuration_gets_one_label(overrides, labels):
    """Without --variant a cell's label is made from the parsed changes its method reads, so one config hash
    has one label; a method's cells keep only the overrides of sections it reads."""
    from genil.runs.grid import expand

    specs = expand(["halfcheetah"], list(labels), [0], "smoke", overrides)
    assert {s.method: s.variant for s in specs} == labels
    trex = next(s for s in specs if s.method == "trex")
    assert all(not o.strip().startswith(("genetic.", "drex.")) for o in trex.overrides)
    keys = {s.method: s.config() for s in specs}
    for spec in specs:  # the label is what the run's config changes, never a spelling of it
        same = expand(["halfcheetah"], [spec.method], [0], "smoke", [o.replace(" ", "") for o in overrides])[0]
        assert same.variant == spec.variant and same.config() == keys[spec.method]


def test_the_cache_variable_is_refused_when_empty_and_its_tilde_expanded(monkeypatch, tmp_path, capsys):
    from genil.cli import main
    from genil.cli.arguments import default_cache

    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("GENIL_CACHE_DIR", "")
    assert main(["demos", "--task", "halfcheetah", "restore", "--results-dir", str(tmp_path / "results")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["error: $GENIL_CACHE_DIR is set but empty; unset it (default ~/.cache/genil-bench) or set it to a "
                   "directory"]
    assert not list(tmp_path.iterdir()), "nothing cached into the current directory"
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    monkeypatch.setenv("GENIL_CACHE_DIR", "~/x")
    assert default_cache() == tmp_path / "home" / "x"
    monkeypatch.delenv("GENIL_CACHE_DIR")
    assert default_cache() == tmp_path / "home" / ".cache" / "genil-bench"


@pytest.mark.parametrize(("argv", "expected"), [
    (["--database", "x;drop"], "database name 'x;drop': use ASCII letters, digits and _"),
    (["--database", "ünï"], "database name 'ünï': use ASCII letters"),
    (["--dir", "{file}"], "is a file, not a data directory"),
])
def test_db_start_refuses_a_bad_name_or_dir_before_any_server_starts(argv, expected, tmp_path, capsys, monkeypatch):
    """No PostgreSQL is started (pgserver's get_server is never reached) and the error is one line."""
    from genil.cli import main
    from genil.infra import db

    started = []
    monkeypatch.setattr(db, "_pgserver", lambda: started.append(1) or pytest.fail("a server was started"))
    file = tmp_path / "a-file"
    file.write_text("x")
    argv = [a.replace("{file}", str(file)) for a in argv]
    assert main(["db", "start", *(argv if "--dir" in argv else ["--dir", str(tmp_path / "pg"), *argv])]) == 2
    err = capsys.readouterr().err
    assert expected in err and err.count("\n") == 1 and not started


def _leaves(data: dict, prefix: str = "") -> dict:
    """``section.field -> value`` of every leaf of a config dict, walked independently of the listing."""
    out = {}
    for name, value in data.items():
        key = f"{prefix}.{name}" if prefix else name
        out.update(_leaves(value, key) if isinstance(value, dict) else {key: value})
    return out


def test_config_lists_every_field_with_its_type_default_and_the_presets_value(capsys):
    from genil.configuration.config import to_dict
    from genil.methods.registry import resolve_config

    assert main(["config", "--preset", "small", "--task", "hopper", "--set", "genetic.crossover_step=3"]) == 0
    out = capsys.readouterr().out
    listed = {line.split(" | ")[0].strip("| `"): line.split(" | ") for line in out.splitlines() if line.startswith("| `")}
    config = to_dict(resolve_config("small", "hopper", ["genetic.crossover_step=3"]))
    fields = {k: v for k, v in _leaves(config).items() if k not in ("preset", "task")}
    assert set(listed) == set(fields)
    assert listed["policy.ppo.n_steps"][1:4] == ["an integer >= 2 (a rollout needs more than one step)", "`2048`", "`512` *"]
    assert listed["genetic.crossover_step"][2:4] == ["`9`", "`3` *"]
    assert listed["demos.updates"][4].startswith("the paper's 1M steps are 488 updates")  # the field's own comment
    helped = subprocess.run([sys.executable, "-m", "genil", "run", "--help"], capture_output=True, text=True, check=True)
    assert "`python -m genil config --preset P --task T` lists every field" in " ".join(helped.stdout.split())
