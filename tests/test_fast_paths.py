"""The optimised routines against their plain versions (tests/plain.py): same results to round-off."""

from __future__ import annotations

import numpy as np
import pytest

import plain
from helpers import explosive_dynamics, random_problem
from gpskit.costs import ActionCost, Cost, CostSum, DistanceCost, StateTargetCost, quadratic_expansion
from gpskit.costs.base import CostDerivatives
from gpskit.dynamics import GaussianMixture
from gpskit.dynamics import gmm as gmm_module
from gpskit.trajopt import kl_augmented_cost, lqr_backward
from gpskit.trajopt.lqr import backward_sweep, homogeneous_cost, homogeneous_dynamics, state_marginals


def assert_roundoff(a, b, rtol=1e-11):
    """a equals b up to rounding: |a - b| <= rtol * max|b| (entries near 0 are judged on b's scale)."""
    a, b = np.asarray(a), np.asarray(b)
    assert a.shape == b.shape
    scale = np.abs(b).max()
    assert np.abs(a - b).max() <= rtol * scale, f"differ by {np.abs(a - b).max():.3g} at scale {scale:.3g}"


def sweep_inputs(seed, T, dX, dU):
    rng = np.random.default_rng(seed)
    dyn, cost, ctrl = random_problem(rng, T, dX, dU)
    aug = kl_augmented_cost(cost, ctrl, 0.5)
    return homogeneous_dynamics(dyn.Fm, dyn.fv), homogeneous_cost(aug.Cm, aug.cv, aug.cc, dX), dyn, aug


@pytest.mark.parametrize("T, dX, dU", [(2, 1, 1), (12, 4, 2), (100, 26, 7)])
def test_backward_sweep_matches_plain(T, dX, dU):
    F, C, _, _ = sweep_inputs(T * dX, T, dX, dU)
    fast, ref = backward_sweep(F, C, dU), plain.backward_sweep(F, C, dU)
    assert fast[4] == ref[4] == -1
    for a, b in zip(fast[:4], ref[:4]):
        assert_roundoff(a, b)
    np.testing.assert_array_equal(fast[2], np.swapaxes(fast[2], 1, 2))   # covariances exactly symmetric


@pytest.mark.parametrize("shape, dX", [((100, 33, 33), 26), ((4, 4), 3), ((2, 3, 6, 6), 2)])
def test_homogeneous_cost_matches_plain(shape, dX):
    rng = np.random.default_rng(len(shape))
    Cm, cv, cc = rng.normal(size=shape), rng.normal(size=shape[:-1]), rng.normal(size=shape[:-2])
    np.testing.assert_array_equal(homogeneous_cost(Cm, cv, cc, dX), plain.homogeneous_cost(Cm, cv, cc, dX))


def test_backward_sweep_fails_where_plain_fails():
    rng = np.random.default_rng(5)
    T, dX, dU = 30, 3, 2
    dyn = explosive_dynamics(rng, T, dX, dU)
    _, cost, _ = random_problem(rng, T, dX, dU)
    Cm = cost.Cm.copy()
    Cm[:, dX:, dX:] *= -1.0                                       # concave in u: Q_uu indefinite
    C = homogeneous_cost(Cm, cost.cv, cost.cc, dX)
    F = homogeneous_dynamics(dyn.Fm, dyn.fv)
    fast, ref = backward_sweep(F, C, dU), plain.backward_sweep(F, C, dU)
    assert fast[4] == ref[4] == T - 1
    assert fast[:4] == (None,) * 4


def test_lqr_backward_gains_share_one_array():
    """K and k are views of one [T, dU, dX+1] array, the layout checkpoints store as one."""
    _, _, dyn, aug = sweep_inputs(3, 20, 5, 2)
    c = lqr_backward(dyn, aug)
    base = c.K.base
    assert base is not None and c.k.base is base and base.shape == (20, 2, 6)
    assert c.K.strides == base.strides and c.k.strides == base.strides[:2]
    assert base.flags["C_CONTIGUOUS"]


