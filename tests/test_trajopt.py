"""LQR passes, KL and the eta dual against independent references."""

from pathlib import Path

import numpy as np
import pytest
from scipy.linalg import solve_discrete_are

from gpskit import LinearGaussianController, LinearGaussianDynamics, QuadraticCost
from gpskit.trajopt import (NotPositiveDefiniteError, StepAdaptation, cost_to_go, expected_cost,
                            forward_pass, init_lqr, init_pd, kl_augmented_cost, kl_constrained_update,
                            lqr_backward, trajectory_kl)
from helpers import random_controller, random_cost, random_dynamics, random_problem, random_spd

DATA = Path(__file__).parent / "data"


def lti_problem(rng, T=300, dX=4, dU=2):
    A = np.eye(dX) + 0.1 * rng.standard_normal((dX, dX))
    B = rng.standard_normal((dX, dU))
    Q = random_spd(rng, dX)
    R = random_spd(rng, dU, 0.5)
    Fm = np.tile(np.concatenate([A, B], 1), (T - 1, 1, 1))
    dyn = LinearGaussianDynamics(Fm, np.zeros((T - 1, dX)), np.tile(1e-3 * np.eye(dX), (T - 1, 1, 1)),
                                 np.zeros(dX), np.eye(dX))
    Cm = np.zeros((T, dX + dU, dX + dU))
    Cm[:, :dX, :dX] = Q
    Cm[:, dX:, dX:] = R
    return A, B, Q, R, dyn, QuadraticCost(Cm, np.zeros((T, dX + dU)))


def test_lqr_backward_matches_discrete_riccati():
    rng = np.random.default_rng(1)
    A, B, Q, R, dyn, cost = lti_problem(rng)
    P = solve_discrete_are(A, B, Q, R)
    K_inf = -np.linalg.solve(R + B.T @ P @ B, B.T @ P @ A)
    ctrl = lqr_backward(dyn, cost)
    for t in range(5):
        np.testing.assert_allclose(ctrl.K[t], K_inf, rtol=1e-6, atol=1e-8)
        np.testing.assert_allclose(ctrl.covar[t], np.linalg.inv(R + B.T @ P @ B), rtol=1e-6)
    np.testing.assert_allclose(ctrl.k[:5], 0.0, atol=1e-10)
    V = cost_to_go(dyn, cost)
    np.testing.assert_allclose(V[:-1, :-1], P, rtol=1e-6)
    # The last step has no future: u is free, K = 0 and covar = R⁻¹.
    np.testing.assert_allclose(ctrl.K[-1], 0.0, atol=1e-12)
    np.testing.assert_allclose(ctrl.covar[-1], np.linalg.inv(R), rtol=1e-10)


def test_lqr_backward_affine_terms_match_brute_force():
    """A tracking problem: the optimal open-loop mean equals a direct quadratic solve."""
    rng = np.random.default_rng(2)
    T, dX, dU = 6, 3, 2
    dyn = random_dynamics(rng, T, dX, dU)
    cost = random_cost(rng, T, dX, dU)
    ctrl = lqr_backward(dyn, cost)
    mu, _ = forward_pass(ctrl, dyn)
    # Brute force: minimise Σ l_t(z_t) over u_0..u_{T-1} for deterministic dynamics from x0_mean.
    n = T * dU
    def traj(u_flat):
        U = u_flat.reshape(T, dU)
        x = dyn.x0_mean.copy()
        Z = []
        for t in range(T):
            Z.append(np.concatenate([x, U[t]]))
            if t < T - 1:
                x = dyn.Fm[t] @ Z[-1] + dyn.fv[t]
        return np.array(Z)
    total = lambda u: cost.evaluate(traj(u)).sum()
    # The objective is quadratic in u: recover its Hessian and gradient exactly by differences.
    eps = 1.0
    f0 = total(np.zeros(n))
    H = np.empty((n, n))
    g = np.empty(n)
    E = np.eye(n) * eps
    for i in range(n):
        g[i] = (total(E[i]) - total(-E[i])) / (2 * eps)
        for j in range(n):
            H[i, j] = (total(E[i] + E[j]) - total(E[i]) - total(E[j]) + f0) / (eps * eps)
    u_star = np.linalg.solve(0.5 * (H + H.T), -g)
    np.testing.assert_allclose(mu[:, dX:].ravel(), u_star, rtol=1e-6, atol=1e-8)


