"""Run directories, checkpoints, resume after a kill, and the gpskit command."""

import io
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

import gpskit
from gpskit.cli import main
from gpskit.experiment.config import RunConfig
from gpskit.experiment.runner import Run, task_differences
from gpskit.experiment.storage import RunDirError, load_npz, read_csv

TIMING = ("time_sampling", "time_update")


def strip(rows):
    return [{k: v for k, v in r.items() if k not in TIMING} for r in rows]


def test_run_directory_layout(tmp_path):
    run = Run.create(tmp_path / "r", RunConfig(task="pointmass", iterations=3))
    rows = run.train(progress=False)
    d = tmp_path / "r"
    assert json.loads((d / "config.json").read_text())["task"] == "pointmass"
    csv_rows = read_csv(d / "metrics.csv")
    assert [r["iteration"] for r in csv_rows] == [0, 1, 2]
    assert [r["samples"] for r in csv_rows] == [5, 10, 15]
    for key in ("iteration", "samples", "distance", "cost"):
        assert key in csv_rows[0]
    assert sorted(p.name for p in (d / "samples").iterdir()) == [f"iter_000{i}.npz" for i in range(3)]
    # Checkpoints load without pickle.
    arrays, meta = load_npz(d / "checkpoint.npz")
    assert meta["iteration"] == 3 and len(meta["rows"]) == 3
    assert rows[-1]["distance"] == pytest.approx(csv_rows[-1]["distance"])
    with pytest.raises(RunDirError, match="already holds a run"):
        Run.create(d, RunConfig(task="pointmass"))


def test_resume_continues_exactly(tmp_path):
    full = Run.create(tmp_path / "full", RunConfig(task="pointmass", iterations=6))
    expected = strip(full.train(progress=False))
    part = Run.create(tmp_path / "part", RunConfig(task="pointmass", iterations=6))
    part.train(iterations=3, progress=False)
    resumed = Run.load(tmp_path / "part")
    assert resumed.iteration == 3
    got = strip(resumed.train(progress=False))
    assert got == expected
    a, _ = load_npz(tmp_path / "full" / "checkpoint.npz")
    b, _ = load_npz(tmp_path / "part" / "checkpoint.npz")
    np.testing.assert_array_equal(a["state"]["cond0"]["controller"]["K"], b["state"]["cond0"]["controller"]["K"])


def test_resume_records_a_new_iteration_target_in_the_config(tmp_path, capsys):
    d = tmp_path / "r"
    Run.create(d, RunConfig(task="pointmass", iterations=2)).train(progress=False)
    assert main(["--quiet", "resume", str(d), "--iterations", "3"]) == 0
    assert json.loads((d / "config.json").read_text())["iterations"] == 3
    capsys.readouterr()
    assert main(["--quiet", "resume", str(d)]) == 0
    assert capsys.readouterr().out.strip() == f"{d}: already finished 3 iterations"


@pytest.mark.parametrize("task, extra", [("peg2d", []), ("hole2d", ["--algo", "mdgps"])])
def test_resume_is_exact_on_mujoco_tasks(tmp_path, task, extra):
    """Train 2 iterations and resume to 5 against 5 uninterrupted: identical metrics, on a MuJoCo
    task and on an MDGPS run (policy weights, optimiser state and random streams restored).
    Controllers a run makes and controllers a checkpoint loads must also share their memory
    layout: numpy's products round differently on strided views (3rd-iteration kl differed)."""
    part, full = tmp_path / "part", tmp_path / "full"
    args = ["--samples", "5", "--seed", "7", *extra]
    assert main(["--quiet", "train", task, "--iterations", "2", "--out", str(part), *args]) == 0
    assert main(["--quiet", "resume", str(part), "--iterations", "5"]) == 0
    assert main(["--quiet", "train", task, "--iterations", "5", "--out", str(full), *args]) == 0
    assert strip(read_csv(part / "metrics.csv")) == strip(read_csv(full / "metrics.csv"))