@pytest.mark.parametrize("T, dX, dU", [(2, 1, 1), (40, 6, 3), (100, 26, 7)])
def test_state_marginals_match_plain(T, dX, dU):
    rng = np.random.default_rng(T + dX)
    dyn, _, ctrl = random_problem(rng, T, dX, dU)
    args = (ctrl.K, ctrl.k, ctrl.covar, dyn.Fm, dyn.fv, dyn.covar, dyn.x0_mean, dyn.x0_covar)
    for a, b in zip(state_marginals(*args), plain.state_marginals(*args)):
        assert_roundoff(a, b)


def trajectory_points(seed, n_traj=12, T=60, dX=8, dU=3):
    """[x_t, u_t, x_{t+1}] points of noisy rollouts of a linear system: tight clusters that move
    with t, as a dynamics prior sees them."""
    rng = np.random.default_rng(seed)
    A = np.eye(dX) + 0.02 * rng.normal(size=(dX, dX))
    B = 0.2 * rng.normal(size=(dX, dU))
    X = np.empty((n_traj, T, dX))
    U = 1.0 + 0.05 * rng.normal(size=(n_traj, T, dU))
    X[:, 0] = 0.01 * rng.normal(size=(n_traj, dX))
    for t in range(T - 1):
        X[:, t + 1] = X[:, t] @ A.T + U[:, t] @ B.T + 0.01 * rng.normal(size=(n_traj, dX))
    return np.concatenate([X[:, :-1], U[:, :-1], X[:, 1:]], axis=2).reshape(-1, 2 * dX + dU)


def test_bounded_e_step_matches_every_pair_computed():
    pts = trajectory_points(0)
    gmm = GaussianMixture(seed=0).fit(pts, n_components=8, max_iter=20)
    Xa = gmm._augmented(pts)
    fast, dense = gmm._log_joint_bounded(Xa), gmm._log_joint(Xa, None)
    ref = plain.log_joint(gmm.weights_, gmm.means_, gmm.covars_, pts)
    assert_roundoff(dense, ref, 1e-9)
    skipped = ~np.isfinite(fast)
    assert skipped.mean() > 0.3                               # the bound did skip pairs
    # Skipped pairs have responsibility exactly 0; the others are the dense values.
    assert np.all(np.exp(dense - dense.max(axis=1, keepdims=True))[skipped] == 0.0)
    assert_roundoff(fast[~skipped], dense[~skipped], 1e-13)
    r_fast, lp_fast = gmm._e_step(Xa, None)
    top = dense.max(axis=1, keepdims=True)
    r_dense = np.exp(dense - top) / np.exp(dense - top).sum(axis=1, keepdims=True)
    np.testing.assert_array_equal(r_fast == 0, r_dense == 0)
    np.testing.assert_allclose(r_fast, r_dense, rtol=0, atol=1e-12)
    assert_roundoff(lp_fast, np.log(np.exp(dense - top).sum(axis=1)) + top[:, 0], 1e-13)


def test_fit_with_the_bound_matches_dense_fit(monkeypatch):
    pts = trajectory_points(1)
    start = GaussianMixture(seed=0).fit(pts, n_components=8, max_iter=3)
    fast_one, fast = (GaussianMixture.from_state_dict(start.state_dict()) for _ in range(2))
    fast_one.fit(pts, n_components=8, max_iter=1)
    fast.fit(pts, n_components=8, max_iter=30)
    monkeypatch.setattr(GaussianMixture, "_log_joint_bounded", lambda self, Xa, cut=None: self._log_joint(Xa, None))
    dense_one, dense = (GaussianMixture.from_state_dict(start.state_dict()) for _ in range(2))
    dense_one.fit(pts, n_components=8, max_iter=1)
    dense.fit(pts, n_components=8, max_iter=30)
    # One EM iteration from the same parameters: the same to round-off.
    for name in ("weights_", "means_", "covars_"):
        assert_roundoff(getattr(fast_one, name), getattr(dense_one, name), 1e-12)
    # A whole fit: the same iterations; EM carries the round-off on, amplified by the
    # conditioning of the nearly flat covariances (reg_covar 1e-6), so to a wider tolerance.
    assert fast.n_iter_ == dense.n_iter_ and fast.converged_ == dense.converged_
    for name in ("weights_", "means_", "covars_"):
        assert_roundoff(getattr(fast, name), getattr(dense, name), 1e-7)
    assert abs(fast.lower_bound_ - dense.lower_bound_) <= 1e-9 * abs(dense.lower_bound_)