def test_lqr_backward_raises_when_quu_indefinite():
    rng = np.random.default_rng(3)
    T, dX, dU = 5, 3, 2
    dyn = random_dynamics(rng, T, dX, dU)
    cost = random_cost(rng, T, dX, dU)
    Cm = cost.Cm.copy()
    Cm[2, dX:, dX:] = -np.eye(dU)
    with pytest.raises(NotPositiveDefiniteError) as info:
        lqr_backward(dyn, QuadraticCost(Cm, cost.cv, cost.cc))
    assert info.value.t == 2
    assert info.value.min_eig < 0


def simulate(rng, controller, dyn, n):
    T, dX, dU = dyn.T, dyn.dX, dyn.dU
    X = np.empty((n, T, dX))
    U = np.empty((n, T, dU))
    x = rng.multivariate_normal(dyn.x0_mean, dyn.x0_covar, size=n)
    Ld = np.linalg.cholesky(dyn.covar)
    for t in range(T):
        X[:, t] = x
        U[:, t] = x @ controller.K[t].T + controller.k[t] + rng.standard_normal((n, dU)) @ controller.chol[t].T
        if t < T - 1:
            x = np.concatenate([x, U[:, t]], 1) @ dyn.Fm[t].T + dyn.fv[t] + rng.standard_normal((n, dX)) @ Ld[t].T
    return X, U


def test_forward_pass_matches_monte_carlo():
    rng = np.random.default_rng(4)
    T, dX, dU = 8, 3, 2
    dyn = random_dynamics(rng, T, dX, dU, noise=0.05)
    ctrl = random_controller(rng, T, dX, dU)
    mu, sigma = forward_pass(ctrl, dyn)
    X, U = simulate(rng, ctrl, dyn, 200_000)
    Z = np.concatenate([X, U], 2)
    np.testing.assert_allclose(Z.mean(0), mu, atol=0.02)
    emp = np.einsum("nti,ntj->tij", Z - Z.mean(0), Z - Z.mean(0)) / len(Z)
    np.testing.assert_allclose(emp, sigma, atol=0.03 * np.abs(sigma).max())


def test_trajectory_kl_matches_monte_carlo():
    rng = np.random.default_rng(5)
    T, dX, dU = 6, 3, 2
    dyn = random_dynamics(rng, T, dX, dU, noise=0.05)
    new = random_controller(rng, T, dX, dU)
    prev = random_controller(rng, T, dX, dU, var=0.8)
    mu, sigma = forward_pass(new, dyn)
    kl = trajectory_kl(new, prev, mu, sigma)
    X, U = simulate(rng, new, dyn, 200_000)
    samples = (new.log_prob(X, U) - prev.log_prob(X, U)).sum(axis=1)
    stderr = samples.std() / np.sqrt(len(samples))
    assert abs(samples.mean() - kl) < 4 * stderr
    assert kl > 10 * stderr  # the comparison is not trivially zero
    # A controller has zero KL to itself.
    assert abs(trajectory_kl(new, new, mu, sigma)) < 1e-10


def test_expected_cost_matches_monte_carlo():
    rng = np.random.default_rng(6)
    T, dX, dU = 6, 3, 2
    dyn = random_dynamics(rng, T, dX, dU, noise=0.05)
    ctrl = random_controller(rng, T, dX, dU)
    cost = random_cost(rng, T, dX, dU)
    X, U = simulate(rng, ctrl, dyn, 200_000)
    mc = cost.evaluate(np.concatenate([X, U], 2)).sum(1)
    assert abs(mc.mean() - expected_cost(ctrl, dyn, cost)) < 4 * mc.std() / np.sqrt(len(mc))


def test_kl_augmented_cost_is_cost_over_eta_minus_log_prob():
    rng = np.random.default_rng(7)
    T, dX, dU = 5, 3, 2
    cost = random_cost(rng, T, dX, dU)
    prev = random_controller(rng, T, dX, dU)
    eta = 3.7
    aug = kl_augmented_cost(cost, prev, eta)
    X = rng.standard_normal((10, T, dX))
    U = rng.standard_normal((10, T, dU))
    Z = np.concatenate([X, U], 2)
    lhs = aug.evaluate(Z)
    rhs = cost.evaluate(Z) / eta - prev.log_prob(X, U)
    # Equal up to the dropped per-step constants of the log-density (log det and 2π).
    const = 0.5 * (prev.logdet_covar + dU * np.log(2 * np.pi))
    np.testing.assert_allclose(lhs, rhs - const, rtol=1e-10, atol=1e-10)
    with pytest.raises(ValueError, match="eta"):
        kl_augmented_cost(cost, prev, 0.0)


