"""Ray: sampling actors and `compare --ray` give the results of the local samplers and the
serial comparison, also when a sampling actor or a run's task is killed mid-way; too many deaths
stop the run in one line with its last checkpoint; without Ray the options say how to install it.

The tests that need Ray share one local Ray of 2 CPUs (``ray.init(num_cpus=2)``), shut down
after the module; they are skipped when Ray (the ``gpskit[ray]`` extra) is not installed.
"""

from __future__ import annotations

import functools
import os
import signal
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from gpskit.cli import main
from gpskit.experiment import runner
from gpskit.experiment.config import RunConfig
from gpskit.experiment.runner import Run
from gpskit.experiment.storage import read_csv
from gpskit.sampling import Sampler, WorkersLostError
from gpskit.tasks.registry import make_task
from gpskit.tasks.toy import PointMass
from gpskit.trajopt import init_pd

TIMING = ("time_sampling", "time_update")
NO_RAY = "Ray is not installed (pip install 'gpskit[ray]'; the dev extra and CI install it)"


def _strip(rows):
    return [{k: v for k, v in r.items() if k not in TIMING} for r in rows]


@pytest.fixture(scope="module")
def ray():
    ray = pytest.importorskip("ray", reason=NO_RAY)
    # The workers import this module's tasks (below) as a cluster's nodes import gpskit.
    path = os.pathsep.join([str(Path(__file__).parent), os.environ.get("PYTHONPATH", "")])
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False,
             runtime_env={"env_vars": {"PYTHONPATH": path}})
    try:
        yield ray
    finally:
        ray.shutdown()


def _controller(task, c=0):
    return init_pd(task.x0(c), task.q_index, task.qdot_index, task.T, init_var=0.5)


# ------------------------------------------------------------------------------ the command
# (first: they need no Ray running in this process, which the fixture's stays until the end)
@pytest.mark.slow
def test_train_on_a_local_ray_the_command_starts_gives_the_serial_metrics(tmp_path):
    pytest.importorskip("ray", reason=NO_RAY)
    import subprocess

    def train(out, *extra):
        subprocess.run([sys.executable, "-m", "gpskit.cli", "--quiet", "train", "pointmass", "--iterations", "3",
                        "--samples", "4", "--out", str(out), *extra], check=True, timeout=300,
                       stdout=subprocess.DEVNULL)
        return _strip(read_csv(out / "metrics.csv"))

    assert train(tmp_path / "ray", "--sampler", "ray", "--workers", "2") == train(tmp_path / "serial")


@pytest.mark.slow
def test_compare_ray_without_an_address_starts_a_local_ray_and_shuts_it_down(tmp_path):
    ray = pytest.importorskip("ray", reason=NO_RAY)
    assert not ray.is_initialized()
    assert main(["--quiet", "compare", "pointmass", "--algos", "reps@10", "--seeds", "2", "--budget", "20",
                 "--out", str(tmp_path / "c"), "--ray"]) == 0
    assert not ray.is_initialized()
    assert [r["seed"] for r in read_csv(tmp_path / "c" / "runs.csv")] == [0, 1]


@pytest.mark.parametrize("argv, message", [
    (["train", "pointmass", "--sampler", "ray"], "--sampler ray needs Ray, which is not installed"),
    (["train", "pointmass", "--sampler", "ray", "--ray-address", "auto"], "--ray-address needs Ray"),
    (["compare", "pointmass", "--algos", "reps@10", "--budget", "10", "--ray"], "--ray needs Ray"),
])
def test_without_ray_the_ray_options_say_how_to_install_it(tmp_path, monkeypatch, capsys, argv, message):
    monkeypatch.setitem(sys.modules, "ray", None)          # import ray fails as when it is missing
    monkeypatch.chdir(tmp_path)
    assert main(["--quiet", *argv]) == 2
    err = capsys.readouterr().err
    assert message in err and "pip install 'gpskit[ray]'" in err
    assert len(err.strip().splitlines()) == 1
    assert not (tmp_path / "runs").exists()                 # refused before anything was written