def test_bounded_e_step_with_a_component_of_zero_weight():
    pts = trajectory_points(2, n_traj=4, T=20)
    gmm = GaussianMixture(seed=0).fit(pts, n_components=3, max_iter=10)
    w = gmm.weights_.copy()
    w[1], w[0] = 0.0, w[0] + w[1]
    g = GaussianMixture.from_params(w, gmm.means_, gmm.covars_)
    Xa = g._augmented(pts)
    fast, dense = g._log_joint_bounded(Xa), g._log_joint(Xa, None)
    assert np.all(fast[:, 1] == -np.inf) and np.all(dense[:, 1] == -np.inf)
    assert g.responsibilities(pts)[:, 1].max() == 0.0
    ok = np.isfinite(fast)
    assert_roundoff(fast[ok], dense[ok], 1e-13)
    assert gmm_module._UNDERFLOW > -np.log(np.nextafter(0.0, 1.0))   # below it exp() is exactly 0


def test_em_cut_keeps_every_responsibility_that_counts_to_the_bit():
    """EM's E-steps leave out pairs more than _EM_CUT below the best: the log-likelihoods and
    every responsibility the M-step uses are those of the E-step without the cut, bit for bit."""
    pts = trajectory_points(0)
    gmm = GaussianMixture(seed=0).fit(pts, n_components=8, max_iter=20)
    Xa = gmm._augmented(pts)
    r_cut, lp_cut = gmm._e_step(Xa, None, gmm_module._EM_CUT)
    r_all, lp_all = gmm._e_step(Xa, None)
    np.testing.assert_array_equal(lp_cut, lp_all)
    used = r_all > gmm_module._SKIP
    np.testing.assert_array_equal(r_cut[used], r_all[used])
    assert np.all(r_cut[~used] <= gmm_module._SKIP)
    dropped = (r_cut == 0) & (r_all > 0)
    assert dropped.sum() > 0.05 * r_all.size                    # the cut left out pairs
    assert r_all[dropped].max() < np.exp(-gmm_module._EM_CUT)


def test_fit_with_the_em_cut_matches_the_fit_without(monkeypatch):
    pts = trajectory_points(1)
    start = GaussianMixture(seed=0).fit(pts, n_components=8, max_iter=3)
    cut = GaussianMixture.from_state_dict(start.state_dict()).fit(pts, n_components=8, max_iter=30)
    monkeypatch.setattr(gmm_module, "_EM_CUT", gmm_module._UNDERFLOW)
    full = GaussianMixture.from_state_dict(start.state_dict()).fit(pts, n_components=8, max_iter=30)
    assert cut.n_iter_ == full.n_iter_ and cut.lower_bound_ == full.lower_bound_
    for name in ("weights_", "means_", "covars_"):
        np.testing.assert_array_equal(getattr(cut, name), getattr(full, name))


