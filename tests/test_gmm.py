"""Tests of the weighted-EM Gaussian mixture (gpskit.dynamics.GaussianMixture)."""

from __future__ import annotations

import numpy as np
import pytest

from gpskit.dynamics import GaussianMixture
from gpskit.dynamics import gmm as gmm_module


def sample_mixture(rng, n, weights, means, covars):
    labels = rng.choice(len(weights), size=n, p=weights)
    L = np.linalg.cholesky(covars)
    return means[labels] + np.einsum("nij,nj->ni", L[labels], rng.normal(size=(n, means.shape[1])))


@pytest.fixture
def mixture_data():
    rng = np.random.default_rng(1)
    D, K = 4, 3
    means = np.array([[0.0, 0.0, 0.0, 0.0], [6.0, -2.0, 1.0, 0.0], [-3.0, 5.0, 0.0, 4.0]])
    A = rng.normal(size=(K, D, D))
    covars = A @ np.swapaxes(A, 1, 2) / D + 0.3 * np.eye(D)
    weights = np.array([0.5, 0.3, 0.2])
    return sample_mixture(rng, 1500, weights, means, covars), weights, means, covars


def sort_by_first_mean(w, mu, cov):
    order = np.argsort(mu[:, 0])
    return w[order], mu[order], cov[order]


def test_agrees_with_sklearn(mixture_data):
    skm = pytest.importorskip("sklearn.mixture")
    X, _, true_means, _ = mixture_data
    ours = GaussianMixture(reg_covar=1e-6, seed=0).fit(X, n_components=3, max_iter=500, tol=1e-9)
    sk = skm.GaussianMixture(3, covariance_type="full", reg_covar=1e-6, tol=1e-9, max_iter=500,
                             random_state=0).fit(X)
    assert ours.converged_
    # Same optimum: per-point average log-likelihood within 1e-2 (in practice ~1e-10).
    assert abs(ours.log_likelihood(X).mean() - sk.score(X)) < 1e-2
    w1, m1, c1 = sort_by_first_mean(ours.weights_, ours.means_, ours.covars_)
    w2, m2, c2 = sort_by_first_mean(sk.weights_, sk.means_, sk.covariances_)
    np.testing.assert_allclose(w1, w2, atol=1e-4)
    np.testing.assert_allclose(m1, m2, atol=1e-4)
    np.testing.assert_allclose(c1, c2, atol=1e-4)
    np.testing.assert_allclose(m1, true_means[np.argsort(true_means[:, 0])], atol=0.3)


def test_log_likelihood_matches_sklearn_with_its_parameters(mixture_data):
    skm = pytest.importorskip("sklearn.mixture")
    X = mixture_data[0]
    sk = skm.GaussianMixture(3, covariance_type="full", random_state=0).fit(X)
    ours = GaussianMixture.from_params(sk.weights_, sk.means_, sk.covariances_)
    Xq = np.concatenate([X[:200], X[:50] * 3.0])             # include far-out points
    np.testing.assert_allclose(ours.log_likelihood(Xq), sk.score_samples(Xq), rtol=0, atol=1e-8)
    np.testing.assert_allclose(ours.responsibilities(Xq), sk.predict_proba(Xq), rtol=0, atol=1e-8)


def test_density_integrates_to_one():
    gmm = GaussianMixture.from_params(np.array([0.3, 0.7]), np.array([[-1.0], [2.0]]),
                                      np.array([[[0.2]], [[1.5]]]))
    grid = np.linspace(-12, 14, 20001)[:, None]
    p = np.exp(gmm.log_likelihood(grid))
    assert abs(np.trapezoid(p, grid[:, 0]) - 1.0) < 1e-8


def test_duplicating_points_equals_weight_two(mixture_data):
    X = mixture_data[0][:400]
    dup = GaussianMixture(seed=3).fit(np.repeat(X, 2, axis=0), n_components=3, max_iter=50, tol=1e-12)
    wtd = GaussianMixture(seed=3).fit(X, weights=np.full(len(X), 2.0), n_components=3,
                                      max_iter=50, tol=1e-12)
    assert dup.n_iter_ == wtd.n_iter_
    np.testing.assert_allclose(dup.weights_, wtd.weights_, atol=1e-9)
    np.testing.assert_allclose(dup.means_, wtd.means_, atol=1e-9)
    np.testing.assert_allclose(dup.covars_, wtd.covars_, atol=1e-9)
    # Weight 2 is not the same as weight 1 on a different point set: the check can fail.
    plain = GaussianMixture(seed=3).fit(X[:200], n_components=3, max_iter=50, tol=1e-12)
    assert not np.allclose(plain.means_, wtd.means_, atol=1e-3)


def test_integer_and_zero_weights_equal_repetition(mixture_data):
    X = mixture_data[0][:300]
    reps = np.random.default_rng(0).integers(0, 4, size=len(X))   # includes zeros
    rep = GaussianMixture(seed=1).fit(np.repeat(X, reps, axis=0), n_components=3, max_iter=40, tol=1e-12)
    wtd = GaussianMixture(seed=1).fit(X, weights=reps.astype(float), n_components=3, max_iter=40, tol=1e-12)
    np.testing.assert_allclose(rep.means_, wtd.means_, atol=1e-9)
    np.testing.assert_allclose(rep.covars_, wtd.covars_, atol=1e-9)
    np.testing.assert_allclose(rep.weights_, wtd.weights_, atol=1e-9)


