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
    got = {}
    try:
        pids = samplers["ray"].worker_pids()
        for name, s in samplers.items():
            got[name] = [s.sample(ctrl, c, seeds) for c, seeds in calls]
        # The same two actors ran every batch: each built its simulator once.
        assert samplers["ray"].worker_pids() == pids and len(set(pids)) == 2
    finally:
        for s in samplers.values():
            s.close()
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