@pytest.mark.parametrize("argv, message", [
    (["train", "pointmass", "--ray-address", "auto"], "--ray-address: the run samples on this machine; train "
                                                      "with --sampler ray to sample on Ray"),
    (["compare", "pointmass", "--ray-retries", "-1"], "--ray-retries: expected an integer >= 0, got -1"),
    (["compare", "pointmass", "--algos", "reps@10", "--budget", "10", "--ray", "127.0.0.1:1"],
     "--ray: nothing answers at '127.0.0.1:1'"),
    (["train", "pointmass", "--sampler", "ray", "--ray-address", "ray://127.0.0.1:1"],
     "--ray-address: nothing answers at 'ray://127.0.0.1:1'"),
])
def test_bad_ray_options_are_one_line_errors(tmp_path, monkeypatch, capsys, argv, message):
    if "127.0.0.1:1" in " ".join(argv):
        pytest.importorskip("ray", reason=NO_RAY)
    monkeypatch.chdir(tmp_path)
    assert main(["--quiet", *argv]) == 2
    err = capsys.readouterr().err
    assert message in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "runs").exists()


def test_resume_with_a_ray_address_on_a_local_run_points_at_training_not_at_an_option_it_lacks(tmp_path, capsys):
    d = tmp_path / "r"
    assert main(["--quiet", "train", "pointmass", "--iterations", "1", "--out", str(d)]) == 0
    assert main(["--quiet", "resume", str(d), "--iterations", "2", "--ray-address", "auto"]) == 2
    err = capsys.readouterr().err
    assert "; train with --sampler ray to sample on Ray" in err and "add --sampler" not in err


# ------------------------------------------------------------------------------ sampling
@pytest.mark.slow
def test_serial_process_and_ray_samplers_give_bit_identical_batches(ray):
    from gpskit.sampling_ray import RaySampler

    factory = functools.partial(make_task, "peg2d")
    task = factory()
    ctrl = _controller(task)
    calls = [(0, [3, 1, 4, 1, 5]), (0, [9, 2, 6]), (0, [5])]
    samplers = {"serial": Sampler(factory), "process": Sampler(factory, workers=2),
                "ray": RaySampler(factory, workers=2)}
    got, trials = {}, {}
    try:
        pids = samplers["ray"].worker_pids()
        for name, s in samplers.items():
            got[name] = [s.sample(ctrl, c, seeds) for c, seeds in calls]
            trials[name] = s.trial(ctrl, 0)     # the line search's noiseless rollout
        # The same two actors ran every batch: each built its simulator once.
        assert samplers["ray"].worker_pids() == pids and len(set(pids)) == 2
    finally:
        for s in samplers.values():
            s.close()
    # A trial is one rollout: the process pool runs it in this process, Ray on an actor.
    np.testing.assert_array_equal(trials["serial"].X, trials["ray"].X, err_msg="ray trial")
    for name in ("process", "ray"):
        for a, b in zip(got["serial"], got[name]):
            for field in ("X", "U", "O", "distance", "seeds"):
                np.testing.assert_array_equal(getattr(a, field), getattr(b, field), err_msg=f"{name} {field}")


class SlowPointMass(PointMass):
    """A point mass whose steps take a while, so that a batch is long enough to kill a worker in."""

    def step(self, u):
        time.sleep(0.01)
        return super().step(u)


@pytest.mark.slow
def test_a_sampling_actor_killed_mid_batch_is_replaced_and_the_batch_unchanged(ray, caplog):
    from gpskit.sampling_ray import RaySampler

    ctrl = _controller(PointMass())
    seeds = [11, 12, 13, 14]                 # two per actor: about 0.8 s of steps each
    want = Sampler(PointMass).sample(ctrl, 0, seeds)
    sampler = RaySampler(SlowPointMass, workers=2)
    try:
        victim = sampler.worker_pids()[1]
        killer = threading.Timer(0.3, os.kill, (victim, signal.SIGKILL))
        killer.start()
        t0 = time.perf_counter()
        got = sampler.sample(ctrl, 0, seeds)
        killer.join()
        assert time.perf_counter() - t0 > 0.3      # the kill landed inside the batch
        assert sampler.worker_failures == 1
        assert victim not in sampler.worker_pids()
    finally:
        sampler.close()
    assert "a sampling worker died" in caplog.text and f"redraws seeds {seeds[2:]}" in caplog.text
    np.testing.assert_array_equal(got.X, want.X)
    np.testing.assert_array_equal(got.U, want.U)
    np.testing.assert_array_equal(got.seeds, seeds)