def test_em_cut_leaves_the_dense_m_step_as_it_was(monkeypatch):
    """Where the M-step weighs every pair (most responsibilities above _SKIP), a dying
    component's moments are made of responsibilities the cut would zero: that iteration's
    E-step is taken without the cut, and the fit is the uncut one to the bit."""
    rng = np.random.default_rng(0)
    D = 3
    pts = rng.normal(size=(96, D))
    means = np.array([[0.0, 0, 0], [0.3, 0, 0], [11.5, 0, 0]])
    covars = np.stack([np.eye(D) * 1.5, np.eye(D), np.eye(D)])
    weights = np.array([0.5, 0.5 - 1e-9, 1e-9])
    start = GaussianMixture.from_params(weights, means, covars)
    Xa = start._augmented(pts)
    cut, _ = start._e_step(Xa, None, gmm_module._EM_CUT)
    uncut, _ = start._e_step(Xa, None)
    assert gmm_module._dense_m_step(cut) and gmm_module._dense_m_step(uncut)
    assert (cut[:, 2] > 0).sum() < (uncut[:, 2] > 0).sum()        # the cut drops the dying one's pairs
    fits = []
    for em_cut in (gmm_module._EM_CUT, gmm_module._UNDERFLOW):
        monkeypatch.setattr(gmm_module, "_EM_CUT", em_cut)
        g = GaussianMixture.from_params(weights, means, covars)
        fits.append(g.fit(pts, n_components=3, max_iter=1))
    a, b = fits
    assert a.lower_bound_ == b.lower_bound_
    for name in ("weights_", "means_", "covars_"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))


@pytest.mark.parametrize("seed", [1, 39])
def test_em_cut_leaves_a_warm_refit_after_a_cluster_leaves_as_it_was(monkeypatch, seed):
    """The prior's case: a mixture of 8 refitted, warm, after the points of one of its clusters
    left the buffer; its component there dies on the dense M-step. The same fit with the cut
    as without, bit for bit."""
    rng = np.random.default_rng(seed)
    D = 6
    far = np.zeros(D)
    far[0] = 5.0 + rng.uniform(0, 4)
    near = [0.2 * j + rng.normal(size=(60, D)) for j in range(7)]
    before = np.concatenate(near + [far + 0.5 * rng.normal(size=(60, D))])
    after = np.concatenate(near)
    fits = []
    for em_cut in (gmm_module._EM_CUT, gmm_module._UNDERFLOW):
        monkeypatch.setattr(gmm_module, "_EM_CUT", em_cut)
        g = GaussianMixture(seed=0).fit(before, n_components=8, max_iter=30)
        fits.append(g.fit(after, n_components=8, max_iter=30))
    a, b = fits
    assert a.n_iter_ == b.n_iter_ and a.lower_bound_ == b.lower_bound_
    for name in ("weights_", "means_", "covars_"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))


@pytest.mark.parametrize("n", [1, 5, 8, 13])
def test_bounded_e_step_on_fewer_points_than_a_tile(n):
    """Points past the last whole tile (all of them when n < 8) are computed densely."""
    pts = trajectory_points(3, n_traj=6, T=30)
    gmm = GaussianMixture(seed=0).fit(pts, n_components=4, max_iter=10)
    Xa = gmm._augmented(pts[:n])
    fast, dense = gmm._log_joint_bounded(Xa), gmm._log_joint(Xa, None)
    ok = np.isfinite(fast)
    assert ok[n - n % gmm_module._ROW_TILE:].all()
    assert np.all(np.exp(dense - dense.max(axis=1, keepdims=True))[~ok] == 0.0)
    assert_roundoff(fast[ok], dense[ok], 1e-13)


def _eigen_test_passes(mats, semi):
    """check_pd's decision by the eigenvalues alone (its documented bound)."""
    eig = np.linalg.eigvalsh(mats)
    lo, scale = eig[:, 0], np.maximum(np.abs(eig).max(axis=1), 1e-300)
    return bool(np.all(lo >= -(1e-10 * scale + 1e-14) if semi else lo > 1e-14 * scale))


