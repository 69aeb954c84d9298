"""Time-varying linear-Gaussian approximations ``N(K_t x + k_t, S_t)`` of a policy on observations
o = x[obs_index] around sample trajectories, ``S_t`` the policy's covariance: from its Jacobians
(:func:`linearize_policy`, GPS) or by regression with a mixture prior (:func:`fit_policy_linearization`, MDGPS)."""

from __future__ import annotations

from typing import Mapping

import numpy as np

from gpskit._checks import as_array
from gpskit.dynamics.fit import condition
from gpskit.dynamics.gmm import GaussianMixture
from gpskit.dynamics.prior import MixturePrior
from gpskit.policies.gaussian import GaussianPolicy, PolicyError
from gpskit.types import LinearGaussianController


def _check_XO(policy: GaussianPolicy, X, O, obs_index):
    X = as_array("X", X, 3)
    O = as_array("O", O, 3)
    if O.shape[:2] != X.shape[:2] or O.shape[2] != policy.dO:
        raise PolicyError(f"O: expected shape [{X.shape[0]}, {X.shape[1]}, {policy.dO}], got {list(O.shape)}")
    idx = np.asarray(obs_index, dtype=int)
    if idx.shape != (policy.dO,) or idx.min() < 0 or idx.max() >= X.shape[2]:
        raise PolicyError(f"obs_index: expected {policy.dO} state indices in [0, {X.shape[2] - 1}]")
    return X, O, idx


def linearize_policy(policy: GaussianPolicy, X, O, obs_index) -> LinearGaussianController:
    """Jacobian linearisation of ``policy`` around samples X [N, T, dX] with observations
    O [N, T, dO] = X[..., obs_index]: K_t = mean_i J(o_it) S, k_t = mean_i mu(o_it) − K_t mean_i x_it,
    covar_t = the policy's covariance (S is the selection matrix of obs_index)."""
    X, O, idx = _check_XO(policy, X, O, obs_index)
    N, T, dX = X.shape
    mu, J = policy.jacobian(O)                                  # [N,T,dU], [N,T,dU,dO]
    K = np.zeros((T, policy.dU, dX))
    np.add.at(K, (slice(None), slice(None), idx), J.mean(axis=0))
    k = mu.mean(axis=0) - np.einsum("tux,tx->tu", K, X.mean(axis=0))
    covar = np.broadcast_to(policy.covariance, (T, policy.dU, policy.dU)).copy()
    return LinearGaussianController._unchecked(K, k, covar)


class PolicyPrior(MixturePrior):
    """Gaussian-mixture prior over (x, mu(o)) pairs for :func:`fit_policy_linearization`, as the
    dynamics prior over transitions: ``update(X, U)`` adds trajectories of any condition to the
    buffer and refits, ``niw(XU)`` gives each step's normal-inverse-Wishart parameters."""

    def __init__(self, max_clusters: int = 20, min_points_per_cluster: int = 40, max_trajectories: int = 40,
                 strength: float = 1.0, em_iterations: int = 100, em_tol: float = 1e-3,
                 reg_covar: float = 1e-6, seed: int = 0):
        self._configure(max_clusters=max_clusters, min_points_per_cluster=min_points_per_cluster,
                        max_trajectories=max_trajectories, strength=strength,
                        em_iterations=em_iterations, em_tol=em_tol, reg_covar=reg_covar, seed=seed)
        self._buffer = np.zeros((0, 0, 0))            # [n_traj, T, D]
        self._gmm: GaussianMixture | None = None

    def update(self, X, U) -> "PolicyPrior":
        X = as_array("X", X, 3)
        U = as_array("U", U, shape=X.shape[:2] + (None,))
        pts = np.concatenate([X, U], axis=2)
        if self.n_trajectories and pts.shape[1:] != self._buffer.shape[1:]:
            raise ValueError(f"X, U: expected [*, {self._buffer.shape[1]}, D={self._buffer.shape[2]}] as in "
                             f"earlier updates, got {list(pts.shape)}")
        self._add_and_refit(pts)
        return self

    def niw(self, XU) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """NIW parameters (mu0 [T, D], Phi [T, D, D], m [T], n0 [T]) for points XU [T, N, D]."""
        if self._gmm is None:
            raise RuntimeError("PolicyPrior.niw: the prior has no data yet; call update(X, U) first")
        Z = as_array("XU", XU, 3)
        if Z.shape[2] != self._gmm.dim:
            raise ValueError(f"XU: expected points of dimension {self._gmm.dim}, got {Z.shape[2]}")
        return self._niw(Z)

    def state_dict(self) -> dict:
        return self._mixture_state()

    def load_state_dict(self, d: Mapping) -> "PolicyPrior":
        _, self._gmm = self._read_state(d, "policy prior state")
        buffer = np.asarray(d["buffer"], dtype=np.float64).copy()
        self._buffer = buffer if buffer.ndim == 3 else np.zeros((0, 0, 0))
        return self


def fit_policy_linearization(X, U, policy_covar, prior: PolicyPrior | None = None,
                             regularization: float = 1e-6) -> LinearGaussianController:
    """Per-step fit ``u ~ N(K_t x + k_t, policy_covar)`` to states X [N, T, dX] and the policy's mean
    actions U [N, T, dU], as :func:`gpskit.dynamics.fit_dynamics` fits dynamics. The fit's residual
    is the error of a linear mean, not policy noise, and is left out (docs/gps.md, "MDGPS")."""
    X = as_array("X", X, 3)
    N, T, dX = X.shape
    U = as_array("U", U, shape=(N, T, None))
    dU = U.shape[2]
    policy_covar = as_array("policy_covar", policy_covar, shape=(dU, dU))
    Z = np.concatenate([X, U], axis=2).transpose(1, 0, 2)         # [T, N, D]
    mu_emp = Z.mean(axis=1)
    diff = Z - mu_emp[:, None]
    S = np.matmul(np.swapaxes(diff, 1, 2), diff)                  # [T, D, D]
    if prior is None:
        mu, sigma = mu_emp, S / N
    else:
        mu0, Phi, m, n0 = prior.niw(Z)
        mu = (m[:, None] * mu0 + N * mu_emp) / (m + N)[:, None]
        d = (mu_emp - mu0) * np.sqrt(N * m / (N + m))[:, None]
        sigma = (S + Phi + d[:, :, None] * d[:, None, :]) / (N + n0)[:, None, None]
    K, k, _ = condition(mu, sigma, dX, regularization)
    covar = np.broadcast_to(0.5 * (policy_covar + policy_covar.T), (T, dU, dU)).copy()
    return LinearGaussianController._unchecked(K, k, covar)