class DyingPointMass(PointMass):
    """A point mass whose process exits at its ``die_at``-th reset, while fewer than ``deaths``
    processes have (counted as files in ``marks``); never in the process that built it first
    (the test's, which holds the run's own copy of the task)."""

    def __init__(self, marks: str, die_at: int, deaths: int, driver: int):
        super().__init__()
        self.marks, self.die_at, self.deaths, self.driver = Path(marks), die_at, deaths, driver
        self.resets = 0

    def reset(self, condition):
        self.resets += 1
        if (os.getpid() != self.driver and self.resets == self.die_at
                and len(list(self.marks.iterdir())) < self.deaths):
            (self.marks / str(os.getpid())).touch()
            os._exit(1)
        return super().reset(condition)


def _dying_run(tmp_path, monkeypatch, name, deaths):
    marks = tmp_path / f"{name}-marks"
    marks.mkdir()
    factory = functools.partial(DyingPointMass, str(marks), 3, deaths, os.getpid())
    monkeypatch.setattr(runner, "make_task_factory", lambda cfg: factory)
    cfg = RunConfig(task="pointmass", iterations=4, samples=4, sampler="ray", workers=2)
    return Run.create(tmp_path / name, cfg), marks


@pytest.mark.slow
def test_a_sampling_actor_that_dies_mid_run_changes_no_metric(ray, tmp_path, monkeypatch):
    want = Run.create(tmp_path / "serial", RunConfig(task="pointmass", iterations=4, samples=4)).train(progress=False)
    run, marks = _dying_run(tmp_path, monkeypatch, "dying", deaths=1)
    got = run.train(progress=False)
    assert len(list(marks.iterdir())) >= 1      # an actor died, in the second iteration
    assert _strip(got) == _strip(want)


@pytest.mark.slow
def test_actors_that_keep_dying_stop_the_run_at_its_last_checkpoint(ray, tmp_path, monkeypatch, capsys):
    run, marks = _dying_run(tmp_path, monkeypatch, "doomed", deaths=100)
    with pytest.raises(WorkersLostError) as err:
        run.train(progress=False)
    # Each actor dies at its third rollout: both in iteration 2, both replacements in iteration 3.
    msg = str(err.value)
    assert "4 sampling workers died (more than the 3 a run survives" in msg, msg
    assert f"its checkpoint after iteration 2 is in {tmp_path / 'doomed'}" in msg
    assert "\n" not in msg
    assert Run.load(tmp_path / "doomed").iteration == 2


# ------------------------------------------------------------------------------ compare --ray
def _compare(out, *extra):
    return ["--quiet", "compare", "pointmass", "--algos", "lqr-flm,reps@10", "--seeds", "2", "--budget", "40",
            "--sweep", "reps.epsilon=0.5,1", "--sweep-seeds", "1", "--out", str(out), *extra]


def _sweep_rows(path):
    return [{k: v for k, v in r.items() if k != "wall_s"} for r in read_csv(path)]


@pytest.mark.slow
def test_compare_on_ray_writes_the_serial_comparison_and_resumes_skipping_finished_runs(ray, tmp_path, capsys):
    assert main(_compare(tmp_path / "serial")) == 0
    assert main(_compare(tmp_path / "ray", "--ray")) == 0
    for name in ("comparison.csv", "summary.csv", "chosen.json"):
        assert (tmp_path / "ray" / name).read_bytes() == (tmp_path / "serial" / name).read_bytes(), name
    assert _sweep_rows(tmp_path / "ray" / "sweep.csv") == _sweep_rows(tmp_path / "serial" / "sweep.csv")
    # Half finished: one run's directory lost. Only that run is trained again; the csv is the same.
    import shutil

    shutil.rmtree(tmp_path / "ray" / "runs" / "reps_epsilon-1.0@10" / "seed1")
    capsys.readouterr()
    assert main(_compare(tmp_path / "ray", "--ray")) == 0
    out = capsys.readouterr().out
    assert out.count("(skipped, ") == 2 + 3 and "reps:epsilon=1.0@10 seed 1: 40 samples" in out and "(trained, " in out
    assert (tmp_path / "ray" / "comparison.csv").read_bytes() == (tmp_path / "serial" / "comparison.csv").read_bytes()
    status = {(r["algo"], r["seed"]): r["status"] for r in read_csv(tmp_path / "ray" / "runs.csv")}
    assert status[("reps@10", 1)] == "trained" and status[("lqr-flm@5", 0)].startswith("skipped")


