"""LQR-FLM on the numpy point mass: it learns within a stated budget, and is deterministic."""

import copy
from dataclasses import replace

import numpy as np
import pytest

from gpskit.algorithms.lqr_flm import LQRFLMConfig, init_state, iteration
from gpskit.experiment.runner import sample_seeds
from gpskit.sampling import Sampler
from gpskit.tasks.toy import PointMass
from gpskit.dynamics import DynamicsConfig
from gpskit.trajopt import TrajectoryStepConfig, init_pd
from gpskit.types import LinearGaussianController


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


@pytest.mark.parametrize("kw, field", [
    ({"fallback": "no"}, "fallback"), ({"fallback_tolerance": -0.1}, "fallback_tolerance"),
    ({"fallback_tolerance": float("inf")}, "fallback_tolerance"), ({"fallback_shrink": 0.0}, "fallback_shrink"),
    ({"fallback_shrink": 2.0}, "fallback_shrink"), ({"fallback_noise": -1.0}, "fallback_noise"),
    ({"fallback_noise": True}, "fallback_noise")])
def test_the_fallback_settings_name_the_bad_field(kw, field):
    with pytest.raises(ValueError, match=f"^{field}: "):
        LQRFLMConfig(**kw)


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


def test_a_clearly_worse_batch_falls_back_to_the_best_controller():
    """The step accepted on evidence: a controller whose batch costs far more than the best one's
    is not stepped from; the best is drawn again with less noise and a smaller step."""
    task, state, rows = run_toy("gmm", 5, iterations=6)
    cs = state.conditions[0]
    assert cs.best is not None and cs.best.cost <= min(r["cost"] for r in rows) + 1e-9
    # A batch from a controller that pushes the mass away: far worse than the best.
    bad = LinearGaussianController(cs.controller.K, cs.controller.k + 8.0, cs.controller.covar)
    state = replace(state, conditions=[replace(cs, controller=bad)])
    batch = Sampler(PointMass).sample(bad, 0, [11, 12, 13, 14, 15])
    cfg = LQRFLMConfig()
    after, row = iteration(cfg, state, [batch], [task.cost])
    new = after.conditions[0]
    assert row["fallbacks"] == 1 and row["kl"] == 0.0
    np.testing.assert_array_equal(new.controller.K, cs.best.controller.K)
    np.testing.assert_array_equal(new.controller.k, cs.best.controller.k)
    np.testing.assert_allclose(new.controller.covar, cfg.fallback_shrink * cs.best.controller.covar)
    assert new.resampled and new.step_mult == max(cfg.step.min_step_mult, 0.5 * min(cs.step_mult, cs.best.step_mult))
    assert new.prev_controller is bad and new.prev_dynamics is None
    # The next batch comes from the best itself: it is averaged in and stepped from.
    batch = Sampler(PointMass).sample(new.controller, 0, [21, 22, 23, 24, 25])
    later, row = iteration(cfg, after, [batch], [task.cost])
    assert row["fallbacks"] == 0 and row["kl"] > 0 and later.conditions[0].best.count == 2
    # Off, the same bad batch is stepped from.
    off = LQRFLMConfig(fallback=False)
    stepped, row = iteration(off, state, [Sampler(PointMass).sample(bad, 0, [11, 12, 13, 14, 15])], [task.cost])
    assert row["fallbacks"] == 0 and row["kl"] > 0


