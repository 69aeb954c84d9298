"""A linear-quadratic toy task for the baseline tests: a 2-D double integrator.

x = [p (2), v (2)], u = force (2), x' = A x + B u exactly (no noise, no clipping within ±1e3),
cost ½ pᵀp + ½·0.1 vᵀv (×10 at the last step) + ½·0.01 |u|²; metric |p_T|. It also gives its
exact Jacobians through ``linearize_step`` (the protocol iLQG uses), so iLQG can be checked against
the analytic LQR solution of the same problem.
"""

from __future__ import annotations

import numpy as np

from gpskit.costs import ActionCost, StateQuadraticCost, quadratic_expansion, time_ramp
from gpskit.tasks.base import Task
from gpskit.trajopt import init_pd
from gpskit.types import LinearGaussianDynamics


class LinearToy(Task):
    name = "lq-toy"

    def __init__(self, T: int = 20, dt: float = 0.1, start=(1.0, -1.0)):
        self.T, self.dt = T, dt
        self.dX, self.dU, self.dO = 4, 2, 4
        self.n_conditions = 1
        self.start = np.array([*start, 0.0, 0.0])
        self.action_low, self.action_high = np.full(2, -1e3), np.full(2, 1e3)
        self.q_index, self.qdot_index = np.array([0, 1]), np.array([2, 3])
        A = np.eye(4)
        A[0, 2] = A[1, 3] = dt
        B = np.zeros((4, 2))
        B[0, 0] = B[1, 1] = 0.5 * dt * dt
        B[2, 0] = B[3, 1] = dt
        self.A, self.B = A, B
        self.cost = StateQuadraticCost(np.diag([1.0, 1.0, 0.1, 0.1]), np.zeros(4),
                                       ramp=time_ramp("constant", T, final_weight=10.0)) + ActionCost(0.01)
        self._x = self.start.copy()

    def reset(self, condition):
        self.check_condition(condition)
        self._x = self.start.copy()
        return self._x.copy(), self._x.copy()

    def step(self, u):
        self._x = self.A @ self._x + self.B @ np.asarray(u, dtype=float)
        return self._x.copy(), self._x.copy()

    def linearize_step(self, u, eps: float = 1e-6):
        x_next = self.A @ self._x + self.B @ np.asarray(u, dtype=float)
        return self.A.copy(), self.B.copy(), x_next

    def distance(self, X):
        return np.linalg.norm(np.asarray(X)[..., -1, :2], axis=-1)

    # -- for the tests -------------------------------------------------------------------
    def initial_controller(self, var: float = 1.0):
        return init_pd(self.start, self.q_index, self.qdot_index, self.T, kp=2.0, kd=0.5, init_var=var)

    def exact_dynamics(self) -> LinearGaussianDynamics:
        Fm = np.tile(np.concatenate([self.A, self.B], axis=1), (self.T - 1, 1, 1))
        small = 1e-10 * np.eye(4)
        return LinearGaussianDynamics(Fm, np.zeros((self.T - 1, 4)), np.tile(small, (self.T - 1, 1, 1)),
                                      self.start, small)

    def exact_cost(self):
        """The cost as a QuadraticCost (exact: it is quadratic)."""
        return quadratic_expansion(self.cost, np.zeros((1, self.T, 4)), np.zeros((1, self.T, 2)))
