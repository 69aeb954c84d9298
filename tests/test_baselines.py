"""The episodic baselines (REPS, REPS with synthetic samples, RWR, CEM) and iLQG with the true
dynamics: their weights, their refit, learning on a linear-quadratic toy, checkpoints."""

import numpy as np
import pytest

from gpskit.algorithms import ALGORITHMS
from gpskit.algorithms.cem import CEM, CEMConfig
from gpskit.algorithms.episodic import (cem_weights, costs_to_go, kl_to_uniform, reps_weights, rwr_weights,
                                        weight_costs, weighted_refit)
from gpskit.algorithms.ilqg import ILQG, ILQGConfig
from gpskit.algorithms.reps import REPS, REPSConfig, REPSSynthetic, REPSSyntheticConfig, simulate
from gpskit.algorithms.rwr import RWR, RWRConfig
from gpskit.experiment.runner import sample_seeds
from gpskit.experiment.storage import load_npz, save_npz
from gpskit.sampling import Sampler, rollout
from gpskit.trajopt import forward_pass, lqr_backward
from gpskit.types import LinearGaussianController
from lq_toy import LinearToy


def run_toy(cls, cfg, samples=20, iterations=10, seed=0):
    task = LinearToy()
    algo = cls(cfg, task)
    state = algo.init_state([task.initial_controller()], seed)
    sampler = Sampler(LinearToy)
    rows = []
    for it in range(iterations):
        batch = sampler.sample(algo.actors(state)[0], 0, sample_seeds(seed, it, 0, samples))
        state, row = algo.iteration(state, [batch])
        rows.append(row)
    return task, algo, state, rows


def noiseless_cost(task, controller):
    traj = rollout(task, controller, 0, None, noisy=False)
    return float(task.cost.evaluate(traj.X, traj.U).sum())


# ---------------------------------------------------------------------------- weights
@pytest.mark.parametrize("epsilon", [0.1, 0.5, 1.0, 2.0])
def test_reps_weights_meet_the_kl_bound(epsilon):
    rng = np.random.default_rng(0)
    costs = rng.gamma(2.0, 50.0, size=(7, 20)) + 1e3          # 7 independent duals, N = 20
    r = reps_weights(costs, epsilon)
    np.testing.assert_allclose(r.w.sum(axis=1), 1.0)
    # The bound is met and active (log 20 = 3.0 > epsilon, so it can bind).
    assert np.all(r.kl <= epsilon * (1 + 1e-9))
    np.testing.assert_allclose(r.kl, epsilon, rtol=1e-6)
    np.testing.assert_allclose(kl_to_uniform(r.w), r.kl)
    # The temperature minimises the dual g(eta) = eta eps + eta log mean exp(-c/eta).
    c = costs - costs.min(axis=1, keepdims=True)

    def dual(eta):
        a = -c / eta[:, None]
        amax = a.max(axis=1)
        return eta * epsilon + eta * (amax + np.log(np.mean(np.exp(a - amax[:, None]), axis=1)))

    for f in (0.9, 1.1):
        assert np.all(dual(r.eta) <= dual(r.eta * f) + 1e-9)
    np.testing.assert_allclose(r.dual, dual(r.eta), rtol=1e-9)
    # Lower cost, higher weight.
    for row_c, row_w in zip(costs, r.w):
        order = np.argsort(row_c)
        assert np.all(np.diff(row_w[order]) <= 1e-15)


def test_reps_weights_edge_cases():
    # A bound that cannot bind (>= log N) puts (almost) all weight on the best sample.
    r = reps_weights(np.array([[3.0, 1.0, 2.0]]), epsilon=5.0)
    assert r.w[0, 1] > 0.999 and r.kl[0] <= 5.0
    # Equal costs: uniform weights, KL 0.
    r = reps_weights(np.full((1, 4), 7.0), epsilon=1.0)
    np.testing.assert_allclose(r.w, 0.25)
    assert r.kl[0] == pytest.approx(0.0) and np.isinf(r.eta[0])
    with pytest.raises(ValueError, match="epsilon"):
        reps_weights(np.ones((1, 3)), epsilon=0.0)
    with pytest.raises(ValueError, match="costs"):
        reps_weights(np.array([[1.0, np.nan]]), epsilon=1.0)