def test_without_the_adaptation_a_narrowing_lasts_one_step(monkeypatch):
    """adaptive_step = false keeps the multiplier at 1: the half step after a fallback and the
    tenth after a failed eta search apply to the next step only."""
    import gpskit.algorithms.lqr_flm as lqr_flm
    from gpskit.trajopt import EtaSearchError

    cfg = LQRFLMConfig(step=TrajectoryStepConfig(adaptive_step=False))
    task, state, rows = run_toy("gmm", 5, iterations=6)
    cs = state.conditions[0]
    # The best drawn at a narrowed step (after a failed search): the fallback still halves 1.
    state = replace(state, conditions=[replace(cs, step_mult=1.0, best=replace(cs.best, step_mult=0.1))])
    bad = LinearGaussianController(cs.controller.K, cs.controller.k + 8.0, cs.controller.covar)
    state = replace(state, conditions=[replace(state.conditions[0], controller=bad)])
    after, row = iteration(cfg, state, [Sampler(PointMass).sample(bad, 0, [11, 12, 13, 14, 15])], [task.cost])
    assert row["fallbacks"] == 1 and after.conditions[0].step_mult == 0.5
    # The step from the resampled best is taken at half the bound ...
    again = after.conditions[0].controller
    later, row = iteration(cfg, after, [Sampler(PointMass).sample(again, 0, [21, 22, 23, 24, 25])], [task.cost])
    assert row["fallbacks"] == 0 and row["step_mult"] == 0.5
    assert row["kl_bound"] == pytest.approx(cfg.step.bound(task.T, 0.5))
    # ... and the one after it at the whole bound again.
    assert later.conditions[0].step_mult == 1.0
    nxt = later.conditions[0].controller
    batch = Sampler(PointMass).sample(nxt, 0, [31, 32, 33, 34, 35])
    _, row = iteration(cfg, later, [batch], [task.cost])
    assert row["fallbacks"] == 0 and row["step_mult"] == 1.0
    assert row["kl_bound"] == pytest.approx(cfg.step.bound(task.T, 1.0))

    # A failed eta search narrows the next step to a tenth, and only that one.
    def fail(*args, **kwargs):
        raise EtaSearchError("eta search failed: no eta (test)")

    real = lqr_flm.trajectory_step
    monkeypatch.setattr(lqr_flm, "trajectory_step", fail)
    failed, row = iteration(cfg, later, [batch], [task.cost])
    assert row["fallbacks"] == 0 and row["update_failed"] == 1
    assert failed.conditions[0].step_mult == pytest.approx(0.1)
    monkeypatch.setattr(lqr_flm, "trajectory_step", real)
    same = failed.conditions[0].controller
    ok, row = iteration(cfg, failed, [Sampler(PointMass).sample(same, 0, [41, 42, 43, 44, 45])], [task.cost])
    assert row["fallbacks"] == 0 and row["step_mult"] == pytest.approx(0.1)
    assert ok.conditions[0].step_mult == 1.0


def solved_config(**step) -> LQRFLMConfig:
    """LQR-FLM's defaults with these trajectory-step settings."""
    return LQRFLMConfig(step=TrajectoryStepConfig(**step))


def test_a_solved_batch_shrinks_the_steps_exploration():
    """solved_shrink: the step from a batch whose every rollout passes the task's success test has
    its covariance times the factor; from a batch with one failure, from a task without a success
    test, or with the factor 1, the step is the plain one."""
    task, state, _ = run_toy("gmm", 5, iterations=6)
    cs = state.conditions[0]
    batch = Sampler(PointMass).sample(cs.controller, 0, [51, 52, 53, 54, 55])
    assert batch.success is None and not batch.solved       # the toy has no success test
    all_ok = replace(batch, success=np.ones(batch.N, dtype=bool))
    one_miss = replace(batch, success=np.array([True] * 4 + [False]))
    assert all_ok.solved and not one_miss.solved
    # iteration() updates the priors in place: each call gets its own copy of the state.
    # (The step multiplier's cap, solved_max_step_mult, is the next test's.)
    free = {"solved_max_step_mult": 100.0}
    plain, row = iteration(solved_config(solved_shrink=1.0, **free), copy.deepcopy(state), [all_ok], [task.cost])
    assert row["fallbacks"] == 0
    for b, cfg, factor in ((all_ok, solved_config(**free), 0.3), (one_miss, solved_config(**free), 1.0),
                           (batch, solved_config(**free), 1.0), (all_ok, solved_config(solved_shrink=0.5, **free), 0.5)):
        new, _ = iteration(cfg, copy.deepcopy(state), [b], [task.cost])
        a, p = new.conditions[0].controller, plain.conditions[0].controller
        np.testing.assert_array_equal(a.K, p.K)
        np.testing.assert_array_equal(a.covar, p.covar * factor)