@pytest.mark.parametrize("semi", [True, False])
def test_check_pd_cholesky_shortcut_never_accepts_what_the_eigenvalues_refuse(semi):
    """Matrices with their smallest eigenvalue on both sides of check_pd's bound: the shortcut
    accepts only where the eigenvalue test does, and check_pd's verdict is the eigenvalues'."""
    from gpskit._checks import _passes_by_cholesky, check_pd

    rng = np.random.default_rng(11)
    accepted = refused = 0
    for rel in [-1e-6, -1e-9, -3e-10, -1e-10, -5e-11, -1e-13, 0.0, 5e-15, 1e-14, 3e-14, 1e-12, 1e-3, 1.0]:
        for n in (1, 3, 26):
            q, _ = np.linalg.qr(rng.normal(size=(n, n)))
            eig = rng.uniform(0.5, 2.0, size=n) * 10.0 ** rng.uniform(-3, 3)
            eig[0] = rel * eig.max()
            m = (q * eig) @ q.T
            m = 0.5 * (m + m.T)[None]
            fast, exact = _passes_by_cholesky(m, semi), _eigen_test_passes(m, semi)
            assert not fast or exact, (rel, n)
            try:
                check_pd("m", m, semi=semi)
                verdict = True
            except ValueError:
                verdict = False
            assert verdict == exact, (rel, n)
            accepted += fast
            refused += not exact
    assert accepted >= 10 and refused >= 3          # both sides of the bound were exercised


# --------------------------------------------------------------------------- costs


class _Given(Cost):
    """A cost whose derivatives are given arrays, handed back as they are on every call (as a
    user's cost that caches them may): not fresh, so a sum must not add into them."""

    def __init__(self, d: CostDerivatives):
        self.d = d

    def derivatives(self, X, U):
        return self.d


def _random_derivatives(rng, N, T, dX, dU):
    shapes = {"l": (), "lx": (dX,), "lu": (dU,), "lxx": (dX, dX), "luu": (dU, dU), "lux": (dU, dX)}
    return CostDerivatives(**{k: rng.normal(size=(N, T) + s) for k, s in shapes.items()})


def test_quadratic_expansion_matches_plain_bit_for_bit():
    """Diagonal blocks symmetrised in place, the mixed ones as they stand: the whole-H
    symmetrisation's numbers exactly, with asymmetric lxx and luu."""
    rng = np.random.default_rng(0)
    N, T, dX, dU = 4, 6, 5, 3
    d = _random_derivatives(rng, N, T, dX, dU)
    X, U = rng.normal(size=(N, T, dX)), rng.normal(size=(N, T, dU))
    fast = quadratic_expansion(_Given(d), X, U)
    for got, want in zip((fast.Cm, fast.cv, fast.cc), plain.quadratic_expansion(d, X, U)):
        np.testing.assert_array_equal(got, want)
    np.testing.assert_array_equal(fast.Cm, np.swapaxes(fast.Cm, 1, 2))


def _terms():
    T = 7
    ramp = np.linspace(0.0, 2.0, T)
    return [ActionCost(np.array([1e-3, 2e-3])), StateTargetCost([[0, 1], [2, 3]], [[0.1, 0.2], [0.3, -0.1]], ramp=ramp),
            DistanceCost([0, 1], [2, 3], weight=0.7, smooth=0.01, ramp=ramp), ActionCost(0.5, ramp=ramp)]


@pytest.mark.parametrize("weights", [None, [1.0, 2.0, 0.5, 1.0], [3.0, 1.0, 1.0, 1.0]])
@pytest.mark.parametrize("gauss_newton", [False, True])
def test_cost_sum_in_place_matches_the_plain_sum_bit_for_bit(weights, gauss_newton):
    rng = np.random.default_rng(1)
    X, U = rng.normal(size=(3, 7, 4)), rng.normal(size=(3, 7, 2))
    terms = _terms()
    total = CostSum(terms, weights)
    got = total.gauss_newton_derivatives(X, U) if gauss_newton else total.derivatives(X, U)
    w = np.ones(len(terms)) if weights is None else np.asarray(weights)
    want = None
    for wi, c in zip(w, terms):
        v = c.gauss_newton_derivatives(X, U) if gauss_newton else c.derivatives(X, U)
        v = v if wi == 1.0 else v.scale(wi)
        want = v if want is None else want + v
    for name in ("l", "lx", "lu", "lxx", "luu", "lux"):
        np.testing.assert_array_equal(getattr(got, name), getattr(want, name))


