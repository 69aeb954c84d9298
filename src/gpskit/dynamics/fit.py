"""Time-varying linear-Gaussian dynamics fitted by conditioning a per-step joint Gaussian over
``[x_t; u_t; x_{t+1}]`` on ``[x_t; u_t]`` (docs/algorithms.md, "Dynamics fitting")."""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from gpskit._checks import as_array, check_float, check_shape
from gpskit.types import LinearGaussianDynamics

if TYPE_CHECKING:
    from gpskit.dynamics.prior import DynamicsPrior


def check_samples(X, U) -> tuple[np.ndarray, np.ndarray]:
    """Validate sample arrays X [N, T, dX] and U [N, T, dU] (T >= 2); return them as float64."""
    X = as_array("X", X, 3)
    N, T, dX = X.shape
    U = as_array("U", U, shape=(N, T, None))
    if N < 1 or T < 2 or dX < 1 or U.shape[2] < 1:
        raise ValueError(f"X, U: need N >= 1 samples, T >= 2 steps, dX >= 1 and dU >= 1; "
                         f"got X {list(X.shape)}, U {list(U.shape)}")
    return X, U


def transition_points(X: np.ndarray, U: np.ndarray) -> np.ndarray:
    """Stack ``[x_t, u_t, x_{t+1}]`` per step: returns [T-1, N, dX+dU+dX] (X, U already checked)."""
    N, T, dX = X.shape
    dU = U.shape[2]
    Z = np.empty((T - 1, N, 2 * dX + dU))
    Z[:, :, :dX] = X[:, :-1].transpose(1, 0, 2)
    Z[:, :, dX:dX + dU] = U[:, :-1].transpose(1, 0, 2)
    Z[:, :, dX + dU:] = X[:, 1:].transpose(1, 0, 2)
    return Z


def fit_dynamics(X, U, prior: "DynamicsPrior | None" = None, regularization: float = 1e-6) -> LinearGaussianDynamics:
    """Fit ``x_{t+1} ~ N(Fm_t [x_t; u_t] + fv_t, covar_t)`` to samples X [N, T, dX], U [N, T, dU]: per
    step the empirical joint Gaussian (blended with ``prior.niw``'s normal-inverse-Wishart
    parameters when given, docs/algorithms.md) with ``regularization * I`` on the [x_t, u_t] block,
    conditioned on it. ``x0_mean``, ``x0_covar``: the mean and 1/N covariance (plus the ridge) of
    X[:, 0], untouched by the prior. Any N >= 1 works; below dX + dU only the ridge or the prior keeps the
    fit defined. ValueError on wrong shapes, T < 2, NaN/inf or a negative regularization."""
    X, U = check_samples(X, U)
    reg = check_float("regularization", regularization, 0.0, strict=False)
    N, T, dX = X.shape
    dXU = dX + U.shape[2]
    Z = transition_points(X, U)                                  # [T-1, N, D]
    mu_emp = Z.mean(axis=1)
    diff = Z - mu_emp[:, None]
    with np.errstate(over="ignore", invalid="ignore"):
        S = np.matmul(np.swapaxes(diff, 1, 2), diff)             # [T-1, D, D]
    if not np.all(np.isfinite(S)):
        t = int(np.argmax(~np.isfinite(S).all(axis=(1, 2))))
        big = float(np.abs(Z[t]).max())
        raise ValueError(f"X, U: the second moments of the transitions at step {t} overflow (values up to "
                         f"{big:.3g}); the samples are finite but too large to fit dynamics to")
    if prior is None:
        mu, sigma = mu_emp, S / N
    else:
        mu0, Phi, m, n0 = _checked_niw(prior.niw(Z), T - 1, Z.shape[2])
        mu = (m[:, None] * mu0 + N * mu_emp) / (m + N)[:, None]
        d = (mu_emp - mu0) * np.sqrt(N * m / (N + m))[:, None]
        sigma = S
        sigma += Phi
        sigma += d[:, :, None] * d[:, None, :]
        sigma /= (N + n0)[:, None, None]
    Fm, fv, covar = condition(mu, sigma, dXU, reg)
    x0_mean = X[:, 0].mean(axis=0)
    d0 = X[:, 0] - x0_mean
    x0_covar = d0.T @ d0 / N + reg * np.eye(dX)
    return LinearGaussianDynamics._unchecked(Fm, fv, covar, x0_mean, 0.5 * (x0_covar + x0_covar.T))


def condition(mu: np.ndarray, sigma: np.ndarray, dXU: int,
              regularization: float = 0.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Condition joint Gaussians mu [B, D], sigma [B, D, D] over ``[xu; x']`` (``dXU`` inputs first,
    ``regularization`` added to their diagonal) on xu: Fm [B, D-dXU, dXU], fv [B, D-dXU], covar."""
    A = sigma[:, :dXU, :dXU] + regularization * np.eye(dXU)
    B = sigma[:, :dXU, dXU:]
    try:
        FmT = np.linalg.solve(A, B)                              # [B, dXU, dX]
    except np.linalg.LinAlgError:
        raise ValueError("fit_dynamics: the [x_t, u_t] covariance is singular at some step; "
                         "use regularization > 0 or a prior") from None
    Fm = np.ascontiguousarray(np.swapaxes(FmT, 1, 2))
    fv = mu[:, dXU:] - np.einsum("bij,bj->bi", Fm, mu[:, :dXU])
    covar = sigma[:, dXU:, dXU:] - np.matmul(np.swapaxes(B, 1, 2), FmT)
    return Fm, fv, 0.5 * (covar + np.swapaxes(covar, 1, 2))


def _checked_niw(niw, Tm1: int, D: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Check the shapes and signs of what a prior's ``niw`` returned."""
    try:
        mu0, Phi, m, n0 = niw
    except (TypeError, ValueError):
        raise ValueError("prior.niw: expected a tuple (mu0, Phi, m, n0)") from None
    mu0, Phi = np.asarray(mu0, dtype=np.float64), np.asarray(Phi, dtype=np.float64)
    m = np.broadcast_to(np.asarray(m, dtype=np.float64), (Tm1,))
    n0 = np.broadcast_to(np.asarray(n0, dtype=np.float64), (Tm1,))
    check_shape("prior.niw: mu0", mu0, (Tm1, D))
    check_shape("prior.niw: Phi", Phi, (Tm1, D, D))
    for name, v in (("m", m), ("n0", n0)):
        if not np.all(np.isfinite(v)) or np.any(v < 0):
            raise ValueError(f"prior.niw: {name} must be finite and >= 0, got {v}")
    return mu0, Phi, m, n0