def test_solved_steps_shrink_at_most_max_times_and_never_widen_the_step():
    """After ``solved_max_shrinks`` shrinks a solved batch leaves the covariance to the step, and
    a solved batch's step multiplier is at most ``solved_max_step_mult`` (a batch with a failure
    keeps the adapted one)."""
    task, state, _ = run_toy("gmm", 5, iterations=6)
    batch = Sampler(PointMass).sample(state.conditions[0].controller, 0, [51, 52, 53, 54, 55])
    all_ok = replace(batch, success=np.ones(batch.N, dtype=bool))
    one_miss = replace(batch, success=np.array([False] + [True] * 4))

    def run(b, shrinks=0, mult=8.0, **kw):
        st = copy.deepcopy(state)
        st.conditions[0] = replace(st.conditions[0], solved_shrinks=shrinks, step_mult=mult)
        new, row = iteration(solved_config(**kw), st, [b], [task.cost])
        return new.conditions[0], row

    wide, wide_row = run(one_miss)
    assert wide_row["step_mult"] > 2.0 and wide.solved_shrinks == 0
    capped, row = run(all_ok)
    assert row["step_mult"] == capped.step_mult == 1.0 and capped.solved_shrinks == 1
    free, row = run(all_ok, solved_max_step_mult=100.0)
    assert row["step_mult"] == wide_row["step_mult"]
    assert not np.allclose(capped.controller.K, free.controller.K)     # the cap made a smaller step
    np.testing.assert_array_equal(free.controller.covar, wide.controller.covar * 0.3)
    m = LQRFLMConfig().step.solved_max_shrinks
    last, _ = run(all_ok, shrinks=m - 1, solved_max_step_mult=100.0)
    np.testing.assert_array_equal(last.controller.covar, wide.controller.covar * 0.3)
    assert last.solved_shrinks == m
    done, _ = run(all_ok, shrinks=m, solved_max_step_mult=100.0)
    np.testing.assert_array_equal(done.controller.covar, wide.controller.covar)
    assert done.solved_shrinks == m
    two, _ = run(all_ok, shrinks=2, solved_max_shrinks=2, solved_max_step_mult=100.0)
    np.testing.assert_array_equal(two.controller.covar, wide.controller.covar)
    # A fallback keeps the count (else every drop would allow the full count again), and so does
    # a checkpoint.
    from gpskit.algorithms.lqr_flm import LQRFLM, fall_back
    from gpskit.trajopt import BestController

    cs = replace(state.conditions[0], solved_shrinks=3)
    best = BestController(cs.controller, -1.0, 1, 10.0, 1.0, 1.0)
    dropped, info = fall_back(LQRFLMConfig(), cs, best, 0)
    assert info["fallback"] and dropped.solved_shrinks == 3
    st = copy.deepcopy(state)
    st.conditions[0] = dropped
    algo = LQRFLM(LQRFLMConfig(), task)
    assert algo.load_state(algo.state_arrays(st)).conditions[0].solved_shrinks == 3


def test_a_mostly_solved_batch_bounds_the_step_without_shrinking():
    """solved_share: with LQR-FLM's default (0.6) a batch with 3 of 5 rollouts in bounds the next
    step multiplier at solved_max_step_mult (0.15, below the floor of 0.3) and leaves the
    covariance to the step; 2 of 5, a task without a success test, or solved_share 1 keep the
    adapted multiplier."""
    task, state, _ = run_toy("gmm", 5, iterations=6)
    batch = Sampler(PointMass).sample(state.conditions[0].controller, 0, [51, 52, 53, 54, 55])
    three = replace(batch, success=np.array([True, False, True, True, False]))
    two = replace(batch, success=np.array([True, False, False, True, False]))
    assert three.success_share == 0.6 and batch.success_share is None and not three.solved

    def run(b, **step):
        st = copy.deepcopy(state)
        st.conditions[0] = replace(st.conditions[0], step_mult=8.0)
        new, row = iteration(LQRFLMConfig(step=replace(LQRFLMConfig().step, **step)), st, [b], [task.cost])
        return new.conditions[0], row

    capped, row = run(three)
    assert row["step_mult"] == 0.15 and capped.solved_shrinks == 0
    assert row["kl_bound"] == pytest.approx(LQRFLMConfig().step.bound(task.T, 0.15))
    for b, step in ((two, {}), (batch, {}), (three, {"solved_share": 1.0})):
        _, wide = run(b, **step)
        assert wide["step_mult"] > 2.0
    # The bounded step is the plain step at multiplier 0.15: no covariance shrink.
    plain, _ = run(three, solved_share=1.0, min_step_mult=0.15, max_step_mult=0.15)
    np.testing.assert_array_equal(capped.controller.K, plain.controller.K)
    np.testing.assert_array_equal(capped.controller.covar, plain.controller.covar)


def test_a_fallback_after_a_small_solved_step_returns_to_the_floor():
    """The small steps from a mostly-in batch go below the floor; a fallback after one halves
    the smaller multiplier but never below min_step_mult, so the resampled batch starts again
    from the floor (the solved bound narrows it again if that batch is mostly in)."""
    from gpskit.algorithms.lqr_flm import fall_back
    from gpskit.trajopt import BestController

    _, state, _ = run_toy("gmm", 5, iterations=2)
    cfg = LQRFLMConfig()
    cs = replace(state.conditions[0], step_mult=0.15)
    best = BestController(cs.controller, -1.0, 1, 10.0, 1.0, 1.0)
    dropped, info = fall_back(cfg, cs, best, 0)
    assert info["fallback"] and dropped.step_mult == cfg.step.min_step_mult == 0.3
    wide = replace(cs, step_mult=2.0)
    assert fall_back(cfg, wide, best, 0)[0].step_mult == 0.5