def test_rwr_and_cem_weights_sum_to_one_and_favour_low_cost():
    rng = np.random.default_rng(1)
    costs = rng.normal(100.0, 30.0, size=(5, 20))
    for w in (rwr_weights(costs, 0.1), rwr_weights(costs, 1.0), cem_weights(costs, 0.2)):
        np.testing.assert_allclose(w.sum(axis=1), 1.0)
        assert np.all(w >= 0)
        for row_c, row_w in zip(costs, w):
            order = np.argsort(row_c)
            assert np.all(np.diff(row_w[order]) <= 1e-15)     # non-increasing in cost
            assert row_w[order[0]] > row_w[order[-1]]
    # RWR: the temperature is a fraction of the cost range: best/worst weight ratio exp(1/tau).
    w = rwr_weights(costs, 0.25)
    ratio = w.max(axis=1) / w.min(axis=1)
    np.testing.assert_allclose(ratio, np.exp(4.0))
    # CEM: exactly round(0.2 * 20) = 4 elites with weight 1/4, and they are the 4 cheapest.
    w = cem_weights(costs, 0.2)
    assert np.all((w > 0).sum(axis=1) == 4)
    np.testing.assert_allclose(w[w > 0], 0.25)
    for row_c, row_w in zip(costs, w):
        assert set(np.flatnonzero(row_w)) == set(np.argsort(row_c)[:4])
    with pytest.raises(ValueError, match="elite_fraction"):
        cem_weights(costs, 0.0)
    with pytest.raises(ValueError, match="temperature"):
        rwr_weights(costs, -1.0)


def test_per_step_weights_use_costs_to_go():
    step = np.arange(12, dtype=float).reshape(3, 4)          # N = 3, T = 4
    np.testing.assert_allclose(costs_to_go(step)[:, 0], step.sum(axis=1))
    np.testing.assert_allclose(costs_to_go(step)[:, -1], step[:, -1])
    assert weight_costs(step, "episodic").shape == (1, 3)
    np.testing.assert_allclose(weight_costs(step, "per-step"), costs_to_go(step).T)


# ---------------------------------------------------------------------------- refit
def test_weighted_refit_recovers_a_linear_gaussian_controller():
    """With many uniformly weighted samples and no prior the refit is the ML estimate: it recovers
    the controller that drew the actions."""
    rng = np.random.default_rng(2)
    T, dX, dU, N = 3, 4, 2, 4000
    K = rng.standard_normal((T, dU, dX))
    k = rng.standard_normal((T, dU))
    S = np.array([[0.5, 0.1], [0.1, 0.2]])
    X = rng.standard_normal((N, T, dX))
    U = np.einsum("tux,ntx->ntu", K, X) + k + rng.multivariate_normal(np.zeros(dU), S, size=(N, T))
    prev = LinearGaussianController(np.zeros((T, dU, dX)), np.zeros((T, dU)), np.tile(np.eye(dU), (T, 1, 1)))
    new = weighted_refit(prev, X, U, np.full(N, 1.0 / N), prior_strength=0.0)
    np.testing.assert_allclose(new.K, K, atol=0.05)
    np.testing.assert_allclose(new.k, k, atol=0.05)
    np.testing.assert_allclose(new.covar, np.tile(S, (T, 1, 1)), atol=0.05)


def test_weighted_refit_with_fewer_samples_than_parameters_keeps_unseen_gains():
    """N = 5 samples, 11 parameters per action, all samples sharing x_0: the fit is well posed,
    the gains in directions no sample spans stay at the previous ones, and the fit follows the
    samples where they do vary."""
    rng = np.random.default_rng(3)
    T, dX, dU, N = 2, 10, 1, 5
    prev = LinearGaussianController(rng.standard_normal((T, dU, dX)), np.zeros((T, dU)),
                                    np.tile(np.eye(dU), (T, 1, 1)))
    X = np.zeros((N, T, dX))
    X[:, 1, 0] = rng.standard_normal(N)                         # only x[0] varies, at t = 1
    U = rng.standard_normal((N, T, dU))
    new = weighted_refit(prev, X, U, np.full(N, 1.0 / N), prior_strength=2.0)
    assert np.all(np.isfinite(new.K)) and np.all(np.linalg.eigvalsh(new.covar) > 0)
    np.testing.assert_allclose(new.K[0], prev.K[0], atol=1e-12)  # no spread at t = 0
    np.testing.assert_allclose(new.K[1, :, 1:], prev.K[1, :, 1:], atol=1e-8)
    # With the samples' own weight (N = 5) against 2 pseudo-samples, the offset at t = 0 moves
    # 5/7 of the way from the previous one to the samples' mean action.
    np.testing.assert_allclose(new.k[0], 5 / 7 * U[:, 0].mean(axis=0), atol=1e-10)


