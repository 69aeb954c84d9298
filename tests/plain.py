"""Plain versions of gpskit's optimised routines: the same mathematics written directly, one
expression per formula, as the tests' reference for the fast code (tests/test_fast_paths.py)."""

from __future__ import annotations

import numpy as np
from scipy.linalg import lapack


def homogeneous_cost(Cm, cv, cc, dX):
    """C̄ with ½ z̄ᵀ C̄ z̄ = ½ zᵀ Cm z + cvᵀ z + cc for z̄ = [u; x; 1], z = [x; u], built as
    Pᵀ [[Cm, cv], [cvᵀ, 2 cc]] P with P the permutation matrix taking z̄ to [z; 1]."""
    dZ = Cm.shape[-1]
    full = np.zeros(Cm.shape[:-2] + (dZ + 1, dZ + 1))
    full[..., :dZ, :dZ] = Cm
    full[..., :dZ, dZ] = cv
    full[..., dZ, :dZ] = cv
    full[..., dZ, dZ] = 2.0 * cc
    order = np.r_[dX:dZ, 0:dX, dZ]
    P = np.eye(dZ + 1)[:, order]
    return P.T @ full @ P


def backward_sweep(F, C, dU):
    """Max-entropy LQR sweep without limits: (K, k, covar, V̄_0, fail), as
    gpskit.trajopt.lqr.backward_sweep."""
    T = C.shape[0]
    dXh = C.shape[-1] - dU
    gains = np.empty((T, dU, dXh))
    covar = np.empty((T, dU, dU))
    rhs = np.zeros((dU, dU + dXh), order="F")
    V = None
    for t in range(T - 1, -1, -1):
        Q = C[t] if V is None else C[t] + F[t].T @ V @ F[t]
        chol, info = lapack.dpotrf(Q[:dU, :dU], lower=1, clean=0)
        if info != 0:
            return None, None, None, None, t
        rhs[:, :dU] = np.eye(dU)
        rhs[:, dU:] = Q[:dU, dU:]
        sol, info = lapack.dpotrs(chol, rhs, lower=1)
        covar[t] = sol[:, :dU]
        G = -sol[:, dU:]
        gains[t] = G
        V = Q[dU:, dU:] + Q[dU:, :dU] @ G
        V = 0.5 * (V + V.T)
    covar = 0.5 * (covar + np.swapaxes(covar, 1, 2))
    return gains[..., :-1], gains[..., -1], covar, V, -1


def state_marginals(K, k, covar, Fm, fv, dyn_covar, x0_mean, x0_covar):
    """State marginals (mu_x [T, dX], sig_x [T, dX, dX]), as gpskit.trajopt.lqr.state_marginals."""
    T, dU, dX = K.shape
    mu_x = np.empty((T, dX))
    sig_x = np.empty((T, dX, dX))
    mu_x[0], sig_x[0] = x0_mean, x0_covar
    for t in range(T - 1):
        Fx, Fu = Fm[t, :, :dX], Fm[t, :, dX:]
        A = Fx + Fu @ K[t]
        mu_x[t + 1] = A @ mu_x[t] + Fu @ k[t] + fv[t]
        sig_x[t + 1] = A @ sig_x[t] @ A.T + Fu @ covar[t] @ Fu.T + dyn_covar[t]
    return mu_x, 0.5 * (sig_x + np.swapaxes(sig_x, 1, 2))


def log_joint(weights, means, covars, X):
    """log pi_k N(x | mu_k, Sigma_k) [n, K] for points X [n, D], every pair from its Cholesky."""
    L = np.linalg.cholesky(covars)
    out = np.empty((X.shape[0], len(weights)))
    for k in range(len(weights)):
        z = np.linalg.solve(L[k], (X - means[k]).T)
        out[:, k] = (np.log(weights[k]) - np.log(np.diag(L[k])).sum() - 0.5 * X.shape[1] * np.log(2 * np.pi)
                     - 0.5 * (z * z).sum(axis=0))
    return out