@pytest.mark.parametrize("share, keep, kept", [(1.0, True, True), (0.6, True, True), (0.4, True, False),
                                               (None, True, False), (1.0, False, False)])
def test_a_fallback_draws_a_mostly_solved_best_at_its_own_noise(share, keep, kept):
    """A batch that costs clearly more than the best's drops its controller; the best is drawn
    again at its own covariance when its batch had at least solved_share (0.6) of its rollouts
    in and fallback_keeps_solved_noise is on, else at fallback_shrink (0.2) times it."""
    task, state, _ = run_toy("gmm", 5, iterations=2)
    cfg = LQRFLMConfig(fallback_keeps_solved_noise=keep)
    sampler = Sampler(PointMass)
    first = state.conditions[0].controller
    batch = sampler.sample(first, 0, [61, 62, 63, 64, 65])
    success = None if share is None else np.arange(batch.N) < round(share * batch.N)
    state, row = iteration(cfg, state, [replace(batch, success=success)], [task.cost])
    best = state.conditions[0].best
    assert row["fallbacks"] == 0 and best.controller is first and best.share == (None if share is None else share)
    # Far from the target every rollout costs much more than the best's batch.
    worse = sampler.sample(state.conditions[0].controller, 0, [66, 67, 68, 69, 70])
    worse = replace(worse, X=worse.X + 5.0, success=None if share is None else np.zeros(worse.N, dtype=bool))
    state, row = iteration(cfg, state, [worse], [task.cost])
    again = state.conditions[0]
    assert row["fallbacks"] == 1 and again.resampled
    np.testing.assert_array_equal(again.controller.K, first.K)
    np.testing.assert_array_equal(again.controller.covar, first.covar if kept else first.covar * cfg.fallback_shrink)
    assert again.best.share == best.share          # the dropped batch leaves the best as it was


def test_a_best_whose_redraws_miss_loses_its_noise_and_its_share_survives_a_checkpoint():
    """The best's own batches join the mean of its success share: a 5-of-5 best whose re-draw
    has none in is at 0.5, below solved_share, so the next fallback shrinks its covariance. The
    share is in the checkpoint."""
    from gpskit.algorithms.lqr_flm import LQRFLM

    task, state, _ = run_toy("gmm", 5, iterations=2)
    cfg = LQRFLMConfig()
    sampler = Sampler(PointMass)
    first = state.conditions[0].controller

    def step(state, seeds, success, shift=0.0):
        b = sampler.sample(state.conditions[0].controller, 0, seeds)
        return iteration(cfg, state, [replace(b, X=b.X + shift, success=np.full(b.N, success))], [task.cost])

    state, _ = step(state, [61, 62, 63, 64, 65], True)
    state, row = step(state, [66, 67, 68, 69, 70], False, shift=5.0)
    assert row["fallbacks"] == 1
    np.testing.assert_array_equal(state.conditions[0].controller.covar, first.covar)   # its own noise
    algo = LQRFLM(cfg, task)
    assert algo.load_state(algo.state_arrays(state)).conditions[0].best.share == 1.0
    state, row = step(state, [71, 72, 73, 74, 75], False)           # the re-draw: none in
    best = state.conditions[0].best
    assert row["fallbacks"] == 0 and best.count == 2 and best.share == 0.5
    assert algo.load_state(algo.state_arrays(state)).conditions[0].best.share == 0.5
    state, row = step(state, [76, 77, 78, 79, 80], False, shift=5.0)
    assert row["fallbacks"] == 1
    np.testing.assert_array_equal(state.conditions[0].controller.covar, first.covar * cfg.fallback_shrink)


def test_a_solved_batch_whose_step_fails_neither_shrinks_nor_counts(monkeypatch):
    """When no eta meets the bound on a solved batch, LQR-FLM keeps the controller as it is (no
    shrink) and the count of solved shrinks stays where it was."""
    from gpskit.algorithms import lqr_flm
    from gpskit.trajopt import EtaSearchError

    task, state, _ = run_toy("gmm", 5, iterations=6)
    cs = state.conditions[0]
    state.conditions[0] = replace(cs, solved_shrinks=2)
    batch = Sampler(PointMass).sample(cs.controller, 0, [51, 52, 53, 54, 55])
    all_ok = replace(batch, success=np.ones(batch.N, dtype=bool))

    def fail(*args, **kwargs):
        raise EtaSearchError("eta search failed: no eta (test)")

    monkeypatch.setattr(lqr_flm, "trajectory_step", fail)
    new, row = iteration(LQRFLMConfig(fallback=False), state, [all_ok], [task.cost])
    assert row["update_failed"] == 1
    assert new.conditions[0].controller is cs.controller and new.conditions[0].solved_shrinks == 2


