"""Random problems shared by the tests."""

from __future__ import annotations

import numpy as np

from gpskit.types import LinearGaussianController, LinearGaussianDynamics, QuadraticCost


def random_spd(rng, n, scale=1.0, batch=()):
    A = rng.standard_normal(batch + (n, n))
    return scale * (A @ np.swapaxes(A, -1, -2) / n + 0.5 * np.eye(n))


def random_dynamics(rng, T, dX, dU, noise=1e-2):
    A = 0.97 * np.eye(dX) + 0.1 / np.sqrt(dX) * rng.standard_normal((T - 1, dX, dX))
    B = 0.3 * rng.standard_normal((T - 1, dX, dU))
    Fm = np.concatenate([A, B], axis=2)
    fv = 0.05 * rng.standard_normal((T - 1, dX))
    covar = random_spd(rng, dX, noise, (T - 1,))
    return LinearGaussianDynamics(Fm, fv, covar, rng.standard_normal(dX), random_spd(rng, dX, 0.05))


def random_controller(rng, T, dX, dU, var=0.5):
    return LinearGaussianController(0.3 / np.sqrt(dX) * rng.standard_normal((T, dU, dX)), 0.3 * rng.standard_normal((T, dU)),
                                    random_spd(rng, dU, var, (T,)))


def random_cost(rng, T, dX, dU):
    Q = random_spd(rng, dX, 1.0, (T,))
    R = random_spd(rng, dU, 0.1, (T,))
    Cm = np.zeros((T, dX + dU, dX + dU))
    Cm[:, :dX, :dX] = Q
    Cm[:, dX:, dX:] = R
    target = rng.standard_normal(dX)
    cv = np.zeros((T, dX + dU))
    cv[:, :dX] = -Q @ target
    return QuadraticCost(Cm, cv, 0.5 * np.einsum("i,tij,j->t", target, Q, target))


def random_problem(rng, T, dX, dU):
    """Dynamics, cost and a controller of one random linear-quadratic problem."""
    return random_dynamics(rng, T, dX, dU), random_cost(rng, T, dX, dU), random_controller(rng, T, dX, dU)


def explosive_dynamics(rng, T, dX, dU, gain: float = 2.5) -> LinearGaussianDynamics:
    """Random dynamics whose state grows by ``gain`` per step: over enough steps the value
    function outgrows any eta, so no eta meets a small KL bound."""
    base = random_dynamics(rng, T, dX, dU)
    Fm = base.Fm.copy()
    Fm[:, :, :dX] = gain * np.eye(dX)
    return LinearGaussianDynamics(Fm, base.fv, base.covar, base.x0_mean, base.x0_covar)
