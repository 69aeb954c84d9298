"""LQR-FLM on the numpy point mass: it learns within a stated budget, and is deterministic."""

import numpy as np
import pytest

from gpskit.algorithms.lqr_flm import LQRFLMConfig, init_state, iteration
from gpskit.experiment.runner import sample_seeds
from gpskit.sampling import Sampler
from gpskit.tasks.toy import PointMass
from gpskit.dynamics import DynamicsConfig
from gpskit.trajopt import TrajectoryStepConfig, init_pd


def run_toy(prior: str, samples: int, iterations: int, seed: int = 0):
    task = PointMass()
    cfg = LQRFLMConfig(dynamics=DynamicsConfig(prior=prior))
    ctrl = init_pd(task.x0(0), task.q_index, task.qdot_index, task.T, kp=2.0, kd=0.5, init_var=1.0)
    state = init_state(cfg, [ctrl], seed)
    sampler = Sampler(PointMass)
    rows = []
    for it in range(iterations):
        batch = sampler.sample(state.conditions[0].controller, 0, sample_seeds(seed, it, 0, samples))
        state, row = iteration(cfg, state, [batch], [task.cost])
        rows.append(row)
    return task, state, rows


@pytest.mark.parametrize("prior, samples", [("gmm", 5), ("none", 10)])
def test_lqr_flm_drives_point_mass_to_target(prior, samples):
    task, state, rows = run_toy(prior, samples, iterations=12)
    first, last = rows[0], rows[-1]
    # The initial PD controller holds the start, 1.28 from the target (its noise spreads the
    # samples, so their mean distance is 0.5-0.9 over seeds).
    assert first["distance"] > 0.5
    # Within 12 iterations the mean final distance of an iteration's samples drops below 0.1 ...
    assert min(r["distance"] for r in rows) < 0.1
    # ... the last three iterations average below 0.15, and the cost falls from about 29 to
    # below zero (the log term turns negative near the target).
    assert np.mean([r["distance"] for r in rows[-3:]]) < 0.15
    assert first["cost"] > 20 and last["cost"] < 0
    assert rows[-1]["samples"] == 12 * samples
    # The final controller's noiseless rollout reaches the target.
    mean = Sampler(PointMass).sample(state.conditions[0].controller, 0, [0], noisy=False)
    assert mean.distance[0] < 0.1


def test_lqr_flm_same_seed_same_metrics_other_seed_differs():
    _, _, a = run_toy("gmm", 5, iterations=5, seed=3)
    _, _, b = run_toy("gmm", 5, iterations=5, seed=3)
    _, _, c = run_toy("gmm", 5, iterations=5, seed=4)
    assert a == b
    assert [r["distance"] for r in a] != [r["distance"] for r in c]


def test_lqr_flm_respects_kl_bound_each_iteration():
    _, _, rows = run_toy("gmm", 5, iterations=6)
    for r in rows:
        assert r["kl_converged"]
        assert r["kl"] <= 1.1 * r["kl_bound"]


def test_lqr_flm_config_refuses_bad_values():
    with pytest.raises(ValueError, match="kl_step"):
        TrajectoryStepConfig(kl_step=-1.0)
    with pytest.raises(ValueError, match="prior: expected one of 'gmm', 'none'"):
        DynamicsConfig(prior="sometimes")
    with pytest.raises(ValueError, match="min_step_mult"):
        TrajectoryStepConfig(min_step_mult=5.0, max_step_mult=1.0)
    with pytest.raises(ValueError, match="batches, costs"):
        task, state, _ = run_toy("gmm", 5, iterations=1)
        iteration(LQRFLMConfig(), state, [], [])


def test_failed_eta_search_keeps_controller_and_is_reported(monkeypatch, caplog):
    import gpskit.algorithms.lqr_flm as lqr_flm
    from gpskit.trajopt import EtaSearchError

    task, state, _ = run_toy("gmm", 5, iterations=2)
    before = state.conditions[0]

    def fail(*args, **kwargs):
        raise EtaSearchError("eta search failed: no eta (test)")

    monkeypatch.setattr(lqr_flm, "trajectory_step", fail)
    batch = Sampler(PointMass).sample(before.controller, 0, [1, 2, 3, 4, 5])
    after, row = iteration(LQRFLMConfig(), state, [batch], [task.cost])
    assert after.conditions[0].controller is before.controller
    assert row["update_failed"] == 1 and row["kl_converged"] is False and row["kl"] == 0.0
    assert after.conditions[0].step_mult < before.step_mult
    assert "keeping the current controller" in caplog.text
