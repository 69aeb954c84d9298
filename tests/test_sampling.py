"""Samplers: serial, process pool and Ray give the same rollouts for the same seeds."""

import numpy as np
import pytest

from gpskit.experiment.config import RunConfig
from gpskit.experiment.runner import Run
from gpskit.sampling import Sampler
from gpskit.tasks.base import SimulationError
from gpskit.tasks.toy import PointMass
from gpskit.trajopt import init_pd


def controller(task):
    return init_pd(task.x0(0), task.q_index, task.qdot_index, task.T, init_var=0.5)


def test_process_pool_matches_serial():
    task = PointMass()
    ctrl = controller(task)
    seeds = [3, 1, 4, 1, 5]
    serial = Sampler(PointMass).sample(ctrl, 0, seeds)
    pool = Sampler(PointMass, workers=2)
    try:
        parallel = pool.sample(ctrl, 0, seeds)
    finally:
        pool.close()
    np.testing.assert_array_equal(serial.X, parallel.X)
    np.testing.assert_array_equal(serial.U, parallel.U)
    np.testing.assert_array_equal(serial.seeds, seeds)


class Exploding(PointMass):
    """Goes unstable on the rollouts whose first noise draw is large."""

    def step(self, u):
        if abs(u[0]) > 2.5:
            raise SimulationError("diverged")
        return super().step(u)


def test_unstable_rollouts_are_replaced_and_reported(caplog):
    task = Exploding()
    ctrl = controller(task)
    batch = Sampler(Exploding, max_failures=50).sample(ctrl, 0, list(range(8)))
    assert batch.N == 8
    assert len(batch.failed_seeds) > 0
    assert not set(batch.failed_seeds) & set(batch.seeds.tolist())
    assert "went unstable" in caplog.text
    with pytest.raises(SimulationError, match="went unstable"):
        Sampler(Exploding, max_failures=0).sample(ctrl, 0, list(range(8)))


@pytest.mark.slow
def test_ray_sampler_matches_serial(tmp_path):
    import ray  # an optional extra of gpskit, part of the dev extra the tests install

    from gpskit.sampling_ray import RaySampler

    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    try:
        task = PointMass()
        ctrl = controller(task)
        seeds = [7, 8, 9]
        got = RaySampler(PointMass, workers=2).sample(ctrl, 0, seeds)
        want = Sampler(PointMass).sample(ctrl, 0, seeds)
        np.testing.assert_array_equal(got.X, want.X)
        # A whole run on Ray gives the metrics of a local run.
        a = Run.create(tmp_path / "ray", RunConfig(task="pointmass", iterations=2, sampler="ray", workers=2))
        b = Run.create(tmp_path / "local", RunConfig(task="pointmass", iterations=2))
        strip = lambda rows: [{k: v for k, v in r.items() if not k.startswith("time")} for r in rows]
        assert strip(a.train(progress=False)) == strip(b.train(progress=False))
    finally:
        ray.shutdown()


class SlowPointMass(PointMass):
    """A point mass whose steps take a while, so that a batch is long enough to kill a worker in."""

    def step(self, u):
        import time

        time.sleep(0.01)
        return super().step(u)


@pytest.mark.slow
def test_a_pool_process_killed_mid_batch_is_replaced_and_the_batch_unchanged(caplog):
    import os
    import signal
    import threading

    ctrl = controller(PointMass())
    seeds = [21, 22, 23, 24]
    want = Sampler(PointMass).sample(ctrl, 0, seeds)
    pool = Sampler(SlowPointMass, workers=2)
    try:
        pool.sample(ctrl, 0, [1, 2])                      # starts the pool
        victim = sorted(pool._pool._processes)[0]
        killer = threading.Timer(0.3, os.kill, (victim, signal.SIGKILL))
        killer.start()
        got = pool.sample(ctrl, 0, seeds)
        killer.join()
        assert pool.worker_failures == 1
        assert victim not in pool._pool._processes
    finally:
        pool.close()
    assert "a sampling worker died" in caplog.text
    np.testing.assert_array_equal(got.X, want.X)
    np.testing.assert_array_equal(got.U, want.U)
