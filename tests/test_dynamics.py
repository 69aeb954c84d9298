"""Tests of fit_dynamics and the GMM prior (gpskit.dynamics)."""

from __future__ import annotations

import numpy as np
import pytest

from gpskit import LinearGaussianDynamics
from gpskit.dynamics import DynamicsPrior, GMMPrior, fit_dynamics, transition_points


class LinearSystem:
    """A random time-varying linear-Gaussian system driven by a noisy linear controller."""

    def __init__(self, seed, dX=3, dU=2, T=6, noise=0.1, action_noise=0.5, x0_scale=0.5, decay=1.0):
        rng = np.random.default_rng(seed)
        self.dX, self.dU, self.T = dX, dU, T
        A = decay * np.eye(dX) + 0.2 * rng.normal(size=(T - 1, dX, dX)) / np.sqrt(dX)
        self.Fm = np.concatenate([A,
                                  0.5 * rng.normal(size=(T - 1, dX, dU))], axis=2)
        self.fv = 0.1 * rng.normal(size=(T - 1, dX))
        Lw = noise * (np.eye(dX) + 0.3 * np.tril(rng.normal(size=(T - 1, dX, dX)), -1))
        self.covar = Lw @ np.swapaxes(Lw, 1, 2)
        self._Lw = Lw
        self.K = -0.3 * rng.normal(size=(T, dU, dX))
        self.k = 0.2 * rng.normal(size=(T, dU))
        self.action_noise, self.x0_scale = action_noise, x0_scale
        self.x0_mean = rng.normal(size=dX)

    def rollout(self, n, seed):
        rng = np.random.default_rng(seed)
        X = np.empty((n, self.T, self.dX))
        U = np.empty((n, self.T, self.dU))
        X[:, 0] = self.x0_mean + self.x0_scale * rng.normal(size=(n, self.dX))
        for t in range(self.T):
            U[:, t] = X[:, t] @ self.K[t].T + self.k[t] + self.action_noise * rng.normal(size=(n, self.dU))
            if t < self.T - 1:
                xu = np.concatenate([X[:, t], U[:, t]], axis=1)
                X[:, t + 1] = xu @ self.Fm[t].T + self.fv[t] + rng.normal(size=(n, self.dX)) @ self._Lw[t].T
        return X, U


def one_step_error(dyn, X, U):
    XU = np.concatenate([X[:, :-1], U[:, :-1]], axis=2)
    pred = np.einsum("tij,ntj->nti", dyn.Fm, XU) + dyn.fv
    return float(np.mean(np.sum((X[:, 1:] - pred) ** 2, axis=-1)))


class FixedPrior:
    def __init__(self, mu0, Phi, m, n0):
        self.out = (mu0, Phi, m, n0)

    def niw(self, XUX):
        return self.out


# --------------------------------------------------------------------------- fit_dynamics


def test_recovers_time_varying_linear_gaussian_system():
    sys_ = LinearSystem(seed=0)
    X, U = sys_.rollout(40000, seed=1)
    dyn = fit_dynamics(X, U)
    assert isinstance(dyn, LinearGaussianDynamics)
    assert dyn.Fm.shape == (5, 3, 5) and dyn.covar.shape == (5, 3, 3)
    np.testing.assert_allclose(dyn.Fm, sys_.Fm, atol=6e-3)
    np.testing.assert_allclose(dyn.fv, sys_.fv, atol=6e-3)
    np.testing.assert_allclose(dyn.covar, sys_.covar, atol=5e-4)     # entries ~1e-2
    np.testing.assert_allclose(dyn.x0_mean, sys_.x0_mean, atol=2e-2)
    np.testing.assert_allclose(dyn.x0_covar, sys_.x0_scale ** 2 * np.eye(3), atol=2e-2)
    LinearGaussianDynamics(**dyn.to_arrays())                          # passes full validation


def test_exact_on_noise_free_data():
    sys_ = LinearSystem(seed=3, noise=0.0)
    X, U = sys_.rollout(12, seed=4)                                    # N > dX + dU
    dyn = fit_dynamics(X, U, regularization=0.0)
    np.testing.assert_allclose(dyn.Fm, sys_.Fm, atol=1e-8)
    np.testing.assert_allclose(dyn.fv, sys_.fv, atol=1e-8)
    np.testing.assert_allclose(dyn.covar, 0.0, atol=1e-10)