def _lock_holder(run_dir: Path) -> int | None:
    """The process that holds the run's lock (gpskit.experiment.runner.RunLock), by /proc/locks."""
    try:
        inode = os.stat(run_dir / ".lock").st_ino
        lines = Path("/proc/locks").read_text().splitlines()
    except OSError:
        return None
    for line in lines:
        parts = line.split()
        if "FLOCK" in parts and parts[-3].split(":")[-1] == str(inode):
            return int(parts[-4])
    return None


def _kill_mid_run(run_dir: Path, lo: int, hi: int, timeout: float = 120.0) -> int:
    """SIGKILL the process training ``run_dir`` once it has between ``lo`` and ``hi`` finished
    iterations; returns the iterations it had."""
    t_end = time.monotonic() + timeout
    while time.monotonic() < t_end:
        metrics = run_dir / "metrics.csv"
        done = len(read_csv(metrics)) if metrics.exists() else 0
        if lo <= done <= hi:
            pid = _lock_holder(run_dir)
            if pid is not None and pid != os.getpid():
                os.kill(pid, signal.SIGKILL)
                return done
        time.sleep(0.01)
    raise AssertionError(f"{run_dir} never had {lo}-{hi} iterations with a process holding its lock")


def _compare_in_thread(spec):
    from gpskit.experiment.compare import run_compare

    box = {}

    def target():
        try:
            box["result"] = run_compare(spec, report=lambda line: None)
        except BaseException as err:  # noqa: BLE001 - handed to the test's thread
            box["error"] = err

    thread = threading.Thread(target=target)
    thread.start()
    return thread, box


def _spec(out, ray: bool, retries: int = 3):
    from gpskit.experiment.compare import CompareSpec
    from gpskit.experiment.methods import parse_methods

    return CompareSpec(task="pointmass", methods=parse_methods("lqr-flm"), seeds={"": 2}, budget={"": 100},
                       out=out, ray=ray, ray_retries=retries)


@pytest.mark.slow
@pytest.mark.skipif(not Path("/proc/locks").exists(), reason="finds the run's process by /proc/locks (Linux)")
def test_a_runs_task_killed_mid_way_is_continued_from_its_checkpoint_with_the_same_metrics(ray, tmp_path):
    from gpskit.experiment.compare import run_compare

    run_compare(_spec(tmp_path / "serial", ray=False), report=lambda line: None)
    thread, box = _compare_in_thread(_spec(tmp_path / "ray", ray=True))
    victim = tmp_path / "ray" / "runs" / "lqr-flm@5" / "seed0"
    done = _kill_mid_run(victim, 2, 15)              # of 20 iterations
    thread.join(timeout=300)
    assert "error" not in box, box.get("error")
    assert 2 <= done <= 15
    status = {(r["algo"], r["seed"]): r["status"] for r in read_csv(tmp_path / "ray" / "runs.csv")}
    assert status[("lqr-flm@5", 0)] == "continued"      # the retried task went on from the checkpoint
    assert (tmp_path / "ray" / "comparison.csv").read_bytes() == \
        (tmp_path / "serial" / "comparison.csv").read_bytes()
    assert _strip(read_csv(victim / "metrics.csv")) == \
        _strip(read_csv(tmp_path / "serial" / "runs" / "lqr-flm@5" / "seed0" / "metrics.csv"))


@pytest.mark.slow
@pytest.mark.skipif(not Path("/proc/locks").exists(), reason="finds the run's process by /proc/locks (Linux)")
def test_a_runs_task_that_dies_past_its_retries_stops_the_comparison_in_one_line(ray, tmp_path):
    thread, box = _compare_in_thread(_spec(tmp_path / "ray", ray=True, retries=0))
    victim = tmp_path / "ray" / "runs" / "lqr-flm@5" / "seed1"
    done = _kill_mid_run(victim, 2, 15)
    thread.join(timeout=300)
    msg = str(box.get("error"))
    assert f"{victim}: its Ray task was started 1 times and its worker died each time (--ray-retries 0" in msg
    # The checkpoint is written before metrics.csv, so a kill between the two leaves it one
    # iteration ahead of the rows the kill was timed by; the message reports the checkpoint.
    held = Run.load(victim).iteration
    assert held in (done, done + 1)
    assert f"its checkpoint holds {held} iterations" in msg and "\n" not in msg
    # The other run finished and is in the comparison written so far; the killed one resumes.
    rows = read_csv(tmp_path / "ray" / "comparison.csv")
    assert {r["seed"] for r in rows} == {0}