def test_resume_after_kill_matches_uninterrupted(tmp_path):
    """Kill a real `gpskit train` process mid-run; `gpskit resume` gives identical metrics."""
    iterations = 120  # about 4 s of training, so the kill lands mid-run even on a loaded machine
    ref = tmp_path / "ref"
    assert main(["--quiet", "train", "pointmass", "--iterations", str(iterations), "--out", str(ref)]) == 0
    killed = tmp_path / "killed"
    proc = subprocess.Popen([sys.executable, "-m", "gpskit.cli", "--quiet", "train", "pointmass",
                             "--iterations", str(iterations), "--samples", "5", "--out", str(killed)],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 60
    while time.time() < deadline:
        if (killed / "metrics.csv").exists() and len(read_csv(killed / "metrics.csv")) >= 3:
            break
        time.sleep(0.005)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    done = len(Run.load(killed).rows)
    assert 3 <= done < iterations, "the process was not killed mid-run"
    assert main(["--quiet", "resume", str(killed)]) == 0
    assert strip(read_csv(killed / "metrics.csv")) == strip(read_csv(ref / "metrics.csv"))


def test_a_checkpoint_with_arrays_of_other_shapes_or_another_iteration_count_is_refused(tmp_path, capsys):
    from gpskit.experiment.storage import save_npz

    d = tmp_path / "r"
    Run.create(d, RunConfig(task="pointmass", iterations=2)).train(progress=False)
    arrays, meta = load_npz((d / "checkpoint.npz").rename(tmp_path / "good.npz"))
    K = arrays["state"]["cond0"]["controller"]["K"]
    for edit, says in ((lambda s: s["cond0"]["controller"].update(K=K[:, :, :2]),
                        f"state/cond0/controller/K: shape {[*K.shape[:2], 2]}, expected {list(K.shape)}"),
                       (lambda s: s.update(iteration=np.array(-4)), "state/iteration is -4, but it has 2 rows")):
        state = load_npz(tmp_path / "good.npz")[0]["state"]
        edit(state)
        save_npz(d / "checkpoint.npz", {"state": state}, meta=meta)
        for command in (["resume", str(d), "--iterations", "3"], ["eval", str(d)]):
            assert main(["--quiet", *command]) == 2
            assert capsys.readouterr().err.startswith(f"gpskit: error: {d / 'checkpoint.npz'}: {says}")


def test_corrupt_or_missing_run_directories(tmp_path, capsys):
    assert main(["--quiet", "resume", str(tmp_path / "nope")]) == 2
    assert "run directory not found" in capsys.readouterr().err
    d = tmp_path / "r"
    Run.create(d, RunConfig(task="pointmass", iterations=2)).train(progress=False)
    (d / "checkpoint.npz").write_bytes(b"garbage")
    assert main(["--quiet", "resume", str(d)]) == 2
    err = capsys.readouterr().err
    assert "not a readable checkpoint" in err and "Traceback" not in err
    (d / "config.json").write_text('{"task": "pointmass", "bogus": 1}')
    assert main(["--quiet", "eval", str(d)]) == 2
    assert "unknown field(s) bogus" in capsys.readouterr().err


def test_plot_of_an_emptied_metrics_file_says_that_resume_writes_it_back(tmp_path, capsys):
    d = tmp_path / "r"
    Run.create(d, RunConfig(task="pointmass", iterations=2)).train(progress=False)
    rows = read_csv(d / "metrics.csv")
    (d / "metrics.csv").write_text((d / "metrics.csv").read_text().splitlines()[0] + "\n")
    assert main(["--quiet", "plot", str(d)]) == 2
    assert capsys.readouterr().err.strip() == (f"gpskit: error: {d}: metrics.csv has no rows yet; "
                                               f"`gpskit resume {d}` writes them back from checkpoint.npz")
    assert main(["--quiet", "resume", str(d)]) == 0 and read_csv(d / "metrics.csv") == rows
    assert main(["--quiet", "plot", str(d)]) == 0
    (d / "checkpoint.npz").unlink()
    (d / "metrics.csv").write_text("")
    assert main(["--quiet", "plot", str(d)]) == 2
    assert capsys.readouterr().err.strip().endswith("metrics.csv has no rows yet")


def test_a_run_is_refused_on_a_task_that_changed_since_it_was_created(tmp_path, capsys, caplog):
    """task.json records the task a run trains on (Task.describe()); loading the run on a task
    that differs from it, as after a change of a task's defaults, is refused with the difference
    named, and a run without the record (older gpskit) loads with a warning."""
    d = tmp_path / "r"
    Run.create(d, RunConfig(task="hole2d", algo="mdgps", iterations=1))
    record = json.loads((d / "task.json").read_text())
    assert record["name"] == "hole2d" and record["friction"] == 0.05 and record["chamfer"] == 0.03
    assert len(record["x0"]) == 4 and record["x0"][0][-1] == 0.85
    Run.load(d)
    (d / "task.json").write_text(json.dumps({**record, "friction": 0.5}))
    with pytest.raises(RunDirError, match=r"trained on another hole2d .*friction: 0.5 in the run, 0.05 now"):
        Run.load(d)
    moved = [x[:-1] + [0.9] for x in record["x0"]]
    (d / "task.json").write_text(json.dumps({**record, "x0": moved}))
    assert main(["--quiet", "eval", str(d)]) == 2
    assert "x0: the initial states differ" in capsys.readouterr().err
    same = task_differences({"a": None, "b": "x", "c": [1.0, 2.0]}, {"a": None, "b": "x", "c": [1.0, 2.0 + 1e-12]})
    assert same == []
    assert task_differences({"a": None}, {}) == ["a: None in the run, absent now"]
    (d / "task.json").unlink()
    with caplog.at_level("WARNING", logger="gpskit.experiment.runner"):
        Run.load(d)
    assert "predates task records" in caplog.text


@pytest.mark.parametrize("text", ["null", "5", '"x"', "[1]"])
def test_a_task_record_that_is_not_an_object_is_refused_by_name(tmp_path, capsys, text):
    d = tmp_path / "r"
    Run.create(d, RunConfig(task="pointmass", iterations=1)).train(progress=False)
    (d / "task.json").write_text(text)
    for command in (["resume", str(d), "--iterations", "2"], ["eval", str(d)], ["plot", str(d)]):
        assert main(["--quiet", *command]) == 2
        err = capsys.readouterr().err.strip()
        assert err == f"gpskit: error: {d / 'task.json'}: expected a JSON object (a task record), got {text}"


@pytest.mark.parametrize("text, says", [("{}", "task: missing"), ('{"task": "pointmass"}', "algo: missing"),
                                        ("[1]", "expected a JSON object (a run config), got [1]"),
                                        ("null", "expected a JSON object (a run config), got null")])
def test_a_config_without_task_or_algo_or_not_an_object_is_refused_by_name(tmp_path, capsys, text, says):
    d = tmp_path / "r"
    Run.create(d, RunConfig(task="pointmass", iterations=1)).train(progress=False)
    (d / "config.json").write_text(text)
    for command in (["resume", str(d), "--iterations", "2"], ["eval", str(d)]):
        assert main(["--quiet", *command]) == 2
        assert capsys.readouterr().err.strip() == f"gpskit: error: {d / 'config.json'}: {says}" + \
            (" (a run config names its task and algo)" if "missing" in says else "")


def test_cli_user_errors_are_one_line(capsys):
    with pytest.raises(SystemExit) as e:
        main(["train", "pegXd"])
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert "invalid choice: 'pegXd'" in err and "peg2d" in err
    with pytest.raises(SystemExit):
        main(["train", "peg2d", "--prior", "maybe"])
    assert "choose from 'gmm', 'none'" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["train", "peg2d", "--no-such-option", "1"])
    assert "unrecognized arguments" in capsys.readouterr().err
    assert main(["--quiet", "train", "peg2d", "--iterations", "0", "--out", "/tmp/unused-gpskit"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "iterations: expected an integer >= 1" in err
    assert main(["--quiet", "train", "peg2d", "--kl-step", "-1", "--out", "/tmp/unused-gpskit"]) == 2
    assert "kl_step: expected a positive number" in capsys.readouterr().err


def test_train_refuses_an_out_inside_a_run_directory(tmp_path, capsys):
    d = tmp_path / "q5"
    Run.create(d, RunConfig(task="pointmass", iterations=1)).train(progress=False)
    for out in (d / "samples", d / "samples" / "new"):
        assert main(["--quiet", "train", "pointmass", "--iterations", "1", "--out", str(out)]) == 2
        assert capsys.readouterr().err.strip() == (f"gpskit: error: {out}: inside the run directory {d}; "
                                                   "choose an --out outside it")
    assert not (d / "samples" / "new").exists() and not (d / "samples" / "checkpoint.npz").exists()
    # A folder with a config.json of its own (a user's project) is not a run directory.
    (tmp_path / "project").mkdir()
    (tmp_path / "project" / "config.json").write_text("{}")
    assert main(["--quiet", "train", "pointmass", "--iterations", "1", "--out", str(tmp_path / "project" / "r")]) == 0


def test_usage_errors_are_one_line_without_the_usage(capsys, tmp_path):
    """A bad choice or a malformed option gives one line and where to look, not the usage block;
    options placed after the command work as before it; an empty gym id is a usage error."""
    for argv, message in ((["train", "nosuchtask"], "invalid choice: 'nosuchtask'"),
                          (["train", "peg2d", "--algo", "nosuch"], "argument --algo: invalid choice"),
                          (["train", "peg2d", "--iterations", "abc"], "invalid int value: 'abc'"),
                          (["train", "pointmass", "--bogus"], "gpskit train: error: unrecognized arguments: --bogus"),
                          (["train", "gym:"], "invalid choice: 'gym:'"),
                          (["train", "pointmass", "--out", ""], "argument --out: expected a path, got ''"),
                          (["train", "pointmass", "--out", " "], "argument --out: expected a path, got ' '"),
                          (["train", "gym:", "--help"], "invalid choice: 'gym:'")):
        with pytest.raises(SystemExit) as e:
            main(argv)
        err = capsys.readouterr().err
        assert e.value.code == 2 and message in err, (argv, err)
        assert len(err.strip().splitlines()) == 1 and "usage:" not in err and "Traceback" not in err
        assert "(see `gpskit train --help`)" in err
    from gpskit.cli import _parser

    for argv in (["--quiet", "train", "pointmass"], ["train", "pointmass", "--quiet"], ["eval", "r", "--quiet"]):
        assert _parser(argv).parse_args(argv).quiet is True
    assert _parser(["train", "pointmass"]).parse_args(["train", "pointmass"]).quiet is False
    d = tmp_path / "r"
    assert main(["train", "pointmass", "--iterations", "1", "--out", str(d), "--quiet"]) == 0


def test_options_that_would_be_ignored_or_misnamed_are_refused(tmp_path, capsys):
    d = tmp_path / "r"
    assert main(["--quiet", "train", "pointmass", "--gym.seeds", "1,2", "--out", str(d)]) == 2
    assert "--gym.seeds: an option of gym:ENV_ID tasks, and the task is pointmass" in capsys.readouterr().err
    assert not d.exists()
    assert main(["--quiet", "compare", "pointmass", "--algos", "cem", "--gym.seeds", "1", "--out", str(d)]) == 2
    assert "--gym.seeds: an option of gym:ENV_ID tasks" in capsys.readouterr().err
    assert main(["--quiet", "train", "pointmass", "--iterations", "1", "--out", str(d)]) == 0
    for argv, message in ((["eval", str(d), "--seed", "-1"], "--seed: expected an integer >= 0"),
                          (["plot", str(d), "--out", str(tmp_path / "x.xyz")], "x.xyz: not a figure format"),
                          (["video", str(d), "--filmstrip", "0"], "--filmstrip: expected an integer >= 1"),
                          (["select", str(d)], "learns no policy (train with --algo gps or mdgps;"),
                          (["compare", "pointmass", "--algos", "cem", "--out", str(d / "config.json")],
                           "--out: " + str(d / "config.json") + " exists and is not a directory")):
        assert main(["--quiet", *argv]) == 2, argv
        err = capsys.readouterr().err
        assert message in err and len(err.strip().splitlines()) == 1, (argv, err)
    assert not (d / "plots" / "filmstrip.png").exists() and not (d / "plots" / "final.gif").exists()
    for command in ("eval", "resume", "plot"):
        assert main(["--quiet", command, str(d / "config.json")]) == 2
        assert "config.json: is a file, not a run directory" in capsys.readouterr().err


def test_resume_on_another_thread_count_warns(tmp_path, caplog):
    """The checkpoint records the thread count (results round by it); continuing on another one
    says so and how to continue exactly."""
    from gpskit.threads import set_threads

    d = tmp_path / "r"
    try:
        assert main(["--quiet", "train", "pointmass", "--iterations", "1", "--out", str(d), "--threads", "1"]) == 0
        assert Run.load(d).threads_then == 1
        with caplog.at_level("WARNING", logger="gpskit.experiment.runner"):
            assert main(["--quiet", "resume", str(d), "--iterations", "2", "--threads", "1"]) == 0
            assert "round differently" not in caplog.text
            assert main(["--quiet", "resume", str(d), "--iterations", "3", "--threads", "2"]) == 0
        assert "continuing with threads = 2 a run written with threads = 1" in caplog.text
        assert "give --threads 1 to continue it exactly" in caplog.text
    finally:
        set_threads(1)


def test_eval_names_success_by_the_task(tmp_path, capsys):
    """The peg tasks call their success inserted; a task without a success test of its own says
    what was counted."""
    from gpskit.tasks.registry import task_class

    assert task_class("peg2d").success_label == task_class("hole3d").success_label == "inserted"
    d = tmp_path / "r"
    assert main(["--quiet", "train", "pointmass", "--iterations", "1", "--out", str(d)]) == 0
    assert main(["--quiet", "eval", str(d), "--samples", "2"]) == 0
    out = capsys.readouterr().out
    assert "final distance < 0.1 " in out and "inserted" not in out
    assert json.loads((d / "eval.json").read_text())["success_label"] == "final distance < 0.1"
    # A peg run: its own test, called inserted, and a success column in metrics.csv.
    p = tmp_path / "peg"
    assert main(["--quiet", "train", "peg2d", "--iterations", "1", "--out", str(p)]) == 0
    assert main(["--quiet", "eval", str(p), "--samples", "2"]) == 0
    assert "inserted" in capsys.readouterr().out
    result = json.loads((p / "eval.json").read_text())
    assert result["success_test"] == "task" and result["success_label"] == "inserted"
    assert "inserted_threshold" not in result
    assert "success" in (p / "metrics.csv").read_text().splitlines()[0].split(",")


def test_a_run_that_depended_on_a_removed_setting_is_refused_by_name(tmp_path, capsys):
    """A pointmass LQR-FLM run written with the one-day solved_distance and the rule on cannot
    be reproduced (the toy is now never solved): every command says so in one line."""
    d = tmp_path / "r"
    assert main(["--quiet", "train", "pointmass", "--iterations", "1", "--out", str(d)]) == 0
    cfg = json.loads((d / "config.json").read_text())
    cfg["lqr_flm"].update(solved_distance=0.1, solved_shrink=0.3)
    (d / "config.json").write_text(json.dumps(cfg))
    for argv in (["resume", str(d)], ["eval", str(d)]):
        assert main(["--quiet", *argv]) != 0
        err = capsys.readouterr().err
        assert "lqr_flm.solved_distance = 0.1: a setting this version no longer has" in err
        assert "not a gpskit run config" not in err and "Traceback" not in err


def test_cli_help_documents_options(capsys):
    with pytest.raises(SystemExit):
        main(["train", "--help"])
    out = capsys.readouterr().out
    for text in ("--prior {gmm,none}", "Dynamics prior", "--samples", "5 with the GMM prior",
                 "--kl-step", "--seed", "--out", "--adaptive-step"):
        assert text in out
    # Every command that takes run directories says what it does with them.
    for command, says in (("resume", "from its last finished iteration"), ("eval", "RUN/eval.json"),
                          ("plot", "RUN/plots/traces.png"), ("video", "filmstrip"), ("select", "rank")):
        with pytest.raises(SystemExit):
            main([command, "--help"])
        out = " ".join(capsys.readouterr().out.split())
        assert says in out and "RUN a run directory, as gpskit train writes it" in out
    with pytest.raises(SystemExit, match="0"):
        main(["--version"])
    assert capsys.readouterr().out.strip() == f"gpskit {gpskit.__version__}"


@pytest.mark.parametrize("argv, shown, hidden", [
    (["peg2d", "--algo", "gps"], ["options of --algo gps", "--kl-step", "--lambda-step", "--gps.init-var",
                                  "--init-var"], ["--gps.kl-step", "--mdgps.", "--lqr-flm.", "--linearization"]),
    (["hole2d"], ["options of --algo mdgps", "--linearization", "(default for hole2d: mdgps)",
                  "(default for hole2d: 80)"], ["--lambda-step", "--gps.", "--mdgps.kl-step"]),
    (["peg2d", "--algo", "cem"], ["options of --algo cem", "--elite-fraction"], ["--kl-step", "--prior "])])
def test_train_help_shows_the_chosen_algorithms_options_only(argv, shown, hidden, capsys):
    with pytest.raises(SystemExit):
        main(["train", *argv, "--help"])
    out = capsys.readouterr().out
    for text in shown:
        assert text in out, text
    for text in hidden:
        assert text not in out, text


@pytest.mark.parametrize("argv, want", [
    (["hole2d"], ("mdgps", 80, 5)),
    (["hole3d"], ("gps", 80, 5)),
    (["hole2d", "--algo", "gps"], ("gps", 80, 5)),
    (["hole2d", "--iterations", "3", "--samples", "2"], ("mdgps", 3, 2)),
    (["peg2d"], ("lqr-flm", 20, 5)),
    (["peg3d"], ("lqr-flm", 40, 5)),
    (["peg2d", "--prior", "none"], ("lqr-flm", 20, 20)),
    (["basket-out"], ("lqr-flm", 18, 5)),
    (["basket-out-via"], ("lqr-flm", 40, 5)),
    (["pointmass", "--algo", "cem"], ("cem", 20, 20)),
    (["--algo", "gps", "hole2d", "--algo=cem"], ("cem", 80, 20))])
def test_train_starts_from_the_tasks_recommended_settings(argv, want):
    """gpskit train TASK runs what docs/results.md and BENCHMARKS.md report for TASK; every
    option given overrides its own setting."""
    from gpskit.cli import _build_config, _parser

    argv = ["train", *argv]
    cfg = _build_config(_parser(argv).parse_args(argv))
    assert (cfg.algo, cfg.iterations, cfg.samples_per_iteration) == want


@pytest.mark.parametrize("argv, want", [
    (["basket-in"], "4,16,64,256,1024"), (["basket-out"], "4,16,64,256,1024"),
    (["basket-in", "--line-search", ""], ""), (["basket-out", "--line-search", "8 64"], "8 64"),
    (["basket-in-via"], ""), (["basket-out-via"], ""), (["peg2d"], "")])
def test_a_task_s_recommended_algorithm_settings_are_defaults_that_an_option_overrides(argv, want):
    """The plain basket tasks train with LQR-FLM's line search unless told otherwise; their
    via-point variants and the peg tasks without it."""
    from gpskit.cli import _build_config, _parser

    argv = ["train", *argv]
    assert _build_config(_parser(argv).parse_args(argv)).lqr_flm.line_search == want


def test_another_algorithm_on_a_basket_task_trains_with_the_task_s_iterations_only(tmp_path, capsys):
    """The recommended iterations apply to any --algo (as every task's do); the LQR-FLM settings
    do not, and the help says which defaults are the task's."""
    from gpskit.cli import _build_config, _parser

    argv = ["train", "basket-in", "--algo", "cem"]
    cfg = _build_config(_parser(argv).parse_args(argv))
    assert (cfg.algo, cfg.iterations) == ("cem", 18)
    d = tmp_path / "cem"
    assert main(["--quiet", "train", "basket-in", "--algo", "cem", "--iterations", "1", "--samples", "3",
                 "--out", str(d)]) == 0
    config = json.loads((d / "config.json").read_text())
    assert config["algo"] == "cem" and "lqr_flm" not in config
    with pytest.raises(SystemExit):
        main(["train", "basket-in", "--help"])
    assert "(default for basket-in: 4,16,64,256,1024)" in " ".join(capsys.readouterr().out.split())
    d = tmp_path / "lqr"
    assert main(["--quiet", "train", "basket-in", "--iterations", "1", "--out", str(d)]) == 0
    assert json.loads((d / "config.json").read_text())["lqr_flm"]["line_search"] == "4,16,64,256,1024"
    assert "line_search" in read_csv(d / "metrics.csv")[0]


def test_a_basket_run_written_before_the_line_search_resumes_without_it(tmp_path):
    """A config.json without line_search (as every basket run's before the task recommended it)
    loads and trains as plain LQR-FLM: a task's recommendation applies to `gpskit train` only,
    never to a run directory's own config."""
    d = tmp_path / "old"
    Run.create(d, RunConfig(task="basket-out", iterations=1, samples=3)).lock.release()
    config = json.loads((d / "config.json").read_text())
    del config["lqr_flm"]["line_search"]
    (d / "config.json").write_text(json.dumps(config))
    run = Run.load(d)
    assert run.cfg.lqr_flm.line_search == "" and run.cfg.iterations == 1
    rows = run.train(progress=False)
    assert "line_search" not in rows[0] and rows[0]["samples"] == 9


@pytest.mark.slow
def test_cli_smoke_every_command(tmp_path, capsys):
    d = tmp_path / "peg"
    assert main(["--quiet", "train", "peg2d", "--iterations", "2", "--samples", "3", "--out", str(d)]) == 0
    assert main(["--quiet", "resume", str(d), "--iterations", "3"]) == 0
    assert len(read_csv(d / "metrics.csv")) == 3
    assert main(["--quiet", "eval", str(d), "--samples", "2"]) == 0
    ev = json.loads((d / "eval.json").read_text())
    assert len(ev["conditions"][0]["distances"]) == 2 and 0 <= ev["success_rate"] <= 1
    assert main(["--quiet", "plot", str(d)]) == 0
    assert (d / "plots" / "distance.png").stat().st_size > 10_000
    assert (d / "plots" / "traces.png").stat().st_size > 10_000
    assert main(["--quiet", "video", str(d), "--out", str(d / "v.gif")]) == 0
    import imageio.v2 as imageio

    frames = imageio.mimread(d / "v.gif")
    assert len(frames) == 100 and frames[0].std() > 1  # not a blank image


def test_a_seed_that_a_checkpoint_cannot_hold_is_refused(tmp_path, capsys):
    """A seed beyond int64 used to train and then fail to resume ("Object arrays cannot be
    loaded"); it is refused up front, naming the field, and the largest allowed seed resumes."""
    assert main(["--quiet", "train", "pointmass", "--iterations", "1", "--seed", str(2 ** 64),
                 "--out", str(tmp_path / "big")]) == 2
    assert "seed: expected an integer below 2**62" in capsys.readouterr().err
    assert not (tmp_path / "big" / "checkpoint.npz").exists()
    ok = tmp_path / "ok"
    assert main(["--quiet", "train", "pointmass", "--iterations", "1", "--seed", str(2 ** 62 - 1),
                 "--out", str(ok)]) == 0
    assert main(["--quiet", "resume", str(ok), "--iterations", "2"]) == 0
    assert len(read_csv(ok / "metrics.csv")) == 2


def test_what_train_writes_resume_and_eval_read_without_a_prior(tmp_path):
    """Two rollouts without a prior fit a dynamics covariance that is zero up to round-off (an
    eigenvalue of -1.1e-17); the checkpoint holding it was refused on load."""
    d = tmp_path / "pn"
    assert main(["--quiet", "train", "peg2d", "--prior", "none", "--iterations", "2", "--samples", "2",
                 "--out", str(d)]) == 0
    assert main(["--quiet", "resume", str(d), "--iterations", "3"]) == 0
    assert main(["--quiet", "eval", str(d), "--samples", "2"]) == 0
    assert len(read_csv(d / "metrics.csv")) == 3


def test_one_process_at_a_time_writes_a_run_directory(tmp_path, capsys):
    """A second `train` on an --out that another process is writing is refused (an OS lock held
    for the run's life); a lock left by a killed process is no lock (see the kill test)."""
    from gpskit.experiment.runner import RunLock

    d = tmp_path / "r"
    d.mkdir()
    other = RunLock(d)
    other.acquire()
    try:
        assert main(["--quiet", "train", "pointmass", "--iterations", "1", "--out", str(d)]) == 2
        assert "another gpskit process is writing this run" in capsys.readouterr().err
        assert not (d / "config.json").exists()
    finally:
        other.release()
    assert main(["--quiet", "train", "pointmass", "--iterations", "1", "--out", str(d)]) == 0


def test_a_metrics_file_behind_its_checkpoint_is_completed_on_resume(tmp_path):
    """A kill after the checkpoint's write and before metrics.csv's leaves the file a row short;
    resume writes it again from the checkpoint, also for a run that has finished."""
    d = tmp_path / "r"
    assert main(["--quiet", "train", "pointmass", "--iterations", "2", "--out", str(d)]) == 0
    full = (d / "metrics.csv").read_text()
    (d / "metrics.csv").write_text("".join(full.splitlines(keepends=True)[:2]))     # header and row 0
    assert main(["--quiet", "resume", str(d)]) == 0
    assert (d / "metrics.csv").read_text() == full
    (d / "metrics.csv").unlink()
    assert main(["--quiet", "resume", str(d), "--iterations", "3"]) == 0
    rows = read_csv(d / "metrics.csv")
    assert [r["iteration"] for r in rows] == [0, 1, 2]


def test_a_metrics_file_that_differs_from_its_checkpoint_is_rewritten_on_resume(tmp_path, capsys):
    """The checkpoint holds every row: a garbled row or an appended garbage line is named by eval
    and plot, and resume writes the file again from the checkpoint (also on a finished run)."""
    d = tmp_path / "r"
    assert main(["--quiet", "train", "pointmass", "--iterations", "3", "--out", str(d)]) == 0
    full = (d / "metrics.csv").read_text()
    (d / "metrics.csv").write_text(full + "garbage,line,here\n")
    assert main(["--quiet", "eval", str(d), "--samples", "1"]) == 2
    err = capsys.readouterr().err
    assert "metrics.csv: row 4 is not a metrics row; `gpskit resume" in err and "not this run's last" not in err
    assert main(["--quiet", "resume", str(d)]) == 0
    assert (d / "metrics.csv").read_text() == full
    lines = full.splitlines(keepends=True)
    (d / "metrics.csv").write_text(lines[0] + "xx,yy\n" + "".join(lines[2:]))
    assert main(["--quiet", "plot", str(d)]) == 2
    assert "row 1: samples is not a finite number" in capsys.readouterr().err
    assert main(["--quiet", "resume", str(d)]) == 0
    assert (d / "metrics.csv").read_text() == full
    assert main(["--quiet", "plot", str(d)]) == 0
    # An intact file is left as it is.
    before = (d / "metrics.csv").stat()
    assert main(["--quiet", "resume", str(d)]) == 0
    after = (d / "metrics.csv").stat()
    assert (after.st_ino, after.st_mtime_ns) == (before.st_ino, before.st_mtime_ns)
    # Rows the checkpoint does not have, written as gpskit writes them: not this checkpoint's run,
    # with or without a garbage line after them (resume must not cut them away).
    for extra in (lines[-1], lines[-1] + "garbage,line,here\n"):
        (d / "metrics.csv").write_text(full + extra)
        assert main(["--quiet", "resume", str(d)]) == 2
        assert "has 4 rows but checkpoint.npz has 3" in capsys.readouterr().err
    # The rows of another run, as many as the checkpoint's.
    (d / "metrics.csv").write_text(full.replace("\n1,10,", "\n1,11,", 1) + "garbage\n")
    assert main(["--quiet", "resume", str(d)]) == 2
    assert "its rows are not those of checkpoint.npz" in capsys.readouterr().err


def test_files_of_a_run_are_tied_to_its_checkpoint(tmp_path, capsys):
    d = tmp_path / "r"
    assert main(["--quiet", "train", "pointmass", "--iterations", "2", "--out", str(d)]) == 0
    cfg_path = d / "config.json"
    original = cfg_path.read_text()
    cfg = json.loads(original)
    # config.json holds the run's own algorithm section only.
    assert "lqr_flm" in cfg and not {"gps", "mdgps", "cem", "reps"} & set(cfg)
    # Another algorithm's section (as older files hold them all) and the iteration count do not
    # decide this run: accepted.
    cfg["cem"] = {"elite_fraction": 0.5}
    cfg["iterations"] = 7
    cfg_path.write_text(json.dumps(cfg))
    assert main(["--quiet", "resume", str(d), "--iterations", "3"]) == 0
    # Its own settings do: refused, naming the file, and nothing is written.
    cfg["lqr_flm"]["kl_step"] = 0.5
    cfg_path.write_text(json.dumps(cfg))
    before = (d / "metrics.csv").read_bytes()
    assert main(["--quiet", "resume", str(d), "--iterations", "4"]) == 2
    assert "config.json: settings that decide the run changed" in capsys.readouterr().err
    assert (d / "metrics.csv").read_bytes() == before
    # A kill inside the first iteration leaves only its samples: resume starts the run.
    e = tmp_path / "first"
    assert main(["--quiet", "train", "pointmass", "--iterations", "1", "--out", str(e)]) == 0
    for f in ("checkpoint.npz", "metrics.csv"):
        (e / f).unlink()
    assert main(["--quiet", "resume", str(e)]) == 0
    assert len(read_csv(e / "metrics.csv")) == 1
    cfg_path.write_text(original)
    # A deleted checkpoint does not restart the run over its metrics and samples.
    (d / "checkpoint.npz").unlink()
    for cmd in (["resume", str(d)], ["eval", str(d)]):
        assert main(["--quiet", *cmd]) == 2
        assert "checkpoint.npz: missing, but the run has 3 rows in metrics.csv" in capsys.readouterr().err
    assert (d / "metrics.csv").read_bytes() == before


def test_overwrite_leaves_nothing_of_the_old_run_and_files_follow_the_umask(tmp_path):
    d = tmp_path / "r"
    assert main(["--quiet", "train", "pointmass", "--iterations", "3", "--out", str(d)]) == 0
    assert main(["--quiet", "eval", str(d), "--samples", "2"]) == 0
    assert main(["--quiet", "plot", str(d)]) == 0
    (d / "notes.txt").write_text("mine")
    (d / "plots" / "mine.png").write_text("mine")
    old = os.umask(0o022)
    try:
        assert main(["--quiet", "train", "pointmass", "--iterations", "1", "--out", str(d), "--overwrite"]) == 0
    finally:
        os.umask(old)
    assert sorted(p.name for p in (d / "samples").iterdir()) == ["iter_0000.npz"]
    assert not (d / "eval.json").exists() and [p.name for p in (d / "plots").glob("*.png")] == ["mine.png"]
    assert (d / "notes.txt").read_text() == "mine"          # not the run's: kept
    assert len(read_csv(d / "metrics.csv")) == 1
    import stat

    # Atomic writes go through mkstemp (mode 0600); the files get the umask's mode instead.
    assert stat.S_IMODE((d / "config.json").stat().st_mode) == 0o644


def test_orphan_temporaries_of_a_killed_write_are_removed_on_resume(tmp_path):
    d = tmp_path / "r"
    assert main(["--quiet", "train", "pointmass", "--iterations", "1", "--out", str(d)]) == 0
    orphan = d / ".checkpoint.npz.abc123.tmp"
    orphan.write_bytes(b"half a checkpoint")
    (d / "samples" / ".iter_0001.npz.x.tmp").write_bytes(b"")
    assert main(["--quiet", "resume", str(d), "--iterations", "2"]) == 0
    assert not orphan.exists() and not list((d / "samples").glob(".*.tmp"))


@pytest.mark.parametrize("gl, message", [("osmesa", "no usable OpenGL with MUJOCO_GL='osmesa'"),
                                         ("glfw", "no usable OpenGL with MUJOCO_GL='glfw'"),
                                         ("bogus", "MUJOCO_GL='bogus': mujoco does not accept it")])
def test_video_without_usable_gl_is_one_line(tmp_path, gl, message):
    """Rendering backends fail in their own ways (an OpenGL NullFunctionError, GLFW without a
    display, mujoco refusing the value at import); the user gets one line and exit status 2.
    A subprocess, since MUJOCO_GL is read when mujoco is first imported."""
    d = tmp_path / "peg"
    assert main(["--quiet", "train", "peg2d", "--iterations", "1", "--samples", "2", "--out", str(d)]) == 0
    env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY")}
    env["MUJOCO_GL"] = gl
    out = subprocess.run([sys.executable, "-m", "gpskit.cli", "--quiet", "video", str(d)], env=env,
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 2, out.stderr[-2000:]
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and message in lines[0], out.stderr[-2000:]


def test_out_paths_the_file_system_refuses_are_one_line(tmp_path, capsys):
    f = tmp_path / "afile"
    f.write_text("x")
    for out in (f, f / "sub"):
        assert main(["--quiet", "train", "pointmass", "--iterations", "1", "--out", str(out)]) == 2
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and str(f) in err, err
    assert main(["--quiet", "compare", "pointmass", "--algos", "lqr-flm", "--seeds", "1", "--budget", "10",
                 "--out", str(f)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and str(f) in err, err


def test_links_out_of_a_run_directory_are_not_followed(tmp_path, capsys):
    d = tmp_path / "r"
    assert main(["--quiet", "train", "pointmass", "--iterations", "1", "--out", str(d)]) == 0
    outside = tmp_path / "elsewhere"
    outside.mkdir()
    victim = outside / "precious.png"
    victim.write_bytes(b"keep me")
    (d / "plots").mkdir(exist_ok=True)
    (d / "plots" / "traces.png").symlink_to(victim)
    assert main(["--quiet", "plot", str(d)]) == 0
    assert victim.read_bytes() == b"keep me"                  # the link was replaced, not followed
    assert not (d / "plots" / "traces.png").is_symlink()
    # A linked samples/ folder: resume refuses to write through it.
    import shutil

    shutil.move(str(d / "samples"), str(outside / "samples"))
    (d / "samples").symlink_to(outside / "samples")
    assert main(["--quiet", "resume", str(d), "--iterations", "2"]) == 2
    assert "leads outside the run directory" in capsys.readouterr().err
    assert sorted(p.name for p in (outside / "samples").iterdir()) == ["iter_0000.npz"]


def test_a_checkpoint_that_expands_beyond_the_bound_is_refused(tmp_path):
    import zipfile

    from gpskit.experiment.storage import RunDirError, load_npz

    bomb = tmp_path / "bomb.npz"
    with zipfile.ZipFile(bomb, "w", compression=zipfile.ZIP_DEFLATED) as z:
        buf = io.BytesIO()
        np.save(buf, np.zeros(2 ** 24))                       # 128 MiB of zeros, ~130 KB packed
        z.writestr("a.npy", buf.getvalue())
    assert bomb.stat().st_size < 2 ** 20
    with pytest.raises(RunDirError, match="expand to 128 MiB, more than the 64 MiB"):
        load_npz(bomb, max_bytes=64 * 2 ** 20)
    arrays, _ = load_npz(bomb)                                # within the default bound: loads
    assert arrays["a"].shape == (2 ** 24,)


def test_plot_on_a_path_that_is_not_utf8(tmp_path):
    d = Path(os.fsdecode(bytes(tmp_path) + b"/\xffrun"))
    assert main(["--quiet", "train", "pointmass", "--iterations", "1", "--out", str(d)]) == 0
    assert main(["--quiet", "plot", str(d)]) == 0
    assert (d / "plots" / "traces.png").stat().st_size > 1000


def test_eval_refuses_an_unwritable_result_before_its_rollouts(tmp_path, capsys, monkeypatch):
    d = tmp_path / "r"
    assert main(["--quiet", "train", "pointmass", "--iterations", "1", "--out", str(d)]) == 0
    (d / "eval.json").mkdir()
    import gpskit.experiment.evaluate as evaluate

    calls = []
    monkeypatch.setattr(evaluate, "_evaluate", lambda *a, **k: calls.append(a) or {})
    assert main(["--quiet", "eval", str(d)]) == 2
    assert "eval.json: is a directory" in capsys.readouterr().err
    assert calls == []                                        # no rollout was spent first


def test_numerical_failure_is_reported_as_such_not_as_bad_input(tmp_path, monkeypatch, capsys):
    """A LinAlgError that escapes the math layer is a ValueError to Python; the command says it is
    a numerical failure and keeps the run's finished iterations."""
    import numpy as np

    from gpskit.algorithms import lqr_flm

    calls = {"n": 0}
    real = lqr_flm.fit_dynamics

    def failing(*args, **kwargs):
        calls["n"] += 1
        if calls["n"] == 2:
            raise np.linalg.LinAlgError("Singular matrix")
        return real(*args, **kwargs)

    monkeypatch.setattr(lqr_flm, "fit_dynamics", failing)
    out = tmp_path / "run"
    rc = main(["--quiet", "train", "pointmass", "--algo", "lqr-flm", "--iterations", "3", "--out", str(out)])
    err = capsys.readouterr().err
    assert rc == 2 and "numerical failure (Singular matrix)" in err and f"`gpskit resume {out}` retries" in err
    assert len(read_csv(out / "metrics.csv")) == 1


def test_an_interrupt_names_the_command_that_continues(tmp_path, monkeypatch, capsys):
    """Ctrl-C during train or resume names the run directory to resume (the default one too);
    during compare, the same command; elsewhere, nothing to continue. Exit status 130."""
    from gpskit.experiment import runner

    def interrupted(self, *args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(runner.Run, "train", interrupted)
    d = tmp_path / "my run"
    assert main(["--quiet", "train", "pointmass", "--iterations", "2", "--out", str(d)]) == 130
    assert capsys.readouterr().err.strip() == (f"gpskit: interrupted; `gpskit resume '{d}'` continues from the "
                                               "last finished iteration")
    assert main(["--quiet", "resume", str(d), "--iterations", "3"]) == 130
    assert f"`gpskit resume '{d}'`" in capsys.readouterr().err
    assert main(["--quiet", "train", "pointmass", "--iterations", "2", "--seed", "4"]) == 130
    assert "`gpskit resume runs/pointmass-lqr-flm-seed4`" in capsys.readouterr().err
    monkeypatch.setattr(runner.Run, "load", interrupted)
    assert main(["--quiet", "eval", str(d)]) == 130
    assert capsys.readouterr().err.strip() == "gpskit: interrupted"