def test_niw_convention_matches_reference_loop():
    rng = np.random.default_rng(0)
    sys_ = LinearSystem(seed=5)
    X, U = sys_.rollout(4, seed=6)
    Tm1, D, dXU = sys_.T - 1, 2 * sys_.dX + sys_.dU, sys_.dX + sys_.dU
    mu0 = rng.normal(size=(Tm1, D))
    A = rng.normal(size=(Tm1, D, D))
    Phi = A @ np.swapaxes(A, 1, 2)
    m, n0 = rng.uniform(0.5, 3, size=Tm1), rng.uniform(0.5, 3, size=Tm1)
    reg = 1e-3
    dyn = fit_dynamics(X, U, prior=FixedPrior(mu0, Phi, m, n0), regularization=reg)
    Z = transition_points(X, U)
    N = X.shape[0]
    for t in range(Tm1):
        mu_emp = Z[t].mean(axis=0)
        emp = np.cov(Z[t].T, bias=True)
        d = mu_emp - mu0[t]
        mu = (m[t] * mu0[t] + N * mu_emp) / (m[t] + N)
        sig = (Phi[t] + N * emp + N * m[t] / (N + m[t]) * np.outer(d, d)) / (N + n0[t])
        sig[:dXU, :dXU] += reg * np.eye(dXU)
        Fm = np.linalg.solve(sig[:dXU, :dXU], sig[:dXU, dXU:]).T
        np.testing.assert_allclose(dyn.Fm[t], Fm, atol=1e-10)
        np.testing.assert_allclose(dyn.fv[t], mu[dXU:] - Fm @ mu[:dXU], atol=1e-10)
        np.testing.assert_allclose(dyn.covar[t], sig[dXU:, dXU:] - Fm @ sig[:dXU, dXU:], atol=1e-10)


def test_empty_prior_equals_no_prior():
    sys_ = LinearSystem(seed=7)
    X, U = sys_.rollout(5, seed=8)
    Tm1, D = sys_.T - 1, 2 * sys_.dX + sys_.dU
    zero = FixedPrior(np.ones((Tm1, D)), np.zeros((Tm1, D, D)), np.zeros(Tm1), np.zeros(Tm1))
    a, b = fit_dynamics(X, U), fit_dynamics(X, U, prior=zero)
    for name in ("Fm", "fv", "covar"):
        np.testing.assert_allclose(getattr(a, name), getattr(b, name), atol=1e-12)


def test_single_sample_without_prior_is_the_ridge_solution():
    X, U = LinearSystem(seed=9).rollout(1, seed=10)
    dyn = fit_dynamics(X, U)
    np.testing.assert_allclose(dyn.Fm, 0.0, atol=1e-12)
    np.testing.assert_allclose(dyn.fv, X[0, 1:], atol=1e-12)
    np.testing.assert_allclose(dyn.covar, 0.0, atol=1e-12)


# --------------------------------------------------------------------------- with the GMM prior


class Arm:
    """Three damped pendulum-like joints (x = [q, v], u = torques) tracking a ramp: nonlinear and
    time-invariant, so the local linear model changes along the trajectory."""

    def __init__(self, seed, T=40, dt=0.1):
        rng = np.random.default_rng(seed)
        self.T, self.dt = T, dt
        self.B = np.eye(3) + 0.3 * rng.normal(size=(3, 3))
        self.target = np.linspace(0, 1, T)[:, None] * rng.uniform(1.0, 2.5, size=3)

    def rollout(self, n, seed, action_noise=0.5):
        rng = np.random.default_rng(seed)
        X = np.empty((n, self.T, 6))
        U = np.empty((n, self.T, 3))
        X[:, 0] = 0.1 * rng.normal(size=(n, 6))
        for t in range(self.T):
            q, v = X[:, t, :3], X[:, t, 3:]
            U[:, t] = (4.0 * (self.target[t] - q) - v + 2.0 * np.sin(self.target[t])
                       + action_noise * rng.normal(size=(n, 3)))
            if t < self.T - 1:
                v2 = v + self.dt * (-2.0 * np.sin(q) - 0.5 * v + U[:, t] @ self.B.T)
                X[:, t + 1] = np.concatenate([q + self.dt * v2, v2], 1) + 0.005 * rng.normal(size=(n, 6))
        return X, U