@pytest.mark.parametrize("seed", range(6))
def test_kl_constrained_update_meets_bound(seed):
    rng = np.random.default_rng(100 + seed)
    T, dX, dU = 20, 5, 3
    dyn = random_dynamics(rng, T, dX, dU)
    cost = random_cost(rng, T, dX, dU)
    prev = random_controller(rng, T, dX, dU)
    bound = float(10 ** rng.uniform(-1, 1.5))
    result = kl_constrained_update(dyn, cost, prev, bound, tolerance=0.1)
    controller, eta, kl = result
    assert result.converged
    mu, sigma = forward_pass(controller, dyn)
    true_kl = trajectory_kl(controller, prev, mu, sigma)
    assert true_kl == pytest.approx(kl, rel=1e-9)
    if eta > 1e-8 * 1.001:          # active constraint: KL within tolerance of the bound
        assert abs(true_kl - bound) <= 0.1 * bound
    else:                            # inactive: below the bound
        assert true_kl <= bound
    # The update improves the expected cost over the previous controller.
    assert expected_cost(controller, dyn, cost) < expected_cost(prev, dyn, cost)


def test_kl_constrained_update_raises_eta_when_quu_indefinite(caplog):
    rng = np.random.default_rng(8)
    T, dX, dU = 15, 4, 2
    dyn = random_dynamics(rng, T, dX, dU)
    cost = random_cost(rng, T, dX, dU)
    Cm = cost.Cm.copy()
    Cm[:, dX:, dX:] -= 5.0 * np.eye(dU)   # concave in u: only the KL term can make Q_uu PD
    cost = QuadraticCost(Cm, cost.cv, cost.cc)
    prev = random_controller(rng, T, dX, dU)
    with pytest.raises(NotPositiveDefiniteError):
        lqr_backward(dyn, kl_augmented_cost(cost, prev, 1e-3))
    result = kl_constrained_update(dyn, cost, prev, 2.0, eta0=1e-3)
    assert result.not_pd > 0
    assert result.converged
    assert abs(result.kl - 2.0) <= 0.2
    # The returned controller is a valid one: its covariance is positive definite.
    assert np.all(np.linalg.eigvalsh(result.controller.covar) > 0)


def test_kl_constrained_update_bad_input():
    rng = np.random.default_rng(9)
    dyn = random_dynamics(rng, 5, 3, 2)
    cost = random_cost(rng, 5, 3, 2)
    prev = random_controller(rng, 5, 3, 2)
    with pytest.raises(ValueError, match="kl_bound"):
        kl_constrained_update(dyn, cost, prev, -1.0)
    with pytest.raises(ValueError, match="prev_controller"):
        kl_constrained_update(dyn, cost, random_controller(rng, 5, 4, 2), 1.0)
    with pytest.raises(ValueError, match="cost"):
        kl_constrained_update(dyn, random_cost(rng, 6, 3, 2), prev, 1.0)


def test_step_adaptation():
    step = StepAdaptation()
    # Actual improvement exactly half the predicted one: unchanged.
    assert step.update(1.0, prev=10.0, predicted=6.0, actual=8.0) == pytest.approx(1.0)
    # Actual as good as predicted: widened (clipped at factor 5).
    assert step.update(1.0, prev=10.0, predicted=6.0, actual=6.0) == pytest.approx(5.0)
    # Got worse: narrowed, 4 / (2 · 6).
    assert step.update(1.0, prev=10.0, predicted=6.0, actual=12.0) == pytest.approx(1 / 3)
    # Much worse: the minimum factor, then the minimum multiplier.
    assert step.update(1.0, prev=10.0, predicted=6.0, actual=30.0) == pytest.approx(0.1)
    assert step.update(0.05, prev=10.0, predicted=6.0, actual=30.0) == pytest.approx(0.01)
    with pytest.raises(ValueError, match="mult_min"):
        StepAdaptation(mult_min=0.0)


