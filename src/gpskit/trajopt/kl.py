"""KL divergences between linear-Gaussian controllers and the KL-augmented cost."""

from __future__ import annotations

import numpy as np

from gpskit.types import LinearGaussianController, QuadraticCost


def neg_log_prob_quadratic(controller: LinearGaussianController):
    """−log p(u|x) as quadratic terms (Cm [T,dZ,dZ], cv [T,dZ], cc [T]) in z=[x;u], constants dropped."""
    K, k, P = controller.K, controller.k, controller.inv_covar
    T, dU, dX = K.shape
    PK = P @ K                                   # [T,dU,dX]
    Pk = np.einsum("tuv,tv->tu", P, k)
    Cm = np.empty((T, dX + dU, dX + dU))
    Cm[:, :dX, :dX] = np.swapaxes(K, 1, 2) @ PK
    Cm[:, :dX, dX:] = -np.swapaxes(PK, 1, 2)
    Cm[:, dX:, :dX] = -PK
    Cm[:, dX:, dX:] = P
    cv = np.concatenate([np.einsum("tux,tu->tx", K, Pk), -Pk], axis=1)
    cc = 0.5 * np.einsum("tu,tu->t", k, Pk)
    return Cm, cv, cc


def kl_augmented_cost(cost: QuadraticCost, prev_controller: LinearGaussianController, eta: float) -> QuadraticCost:
    """The cost ``l/eta − log prev(u|x)`` (constants of the log-density dropped)."""
    if not np.isfinite(eta) or eta <= 0:
        raise ValueError(f"eta: expected a finite positive number, got {eta!r}")
    if cost.Cm.shape[0] != prev_controller.T or cost.Cm.shape[1] != prev_controller.dX + prev_controller.dU:
        raise ValueError(
            f"prev_controller: shape (T, dX, dU) = {(prev_controller.T, prev_controller.dX, prev_controller.dU)} "
            f"does not match cost Cm {list(cost.Cm.shape)}")
    Cm, cv, cc = neg_log_prob_quadratic(prev_controller)
    return QuadraticCost._unchecked(cost.Cm / eta + Cm, cost.cv / eta + cv, cost.cc / eta + cc)


def expected_kl_per_step(K1, k1, S1, K2, k2, P2, logdet1, logdet2, mu_x, sig_x):
    """E_{x_t}[KL(N(K1 x + k1, S1) ‖ N(K2 x + k2, P2⁻¹))] [..., T] under x_t ~ N(mu_x [...,T,dX],
    sig_x [...,T,dX,dX]), batched over leading axes."""
    dU = K1.shape[-2]
    dK = K1 - K2
    dm = np.einsum("...tux,...tx->...tu", dK, mu_x) + (k1 - k2)
    trace = np.einsum("...tij,...tji->...t", P2, S1)
    maha = np.einsum("...ti,...tij,...tj->...t", dm, P2, dm)
    spread = np.einsum("...tij,...tjk,...tki->...t", P2, dK @ sig_x, np.swapaxes(dK, -1, -2))
    return 0.5 * (trace + maha + spread - dU + logdet2 - logdet1)


def trajectory_kl(new: LinearGaussianController, prev: LinearGaussianController,
                  mu: np.ndarray, sigma: np.ndarray) -> float:
    """Σ_t E_{x_t}[KL(new(u|x_t) ‖ prev(u|x_t))] with x_t from ``new``'s marginals mu [T, dX+dU], sigma
    [T, dX+dU, dX+dU] (as :func:`forward_pass` returns them)."""
    if (new.T, new.dX, new.dU) != (prev.T, prev.dX, prev.dU):
        raise ValueError(f"prev: shape (T, dX, dU) {(prev.T, prev.dX, prev.dU)} does not match new "
                         f"{(new.T, new.dX, new.dU)}")
    dX = new.dX
    if mu.shape != (new.T, dX + new.dU) or sigma.shape != (new.T, dX + new.dU, dX + new.dU):
        raise ValueError(f"mu, sigma: expected shapes [{new.T}, {dX + new.dU}] and "
                         f"[{new.T}, {dX + new.dU}, {dX + new.dU}], got {list(mu.shape)} and {list(sigma.shape)}")
    per_step = expected_kl_per_step(new.K, new.k, new.covar, prev.K, prev.k, prev.inv_covar,
                                   new.logdet_covar, prev.logdet_covar, mu[:, :dX], sigma[:, :dX, :dX])
    return float(per_step.sum())