def test_gmm_prior_lowers_held_out_error_when_few_samples():
    arm = Arm(seed=0)
    Xp, Up = arm.rollout(20, seed=1)                                    # a previous batch
    prior = GMMPrior().update(Xp, Up)
    X, U = arm.rollout(4, seed=2)                                       # N=4 < dX + dU = 9
    Xt, Ut = arm.rollout(200, seed=3)                                   # held out
    err_ridge = one_step_error(fit_dynamics(X, U), Xt, Ut)
    err_prior = one_step_error(fit_dynamics(X, U, prior=prior), Xt, Ut)
    err_batch = one_step_error(fit_dynamics(Xp, Up), Xt, Ut)           # 20 samples, no prior
    assert err_prior < 0.1 * err_ridge, (err_prior, err_ridge)         # measured: ~0.002x
    assert err_prior < 2.0 * err_batch, (err_prior, err_batch)
    # N=1 works with the prior, passes validation and still beats the ridge fit.
    dyn1 = fit_dynamics(X[:1], U[:1], prior=prior)
    LinearGaussianDynamics(**dyn1.to_arrays())
    assert one_step_error(dyn1, Xt, Ut) < 0.1 * one_step_error(fit_dynamics(X[:1], U[:1]), Xt, Ut)


def test_gmm_prior_is_a_dynamics_prior_and_its_niw_convention():
    sys_ = LinearSystem(seed=15, T=12)
    X, U = sys_.rollout(10, seed=16)
    prior = GMMPrior(strength=2.5, min_points_per_cluster=30).update(X, U)
    assert isinstance(prior, DynamicsPrior)
    assert prior.gmm.n_components == 110 // 30
    Z = transition_points(*sys_.rollout(3, seed=17))
    mu0, Phi, m, n0 = prior.niw(Z)
    np.testing.assert_array_equal(m, np.full(11, 2.5))
    np.testing.assert_array_equal(n0, m)
    w = prior.gmm.responsibilities(Z[4]).mean(axis=0)
    mu_ref, sigma_ref = prior.gmm.moments(w)
    np.testing.assert_allclose(mu0[4], mu_ref, atol=1e-12)
    np.testing.assert_allclose(Phi[4], 2.5 * sigma_ref, atol=1e-12)


def test_gmm_prior_buffer_and_cluster_count():
    sys_ = LinearSystem(seed=18, T=11)
    prior = GMMPrior(max_trajectories=6, min_points_per_cluster=25, max_clusters=3)
    batches = [sys_.rollout(4, seed=s) for s in (1, 2, 3)]
    prior.update(*batches[0])
    assert prior.n_trajectories == 4 and prior.gmm.n_components == 1     # 40 // 25
    prior.update(*batches[1])
    assert prior.n_trajectories == 6 and prior.gmm.n_components == 2     # 60 // 25
    prior.update(*batches[2])
    newest = np.concatenate([transition_points(*b) for b in batches], axis=1)[:, -6:]
    np.testing.assert_array_equal(prior._buffer, newest.transpose(1, 0, 2))
    # Same data again, K unchanged: the warm start begins at the optimum.
    prior.update(*batches[2])
    prior.update(*batches[2])
    assert prior.gmm.n_iter_ <= 2


def test_state_dict_round_trip_gives_identical_niw(tmp_path):
    sys_ = LinearSystem(seed=19, T=15)
    prior = GMMPrior(min_points_per_cluster=20, strength=0.7, seed=3)
    prior.update(*sys_.rollout(5, seed=1))
    prior.update(*sys_.rollout(5, seed=2))
    np.savez(tmp_path / "prior.npz", **prior.state_dict())
    with np.load(tmp_path / "prior.npz") as f:
        back = GMMPrior().load_state_dict(f)
    assert back.strength == 0.7 and back.seed == 3 and back.min_points_per_cluster == 20
    Z = transition_points(*sys_.rollout(3, seed=3))
    for a, b in zip(prior.niw(Z), back.niw(Z)):
        np.testing.assert_array_equal(a, b)
    nxt = sys_.rollout(5, seed=4)                                       # the resumed run goes on
    prior.update(*nxt)
    back.update(*nxt)
    for a, b in zip(prior.niw(Z), back.niw(Z)):
        np.testing.assert_array_equal(a, b)
    fresh = GMMPrior().load_state_dict(GMMPrior().state_dict())
    with pytest.raises(RuntimeError, match="update"):
        fresh.niw(Z)