def test_init_controllers_hold_the_start():
    T, dt = 50, 0.05
    x0 = np.array([0.3, -0.2, 0.0, 0.0, 1.0])
    q_index, qdot_index = [0, 1], [2, 3]
    for ctrl in (init_pd(x0, q_index, qdot_index, T, kp=2.0, kd=0.5, init_var=0.3),
                 init_lqr(x0, q_index, qdot_index, T, dt, init_var=0.3)):
        np.testing.assert_allclose(ctrl.act(0, x0), 0.0, atol=1e-8)
        np.testing.assert_allclose(ctrl.covar, np.tile(0.3 * np.eye(2), (T, 1, 1)))
        # Displaced joint: the controller pushes it back.
        x = x0.copy()
        x[0] += 0.1
        assert ctrl.act(0, x)[0] < 0
    with pytest.raises(ValueError, match="q_index"):
        init_pd(x0, [0, 9], qdot_index, T)


def test_dataclasses_refuse_bad_input():
    T, dX, dU = 4, 3, 2
    good = dict(K=np.zeros((T, dU, dX)), k=np.zeros((T, dU)), covar=np.tile(np.eye(dU), (T, 1, 1)))
    LinearGaussianController(**good)
    with pytest.raises(ValueError, match="k: expected shape"):
        LinearGaussianController(**{**good, "k": np.zeros((T, dU + 1))})
    with pytest.raises(ValueError, match="K: contains NaN"):
        LinearGaussianController(**{**good, "K": np.full((T, dU, dX), np.nan)})
    asym = good["covar"].copy()
    asym[1, 0, 1] = 0.5
    with pytest.raises(ValueError, match="covar: not symmetric"):
        LinearGaussianController(**{**good, "covar": asym})
    with pytest.raises(ValueError, match="covar: not positive definite"):
        LinearGaussianController(**{**good, "covar": -good["covar"]})
    with pytest.raises(ValueError, match="x0_covar"):
        LinearGaussianDynamics(np.zeros((T - 1, dX, dX + dU)), np.zeros((T - 1, dX)),
                               np.tile(np.eye(dX), (T - 1, 1, 1)), np.zeros(dX), -np.eye(dX))
    with pytest.raises(ValueError, match="cv: expected shape"):
        QuadraticCost(np.zeros((T, 5, 5)), np.zeros((T, 4)))


def test_kl_constrained_update_raises_eta_search_error_when_no_eta_works():
    from gpskit.trajopt import EtaSearchError

    rng = np.random.default_rng(10)
    T, dX, dU = 6, 3, 2
    dyn = random_dynamics(rng, T, dX, dU)
    cost = random_cost(rng, T, dX, dU)
    Cm = cost.Cm.copy()
    Cm[-1, dX:, dX:] = -1e30 * np.eye(dU)   # concave beyond what eta_max can damp
    with pytest.raises(EtaSearchError, match="no eta"):
        kl_constrained_update(dyn, QuadraticCost(Cm, cost.cv, cost.cc), random_controller(rng, T, dX, dU), 1.0)


# ---------------------------------------------------------------------- control-limited step
def test_box_qp_matches_scipy_bounded_minimiser():
    from scipy.optimize import minimize

    from gpskit.trajopt.lqr import box_qp

    rng = np.random.default_rng(5)
    active = 0
    for _ in range(40):
        n = int(rng.integers(1, 7))
        H = random_spd(rng, n)
        g = 3.0 * rng.standard_normal(n)
        lo, hi = -np.abs(rng.standard_normal(n)), np.abs(rng.standard_normal(n))
        u, clamped = box_qp(H, g, lo, hi)
        ref = minimize(lambda v: 0.5 * v @ H @ v + g @ v, np.zeros(n), jac=lambda v: H @ v + g,
                       bounds=list(zip(lo, hi)), method="L-BFGS-B", options={"ftol": 1e-15, "gtol": 1e-12})
        np.testing.assert_allclose(u, ref.x, atol=1e-6)
        assert np.all(u >= lo - 1e-12) and np.all(u <= hi + 1e-12)
        np.testing.assert_array_equal(clamped, (u <= lo) | (u >= hi))
        active += clamped.any()
    assert active >= 10  # the problems exercise the constraints


def _sweep_inputs(rng, T=12, dX=4, dU=2):
    from gpskit.trajopt.lqr import homogeneous_cost, homogeneous_dynamics

    dyn, cost, ctrl = random_problem(rng, T, dX, dU)
    mu, _ = forward_pass(ctrl, dyn)
    return (homogeneous_dynamics(dyn.Fm, dyn.fv), homogeneous_cost(cost.Cm, cost.cv, cost.cc, dX),
            dU, mu[:, :dX], dyn, cost)


