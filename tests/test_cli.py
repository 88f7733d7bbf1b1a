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
    from genil.configuration.arguments import STAGES, TASK_NAMES
    from genil.core.tasks import TASKS
    from genil.pipeline.runner import STAGES as RUN_STAGES

    assert TASK_NAMES == tuple(TASKS) and STAGES is RUN_STAGES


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
