"""A nonlinear point mass simulated in numpy, the toy task for tests and examples: quadratic drag and
a bumpy force field make one linear model only locally right; the goal is rest at ``target``."""

from __future__ import annotations

import numpy as np

from gpskit._checks import check_float, check_integer
from gpskit.costs import ActionCost, StateTargetCost, time_ramp
from gpskit.tasks.base import SimulationError, Task


class PointMass(Task):
    """Point mass, state [p (2), v (2)], action a force (2); ``dt`` is simulated with ``substeps``
    semi-implicit Euler steps, ``starts`` are one position per condition, ``drag`` the quadratic
    drag and ``bumps`` the amplitude of the force field −bumps·sin(3p)."""

    name = "pointmass"

    def __init__(self, T: int = 40, dt: float = 0.05, starts=((1.0, -0.8),), target=(0.0, 0.0),
                 drag: float = 0.5, bumps: float = 1.0, substeps: int = 4, action_limit: float = 10.0):
        check_integer("T", T, 2)
        check_float("dt", dt, 0.0, strict=True)
        self.starts = np.atleast_2d(np.asarray(starts, dtype=float))
        if self.starts.shape[1] != 2:
            raise ValueError(f"starts: expected positions of 2 coordinates, got shape {self.starts.shape}")
        self.target = np.asarray(target, dtype=float)
        self.T, self.dt, self.substeps = int(T), float(dt), int(substeps)
        self.drag, self.bumps = float(drag), float(bumps)
        self.dX, self.dU, self.dO = 4, 2, 4
        self.n_conditions = len(self.starts)
        self.action_low = np.full(2, -action_limit)
        self.action_high = np.full(2, action_limit)
        self.q_index, self.qdot_index = np.array([0, 1]), np.array([2, 3])
        self.cost = ActionCost(1e-2) + StateTargetCost(
            [np.array([0, 1])], [self.target], w_l2=1.0, w_log=0.1, alpha=1e-3,
            ramp=time_ramp("constant", self.T, final_weight=10.0))
        self._x = np.zeros(4)

    def reset(self, condition: int):
        condition = self.check_condition(condition)
        self._x = np.concatenate([self.starts[condition], np.zeros(2)])
        return self._x.copy(), self._x.copy()

    def step(self, u):
        u = np.clip(np.asarray(u, dtype=float), self.action_low, self.action_high)
        p, v = self._x[:2].copy(), self._x[2:].copy()
        h = self.dt / self.substeps
        for _ in range(self.substeps):
            a = u - self.drag * v * np.abs(v) - self.bumps * np.sin(3.0 * p)
            v = v + h * a
            p = p + h * v
        self._x = np.concatenate([p, v])
        if not np.all(np.isfinite(self._x)):
            raise SimulationError(f"point mass state became non-finite: {self._x}")
        return self._x.copy(), self._x.copy()

    def distance(self, X):
        X = np.asarray(X)
        return np.linalg.norm(X[..., -1, :2] - self.target, axis=-1)