def test_control_limited_sweep_is_the_plain_sweep_when_no_limit_is_active():
    from gpskit.trajopt.lqr import backward_sweep

    F, C, dU, x_nom, _, _ = _sweep_inputs(np.random.default_rng(0))
    plain = backward_sweep(F, C, dU)
    wide = backward_sweep(F, C, dU, (np.full(dU, -1e9), np.full(dU, 1e9), x_nom))
    for a, b in zip(plain[:4], wide[:4]):
        np.testing.assert_array_equal(a, b)


def test_control_limited_sweep_keeps_the_nominal_action_in_the_box():
    from gpskit.trajopt.lqr import backward_sweep

    F, C, dU, x_nom, dyn, cost = _sweep_inputs(np.random.default_rng(1))
    K0, k0, _, _, _ = backward_sweep(F, C, dU)
    u0 = np.einsum("tux,tx->tu", K0, x_nom) + k0
    bound = 0.3 * np.abs(u0).max()
    lo, hi = np.full(dU, -bound), np.full(dU, bound)
    K, k, S, V, fail = backward_sweep(F, C, dU, (lo, hi, x_nom))
    assert fail == -1
    u = np.einsum("tux,tx->tu", K, x_nom) + k
    assert np.all(u >= lo - 1e-9) and np.all(u <= hi + 1e-9)
    clamped = (u <= lo + 1e-9) | (u >= hi - 1e-9)
    assert clamped.any(), "the limits should bind somewhere"
    # A clamped action has no feedback gain; the covariance is still Q_uu^-1 (positive definite).
    assert np.all(np.abs(K[clamped]) == 0)
    assert np.all(np.linalg.eigvalsh(S) > 0)
    # The plain sweep's nominal actions leave the box (so the test measures something).
    assert np.any(np.abs(u0) > bound)


def test_kl_constrained_update_with_action_limits():
    rng = np.random.default_rng(2)
    T, dX, dU = 15, 4, 2
    dyn, cost, prev = random_problem(rng, T, dX, dU)
    mu, _ = forward_pass(prev, dyn)
    # Limits that the previous controller's mean actions keep but the unconstrained step leaves.
    u_prev = np.einsum("tux,tx->tu", prev.K, mu[:, :dX]) + prev.k
    free = kl_constrained_update(dyn, cost, prev, 20.0)
    u_free = np.einsum("tux,tx->tu", free.controller.K, mu[:, :dX]) + free.controller.k
    bound = 1.05 * np.abs(u_prev).max()
    assert np.abs(u_free).max() > bound
    lo, hi = np.full(dU, -bound), np.full(dU, bound)
    res = kl_constrained_update(dyn, cost, prev, 20.0, action_limits=(lo, hi))
    assert res.converged and res.kl <= 22.0
    u = np.einsum("tux,tx->tu", res.controller.K, mu[:, :dX]) + res.controller.k
    assert np.all(u >= lo - 1e-9) and np.all(u <= hi + 1e-9)
    with pytest.raises(ValueError, match="action_limits"):
        kl_constrained_update(dyn, cost, prev, 2.0, action_limits=(hi, lo))


def test_a_clamped_step_with_a_numerically_singular_q_uu_fails_the_step_not_the_run():
    """tests/data/singular_clamped_step.npz: the Q-function of one step of a control-limited
    peg2d sweep whose value function had grown to 1e18 (eigenvalues of Q_uu −6.5, 54, 5e18).
    Its Q_uu passes the Cholesky test, but the box QP cannot solve with it. The sweep reports
    the step as not positive definite, as the eta search expects, instead of raising."""
    from gpskit.trajopt.lqr import backward_sweep

    d = np.load(DATA / "singular_clamped_step.npz")
    Q, z, dU = d["Q"], d["z"], int(d["dU"])
    with pytest.raises(np.linalg.LinAlgError):
        np.linalg.solve(Q[:dU, :dU], -Q[:dU, dU:] @ z)
    F = np.zeros((0, Q.shape[0] - dU, Q.shape[0]))
    out = backward_sweep(F, Q[None], dU, (d["lo"], d["hi"], z[None, :-1]))
    assert out[-1] == 0 and out[0] is None
