"""Initial linear-Gaussian controllers: an LQR on a double-integrator guess, and PD."""

from __future__ import annotations

import numpy as np

from gpskit._checks import check_float
from gpskit.trajopt.lqr import lqr_backward
from gpskit.types import LinearGaussianController, LinearGaussianDynamics, QuadraticCost


def _check_indices(name, idx, dX, dU):
    idx = np.asarray(idx, dtype=int)
    if idx.shape != (dU,) or idx.min(initial=0) < 0 or idx.max(initial=0) >= dX:
        raise ValueError(f"{name}: expected {dU} state indices in [0, {dX - 1}], got {idx.tolist()}")
    return idx


def _joints(x0, q_index, qdot_index):
    """x0 as floats and the checked state indices of the dU actuated joints' positions and velocities."""
    x0, q_index = np.asarray(x0, dtype=float), np.asarray(q_index, dtype=int)
    dX, dU = x0.shape[0], q_index.shape[0]
    return x0, _check_indices("q_index", q_index, dX, dU), _check_indices("qdot_index", qdot_index, dX, dU)


def init_pd(x0: np.ndarray, q_index, qdot_index, T: int, kp: float = 2.0, kd: float = 0.5,
            init_var: float = 1.0) -> LinearGaussianController:
    """PD controller holding the actuated joints (state indices ``q_index``, ``qdot_index``) at
    their start: u = kp (q0 − q) − kd q̇, action covariance ``init_var·I``."""
    x0, q_index, qdot_index = _joints(x0, q_index, qdot_index)
    dX, dU = x0.shape[0], q_index.shape[0]
    for n, v in (("kp", kp), ("init_var", init_var)):
        check_float(n, v, 0.0, strict=True)
    check_float("kd", kd, 0.0, strict=False)
    K = np.zeros((T, dU, dX))
    K[:, np.arange(dU), q_index] = -kp
    K[:, np.arange(dU), qdot_index] -= kd
    k = np.tile(kp * x0[q_index], (T, 1))
    return LinearGaussianController(K, k, np.tile(init_var * np.eye(dU), (T, 1, 1)))


def init_lqr(x0: np.ndarray, q_index, qdot_index, T: int, dt: float, init_var: float = 1.0,
             stiffness: float = 1.0, damping: float = 1.0, action_weight: float = 1.0,
             x0_var: float = 1e-4) -> LinearGaussianController:
    """LQR controller holding x0 on a double-integrator guess (each actuated joint a unit mass, the
    rest of the state constant) under ½ stiffness |q − q0|² + ½ damping |q̇|² + ½ action_weight |u|²
    per step; the covariance is ``init_var·I``, not the LQR's own."""
    x0, q_index, qdot_index = _joints(x0, q_index, qdot_index)
    dX, dU = x0.shape[0], q_index.shape[0]
    for n, v in (("dt", dt), ("init_var", init_var), ("stiffness", stiffness),
                 ("damping", damping), ("action_weight", action_weight), ("x0_var", x0_var)):
        check_float(n, v, 0.0, strict=True)
    A = np.eye(dX)
    A[q_index, qdot_index] = dt
    B = np.zeros((dX, dU))
    B[q_index, np.arange(dU)] = 0.5 * dt * dt
    B[qdot_index, np.arange(dU)] = dt
    Fm = np.tile(np.concatenate([A, B], axis=1), (T - 1, 1, 1))
    fv = np.zeros((T - 1, dX))
    dyn = LinearGaussianDynamics(Fm, fv, np.tile(1e-6 * np.eye(dX), (T - 1, 1, 1)), x0, x0_var * np.eye(dX))
    W = np.zeros(dX + dU)
    W[q_index] = stiffness
    W[qdot_index] = damping
    W[dX:] = action_weight
    target = np.concatenate([x0, np.zeros(dU)])
    Cm = np.tile(np.diag(W), (T, 1, 1))
    cv = np.tile(-W * target, (T, 1))
    cc = np.full(T, 0.5 * float(target @ (W * target)))
    ctrl = lqr_backward(dyn, QuadraticCost(Cm, cv, cc))
    return LinearGaussianController(ctrl.K, ctrl.k, np.tile(init_var * np.eye(dU), (T, 1, 1)))