# ---------------------------------------------------------------------------- learning
@pytest.mark.parametrize("cls, cfg", [
    (REPS, REPSConfig()), (REPSSynthetic, REPSSyntheticConfig()), (RWR, RWRConfig()), (CEM, CEMConfig()),
    (REPS, REPSConfig(weighting="per-step")), (REPSSynthetic, REPSSyntheticConfig(dynamics_prior="gmm")),
], ids=["reps", "reps-synthetic", "rwr", "cem", "reps-per-step", "reps-synthetic-gmm"])
def test_baseline_lowers_cost_of_linear_quadratic_toy(cls, cfg):
    """Budget: 10 iterations of 20 samples. The PD controller holding the start costs 29.0
    (noiseless; the LQR optimum is 6.0); each baseline must bring both the sampled and the
    noiseless cost below 60 % of where it started (measured: 8-15 over seeds 0-2)."""
    task, algo, state, rows = run_toy(cls, cfg)
    start = noiseless_cost(task, task.initial_controller())
    assert start == pytest.approx(29.0, abs=0.1)
    assert rows[-1]["cost"] < 0.6 * rows[0]["cost"]
    assert noiseless_cost(task, algo.actors(state)[0]) < 0.6 * start
    assert rows[-1]["samples"] == 200


def test_reps_kl_in_metrics_and_synthetic_samples_do_not_count():
    _, _, _, rows = run_toy(REPS, REPSConfig(epsilon=0.5), iterations=2)
    assert all(r["kl"] == pytest.approx(0.5, rel=1e-6) for r in rows)
    _, _, _, rows = run_toy(REPSSynthetic, REPSSyntheticConfig(synthetic=500), iterations=2)
    assert [r["samples"] for r in rows] == [20, 40]
    assert rows[0]["n_eff"] > 20          # the weights spread over real and synthetic rollouts


def test_simulate_matches_the_forward_pass():
    task = LinearToy()
    dyn = task.exact_dynamics()
    ctrl = task.initial_controller(var=0.3)
    X, U = simulate(dyn, ctrl, 20000, np.random.default_rng(0))
    mu, _ = forward_pass(ctrl, dyn)
    np.testing.assert_allclose(X.mean(axis=0), mu[:, :4], atol=0.03)
    np.testing.assert_allclose(U.mean(axis=0), mu[:, 4:], atol=0.03)


@pytest.mark.parametrize("name", ["reps", "reps-synthetic", "rwr", "cem"])
def test_same_seed_same_result_and_checkpoint_round_trip(name, tmp_path):
    cls = ALGORITHMS[name]
    cfg = {"reps": REPSConfig(), "reps-synthetic": REPSSyntheticConfig(dynamics_prior="gmm"),
           "rwr": RWRConfig(), "cem": CEMConfig(extra_noise=0.01, noise_decay=0.9)}[name]
    _, algo, state, a = run_toy(cls, cfg, iterations=3, seed=4)
    _, _, _, b = run_toy(cls, cfg, iterations=3, seed=4)
    assert a == b
    save_npz(tmp_path / "c.npz", {"state": algo.state_arrays(state)})
    arrays, _ = load_npz(tmp_path / "c.npz")
    loaded = algo.load_state(arrays["state"])
    assert loaded.iteration == 3 and loaded.samples == 60 and loaded.seed == 4
    np.testing.assert_array_equal(loaded.controllers[0].K, state.controllers[0].K)
    np.testing.assert_array_equal(loaded.controllers[0].covar, state.controllers[0].covar)
    np.testing.assert_array_equal(loaded.prev_controllers[0].k, state.prev_controllers[0].k)
    # The loaded state continues exactly as the original.
    sampler = Sampler(LinearToy)
    batch = sampler.sample(algo.actors(state)[0], 0, sample_seeds(4, 3, 0, 20))
    s1, r1 = algo.iteration(state, [batch])
    s2, r2 = algo.iteration(loaded, [batch])
    assert r1 == r2
    np.testing.assert_array_equal(s1.controllers[0].K, s2.controllers[0].K)