def test_cost_sum_leaves_a_terms_own_arrays_alone():
    """A term whose derivatives are not fresh (a cached set): the sum adds into arrays of its
    own, so the term's arrays are unchanged and each call gives the same numbers."""
    rng = np.random.default_rng(2)
    X, U = rng.normal(size=(3, 7, 4)), rng.normal(size=(3, 7, 2))
    cached = _random_derivatives(rng, 3, 7, 4, 2)
    before = {k: getattr(cached, k).copy() for k in ("l", "lx", "lu", "lxx", "luu", "lux")}
    total = CostSum([_Given(cached)] + _terms())
    first, second = total.derivatives(X, U), total.derivatives(X, U)
    for name, arr in before.items():
        np.testing.assert_array_equal(getattr(cached, name), arr)
        np.testing.assert_array_equal(getattr(first, name), getattr(second, name))
        assert not np.shares_memory(getattr(first, name), arr)


def test_a_ramp_weights_the_unramped_derivatives_bit_for_bit():
    rng = np.random.default_rng(3)
    X, U = rng.normal(size=(3, 7, 4)), rng.normal(size=(3, 7, 2))
    ramp = np.linspace(0.0, 2.0, 7)
    plain_cost = StateTargetCost([[0, 1]], [[0.1, 0.2]])
    ramped = StateTargetCost([[0, 1]], [[0.1, 0.2]], ramp=ramp)
    got, want = ramped.derivatives(X, U), plain_cost.derivatives(X, U).scale(ramp)
    for name in ("l", "lx", "lu", "lxx", "luu", "lux"):
        np.testing.assert_array_equal(getattr(got, name), getattr(want, name))
    np.testing.assert_array_equal(ramped.evaluate(X, U), plain_cost.evaluate(X, U) * ramp)


def test_a_subclass_that_caches_is_not_written_into():
    """Freshness is each class's own word: a user's subclass of a fresh cost that hands back the
    same derivatives every call keeps them."""

    class Cached(ActionCost):
        def derivatives(self, X, U):
            if not hasattr(self, "_d"):
                self._d = super().derivatives(X, U)
            return self._d

    rng = np.random.default_rng(4)
    X, U = rng.normal(size=(3, 7, 4)), rng.normal(size=(3, 7, 2))
    term = Cached(np.array([1e-3, 2e-3]))
    total = CostSum([term, StateTargetCost([[0, 1]], [[0.1, 0.2]])])
    first = total.derivatives(X, U)
    kept = {k: getattr(term._d, k).copy() for k in ("l", "lx", "lu", "lxx", "luu", "lux")}
    second = total.derivatives(X, U)
    for name, arr in kept.items():
        np.testing.assert_array_equal(getattr(term._d, name), arr)
        np.testing.assert_array_equal(getattr(first, name), getattr(second, name))


def test_quadratic_expansion_takes_broadcast_blocks():
    """A cost may hand back a block shared by every step, or a scalar 0, as the plain assembly
    accepted."""
    rng = np.random.default_rng(5)
    N, T, dX, dU = 2, 4, 3, 2
    d = _random_derivatives(rng, N, T, dX, dU)
    d = CostDerivatives(d.l, d.lx, d.lu, rng.normal(size=(dX, dX)), np.float64(0.0), d.lux)
    X, U = rng.normal(size=(N, T, dX)), rng.normal(size=(N, T, dU))
    fast = quadratic_expansion(_Given(d), X, U)
    for got, want in zip((fast.Cm, fast.cv, fast.cc), plain.quadratic_expansion(d, X, U)):
        np.testing.assert_array_equal(got, want)