@pytest.mark.parametrize("kw, field", [({"solved_shrink": 0.0}, "solved_shrink"), ({"solved_shrink": 1.5}, "solved_shrink"),
                                       ({"solved_shrink": float("nan")}, "solved_shrink"),
                                       ({"solved_max_shrinks": -1}, "solved_max_shrinks"),
                                       ({"solved_max_shrinks": 2.5}, "solved_max_shrinks"),
                                       ({"solved_max_step_mult": 0.0}, "solved_max_step_mult")])
def test_the_solved_settings_name_the_bad_field(kw, field):
    with pytest.raises(ValueError, match=field):
        solved_config(**kw)


def test_the_best_controller_survives_a_checkpoint(tmp_path):
    from gpskit.algorithms.lqr_flm import LQRFLM
    from gpskit.experiment.storage import load_npz, save_npz

    task, state, _ = run_toy("gmm", 5, iterations=4)
    algo = LQRFLM(LQRFLMConfig(), task)
    save_npz(tmp_path / "s.npz", algo.state_arrays(state))
    back = algo.load_state(load_npz(tmp_path / "s.npz")[0])
    a, b = state.conditions[0], back.conditions[0]
    for name in ("cost", "count", "first_cost", "step_mult", "eta"):
        assert getattr(a.best, name) == getattr(b.best, name)
    np.testing.assert_array_equal(a.best.controller.covar, b.best.controller.covar)
    assert a.resampled == b.resampled


def test_the_step_adaptation_reuses_the_cost_it_measured_to_the_bit():
    """Each iteration keeps E[controller | new models] for the next adaptation, where it is the
    cost of the controller that step starts from; without it (an older checkpoint) the next
    iteration computes it again and gives the same state."""
    from gpskit.trajopt.step import expected_cost

    task = PointMass()
    config = LQRFLMConfig()
    ctrl = init_pd(task.x0(0), task.q_index, task.qdot_index, task.T, kp=2.0, kd=0.5, init_var=1.0)
    state = init_state(config, [ctrl], 0)
    cost = task.cost
    sampler = Sampler(PointMass)
    for it in range(3):
        batch = sampler.sample(state.conditions[0].controller, 0, sample_seeds(0, it, 0, 5))
        before = copy.deepcopy(state)
        state, _ = iteration(config, state, [batch], [cost])
        cs = state.conditions[0]
        assert cs.measured_cost == expected_cost(cs.prev_controller, cs.prev_dynamics, cs.prev_cost) or (
            it == 0 and cs.measured_cost is None)
        if it == 2:
            forgot = replace(before, conditions=[replace(c, measured_cost=None) for c in before.conditions])
            again, _ = iteration(config, forgot, [batch], [cost])
            a, b = again.conditions[0], state.conditions[0]
            assert a.step_mult == b.step_mult and a.eta == b.eta
            np.testing.assert_array_equal(a.controller.K, b.controller.K)
            np.testing.assert_array_equal(a.controller.covar, b.controller.covar)


def test_line_search_candidates_and_fallbacks_keep_the_measured_cost_right():
    """A candidate keeps the step's previous controller and models, so their measured cost; a
    fallback has no models, so none."""
    from gpskit.algorithms.lqr_flm import fall_back, line_search_candidates
    from gpskit.trajopt.step import expected_cost

    task = PointMass()
    config = LQRFLMConfig(line_search="4,16")
    ctrl = init_pd(task.x0(0), task.q_index, task.qdot_index, task.T, kp=2.0, kd=0.5, init_var=1.0)
    state = init_state(config, [ctrl], 0)
    sampler = Sampler(PointMass)
    for it in range(2):
        batch = sampler.sample(state.conditions[0].controller, 0, sample_seeds(0, it, 0, 5))
        state, _ = iteration(config, state, [batch], [task.cost])
    cs = state.conditions[0]
    candidates = line_search_candidates(config, cs)
    assert candidates and cs.measured_cost is not None
    for c in candidates:
        assert c.measured_cost == expected_cost(c.prev_controller, c.prev_dynamics, c.prev_cost)
    back, _ = fall_back(config, cs, cs.best, 0)
    assert back.measured_cost is None and back.prev_dynamics is None
