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