# --------------------------------------------------------------------------- errors


def test_fit_dynamics_rejects_bad_input():
    X, U = LinearSystem(seed=20).rollout(3, seed=0)
    with pytest.raises(ValueError, match="U"):
        fit_dynamics(X, U[:2])                                          # N differs
    with pytest.raises(ValueError, match="U"):
        fit_dynamics(X, U[:, :-1])                                      # T differs
    with pytest.raises(ValueError, match="T >= 2"):
        fit_dynamics(X[:, :1], U[:, :1])
    with pytest.raises(ValueError, match="X"):
        fit_dynamics(X[0], U)
    bad = X.copy()
    bad[1, 2, 0] = np.nan
    with pytest.raises(ValueError, match="X: contains NaN"):
        fit_dynamics(bad, U)
    bad = U.copy()
    bad[0, 0, 1] = np.inf
    with pytest.raises(ValueError, match="U: contains NaN or inf"):
        fit_dynamics(X, bad)
    with pytest.raises(ValueError, match="regularization"):
        fit_dynamics(X, U, regularization=-1.0)
    wrong = FixedPrior(np.zeros((5, 3)), np.zeros((5, 8, 8)), np.ones(5), np.ones(5))
    with pytest.raises(ValueError, match="prior.niw: mu0"):
        fit_dynamics(X, U, prior=wrong)
    negative = FixedPrior(np.zeros((5, 8)), np.zeros((5, 8, 8)), -np.ones(5), np.ones(5))
    with pytest.raises(ValueError, match="prior.niw: m"):
        fit_dynamics(X, U, prior=negative)


@pytest.mark.parametrize("field, value", [
    ("max_clusters", 0), ("max_clusters", 2.5), ("min_points_per_cluster", 0),
    ("max_trajectories", -1), ("strength", 0.0), ("strength", float("nan")), ("em_iterations", 0),
    ("em_tol", -1e-3), ("reg_covar", 0.0), ("seed", -1), ("max_clusters", True),
])
def test_gmm_prior_rejects_bad_parameters(field, value):
    with pytest.raises(ValueError, match=field):
        GMMPrior(**{field: value})


def test_gmm_prior_rejects_bad_use():
    sys_ = LinearSystem(seed=21)
    X, U = sys_.rollout(3, seed=0)
    prior = GMMPrior()
    with pytest.raises(RuntimeError, match=r"update\(X, U\) first"):
        prior.niw(transition_points(X, U))
    prior.update(X, U)
    with pytest.raises(ValueError, match="XUX"):
        prior.niw(transition_points(X, U)[:, :, :-1])
    with pytest.raises(ValueError, match="T=6"):
        prior.update(X[:, :-1], U[:, :-1])
    with pytest.raises(ValueError, match="dU=2"):
        prior.update(X, np.concatenate([U, U], axis=2))
    bad = X.copy()
    bad[0, 0, 0] = np.nan
    with pytest.raises(ValueError, match="X: contains NaN"):
        prior.update(bad, U)


def test_benchmark_script_smoke():
    import importlib.util
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "benchmarks" / "bench_dynamics.py"
    spec = importlib.util.spec_from_file_location("bench_dynamics", path)
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    results = bench.run(repeats=1, T=10, dX=3, dU=2, Ns=(2,))
    assert "fit_dynamics N=2, prior" in results
    assert all(np.isfinite(v).all() for v in results.values())


def test_fit_dynamics_names_overflow_of_finite_but_huge_samples():
    """Finite data of 1e300 used to give a NaN covariance with only RuntimeWarnings, and the eta
    search then failed with a misleading message; the fit names the cause."""
    import warnings

    from gpskit.dynamics import fit_dynamics

    rng = np.random.default_rng(0)
    X = rng.standard_normal((4, 6, 3))
    U = rng.standard_normal((4, 6, 2))
    X[1, 2, 0] = 1e300
    with warnings.catch_warnings():
        warnings.simplefilter("error")          # no RuntimeWarning on the way either
        with pytest.raises(ValueError, match="second moments of the transitions at step 1 overflow"):
            fit_dynamics(X, U)