def test_configs_refuse_bad_values_by_name():
    with pytest.raises(ValueError, match="epsilon"):
        REPSConfig(epsilon=-1)
    with pytest.raises(ValueError, match="weighting"):
        REPSConfig(weighting="sometimes")
    with pytest.raises(ValueError, match="temperature"):
        RWRConfig(temperature=0)
    with pytest.raises(ValueError, match="elite_fraction"):
        CEMConfig(elite_fraction=1.5)
    with pytest.raises(ValueError, match="synthetic"):
        REPSSyntheticConfig(synthetic=-1)
    with pytest.raises(ValueError, match="prior_strength"):
        CEMConfig(prior_strength="a lot")
    with pytest.raises(ValueError, match="mu_factor"):
        ILQGConfig(mu_factor=1.0)


# ---------------------------------------------------------------------------- iLQG
def test_ilqg_reaches_the_analytic_lqr_optimum():
    """On a linear system with a quadratic cost one iLQG iteration (exact Jacobians, no
    regularisation) is the LQR solution: same gains as lqr_backward on the same problem, and the
    same (optimal) cost; further iterations stay there."""
    task = LinearToy()
    algo = ILQG(ILQGConfig(mu_init=0.0, mu_min=0.0), task)
    state = algo.init_state([task.initial_controller()], 0)
    opt = lqr_backward(task.exact_dynamics(), task.exact_cost())
    optimum = noiseless_cost(task, opt)
    assert optimum == pytest.approx(6.02, abs=0.01)
    sampler = Sampler(LinearToy)
    rows = []
    for it in range(3):
        batch = sampler.sample(algo.actors(state)[0], 0, [it])
        state, row = algo.iteration(state, [batch])
        rows.append(row)
        if it == 0:
            np.testing.assert_allclose(state.controllers[0].K, opt.K, rtol=1e-6, atol=1e-8)
            np.testing.assert_allclose(state.controllers[0].k, opt.k, rtol=1e-6, atol=1e-8)
    assert rows[0]["cost"] == pytest.approx(29.0, abs=0.1)   # the PD controller it started from
    assert rows[1]["cost"] == pytest.approx(optimum, rel=1e-8)
    assert rows[2]["cost"] == pytest.approx(optimum, rel=1e-8)
    assert noiseless_cost(task, state.controllers[0]) == pytest.approx(optimum, rel=1e-8)


def test_ilqg_needs_a_task_that_linearises():
    from gpskit.tasks.toy import PointMass

    task = PointMass()
    ctrl = LinearToy(T=task.T).initial_controller()
    with pytest.raises(ValueError, match="cannot linearise"):
        ILQG(ILQGConfig(), task).init_state([ctrl], 0)


def test_mujoco_linearize_step_matches_finite_differences_of_step():
    from gpskit.tasks.peg import Peg2D

    task = Peg2D(T=10)
    rng = np.random.default_rng(0)
    task.reset(0)
    for _ in range(3):
        task.step(rng.standard_normal(task.dU))
    u = rng.standard_normal(task.dU)
    before = task.get_physics_state()
    Fx, Fu, x_next = task.linearize_step(u, eps=1e-6)
    np.testing.assert_array_equal(task.get_physics_state(), before)     # simulation untouched
    x1, _ = task.step(u)
    np.testing.assert_allclose(x_next, x1, atol=1e-12)
    du = 1e-4 * rng.standard_normal(task.dU)
    task.set_physics_state(before)
    x2, _ = task.step(u + du)
    np.testing.assert_allclose(x2 - x1, Fu @ du, atol=1e-9)
    assert np.abs(x2 - x1).max() > 1e-6
    # Site columns of Fx are zero; joint columns act through (q, qdot).
    assert np.all(Fx[:, task.site_pos_index.ravel()] == 0)
    with pytest.raises(ValueError, match="u:"):
        task.linearize_step(np.ones(2))


def test_ilqg_checkpoint_round_trip(tmp_path):
    task = LinearToy()
    algo = ILQG(ILQGConfig(), task)
    state = algo.init_state([task.initial_controller()], 0)
    sampler = Sampler(LinearToy)
    state, _ = algo.iteration(state, [sampler.sample(algo.actors(state)[0], 0, [0])])
    save_npz(tmp_path / "c.npz", {"state": algo.state_arrays(state)})
    loaded = algo.load_state(load_npz(tmp_path / "c.npz")[0]["state"])
    assert loaded.mu == state.mu and loaded.rollouts == state.rollouts
    batch = sampler.sample(algo.actors(state)[0], 0, [1])
    s1, r1 = algo.iteration(state, [batch])
    s2, r2 = algo.iteration(loaded, [batch])
    assert r1 == r2
    np.testing.assert_array_equal(s1.controllers[0].k, s2.controllers[0].k)