def test_weighted_em_is_monotone(mixture_data):
    X = mixture_data[0][:500]
    w = np.random.default_rng(2).uniform(0.1, 3.0, size=len(X))
    bounds = [GaussianMixture(seed=5).fit(X, weights=w, n_components=4, max_iter=i, tol=0.0).lower_bound_
              for i in range(1, 25)]
    assert np.all(np.diff(bounds) >= -1e-10)
    assert bounds[-1] > bounds[0]


def test_sparse_m_step_matches_dense(mixture_data, monkeypatch):
    X = mixture_data[0]
    fast = GaussianMixture(seed=0).fit(X, n_components=3, max_iter=30, tol=0.0)
    assert (fast.responsibilities(X) > gmm_module._SKIP).mean() < 0.5   # sparse path was taken
    monkeypatch.setattr(gmm_module, "_SKIP", -1.0)          # every point active -> dense path
    dense = GaussianMixture(seed=0).fit(X, n_components=3, max_iter=30, tol=0.0)
    np.testing.assert_allclose(fast.means_, dense.means_, atol=1e-10)
    np.testing.assert_allclose(fast.covars_, dense.covars_, atol=1e-10)


def test_warm_start_and_determinism(mixture_data):
    X = mixture_data[0]
    a = GaussianMixture(seed=0).fit(X, n_components=3, max_iter=300, tol=1e-8)
    b = GaussianMixture(seed=0).fit(X, n_components=3, max_iter=300, tol=1e-8)
    np.testing.assert_array_equal(a.means_, b.means_)
    a_means = a.means_.copy()
    a.fit(X, n_components=3, max_iter=300, tol=1e-8, warm_start=True)    # from its own optimum
    assert a.n_iter_ <= 2
    np.testing.assert_allclose(a.means_, a_means, atol=1e-6)
    a.fit(X, n_components=3, max_iter=300, tol=1e-8, warm_start=False)   # cold: same as fresh
    assert a.n_iter_ > 2
    np.testing.assert_allclose(a.means_, b.means_, atol=1e-12)


def test_moments():
    rng = np.random.default_rng(0)
    K, D = 3, 2
    means = rng.normal(size=(K, D))
    covars = np.stack([np.eye(D) * (k + 1) for k in range(K)])
    gmm = GaussianMixture.from_params(np.full(K, 1 / K), means, covars)
    mu, sigma = gmm.moments(np.array([0.0, 1.0, 0.0]))
    np.testing.assert_allclose(mu, means[1])
    np.testing.assert_allclose(sigma, covars[1])
    w = np.array([0.2, 0.5, 0.3])
    mu, sigma = gmm.moments(w * 7.0)                          # normalised internally
    ref_mu = w @ means
    ref_sigma = sum(w[k] * (covars[k] + np.outer(means[k] - ref_mu, means[k] - ref_mu)) for k in range(K))
    np.testing.assert_allclose(mu, ref_mu, atol=1e-14)
    np.testing.assert_allclose(sigma, ref_sigma, atol=1e-14)
    np.testing.assert_array_equal(sigma, sigma.T)
    mus, sigmas = gmm.moments(np.stack([w, [1.0, 0, 0]]))
    np.testing.assert_allclose(mus[0], ref_mu, atol=1e-14)
    np.testing.assert_allclose(sigmas[1], covars[0], atol=1e-14)


def test_bad_input():
    X = np.random.default_rng(0).normal(size=(50, 3))
    gmm = GaussianMixture()
    with pytest.raises(RuntimeError, match="not fitted"):
        gmm.log_likelihood(X)
    bad = X.copy()
    bad[4, 1] = np.nan
    with pytest.raises(ValueError, match="points"):
        gmm.fit(bad, n_components=2)
    with pytest.raises(ValueError, match="points"):
        gmm.fit(X[0], n_components=1)
    with pytest.raises(ValueError, match="weights"):
        gmm.fit(X, weights=np.ones(49), n_components=2)
    with pytest.raises(ValueError, match="weights"):
        gmm.fit(X, weights=-np.ones(50), n_components=2)
    with pytest.raises(ValueError, match="n_components"):
        gmm.fit(X, n_components=0)
    with pytest.raises(ValueError, match="at least n_components"):
        gmm.fit(X[:2], n_components=3)
    with pytest.raises(ValueError, match="reg_covar"):
        GaussianMixture(reg_covar=0.0)
    with pytest.raises(ValueError, match="seed"):
        GaussianMixture(seed=-1)
    gmm.fit(X, n_components=2)
    with pytest.raises(ValueError, match="points"):
        gmm.log_likelihood(X[:, :2])
    with pytest.raises(ValueError, match="weights_over_components"):
        gmm.moments(np.ones(3))
    with pytest.raises(ValueError, match="covars"):
        GaussianMixture.from_params(np.ones(1), np.zeros((1, 2)), -np.eye(2)[None])


def test_state_dict_round_trip(mixture_data, tmp_path):
    X = mixture_data[0]
    gmm = GaussianMixture(seed=2).fit(X, n_components=3)
    np.savez(tmp_path / "g.npz", **gmm.state_dict())
    with np.load(tmp_path / "g.npz") as f:
        back = GaussianMixture.from_state_dict(f)
    np.testing.assert_array_equal(back.log_likelihood(X), gmm.log_likelihood(X))
    assert back.seed == 2 and back.n_iter_ == gmm.n_iter_
