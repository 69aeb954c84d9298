"""iLQG with the true dynamics (Tassa, Erez & Todorov 2012), the reference line of the comparison
(docs/comparison.md, "iLQG, the reference line"): each iteration linearises the simulator along the
noiseless rollout (``task.linearize_step``), solves LQR on the cost's expansion and line-searches
on the true cost with a Levenberg-Marquardt term ``½ μ |u − û_t|²`` (Q_uu is often indefinite
near the hole, from the peg cost's log term). The controller the runner
samples keeps the LQR gains with a tiny covariance (``action_var``): the nominal trajectory."""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from gpskit._arrays import stored_as
from gpskit.algorithms.base import ControllerAlgorithm
from gpskit._checks import check_ints
from gpskit.algorithms.episodic import check_number
from gpskit.costs import quadratic_expansion
from gpskit.sampling import SampleBatch, rollout
from gpskit.tasks.base import Task
from gpskit.trajopt import NotPositiveDefiniteError, lqr_backward
from gpskit.types import LinearGaussianController, LinearGaussianDynamics, QuadraticCost


@dataclass(frozen=True)
class ILQGConfig:
    """Settings of iLQG with the true dynamics (the reference line)."""

    mu_init: float = 1e-4
    """Initial Levenberg-Marquardt weight on |u − û|² added to the cost."""
    mu_min: float = 1e-8
    """Smallest mu after accepted steps (0 allowed with mu_init 0)."""
    mu_max: float = 1e8
    """Largest mu; beyond it the iteration keeps the current controller."""
    mu_factor: float = 10.0
    """Factor by which mu is raised or lowered."""
    line_search: int = 10
    """Step sizes tried: 1, 1/2, ..., 2^-(line_search-1)."""
    fd_eps: float = 1e-2
    """Finite-difference step of the simulator linearisation (mjd_transitionFD); a wide step
    smooths the contact Jacobians (docs/comparison.md)."""
    action_var: float = 1e-6
    """Action variance of the controller the runner samples (tiny: the nominal trajectory)."""

    def __post_init__(self):
        check_number(self, "mu_init", "mu_min", lo=0.0)
        check_number(self, "mu_max", "fd_eps", "action_var", lo=0.0, strict=True)
        check_number(self, "mu_factor", lo=1.0, strict=True)
        check_ints(self, (("line_search", 1),))
        if self.mu_min > self.mu_max:
            raise ValueError(f"mu_min: must not exceed mu_max ({self.mu_max}), got {self.mu_min}")


@dataclass(eq=False)
class ILQGState:
    iteration: int
    samples: int
    rollouts: int
    controllers: list[LinearGaussianController] = field(metadata=stored_as("cond{}/controller"))
    mu: list[float] = field(metadata=stored_as("cond{}/mu"))
    prev_controllers: list[LinearGaussianController | None] = field(metadata=stored_as("cond{}/prev_controller"))


def linearize(task, controller: LinearGaussianController, condition: int, eps: float):
    """The noiseless rollout of ``controller`` and the true dynamics linearised along it."""
    if type(task).linearize_step is Task.linearize_step:
        raise ValueError(f"ilqg: task {task.name!r} cannot linearise its dynamics "
                         "(it needs a linearize_step method, as MujocoTask has)")
    T, dX, dU = task.T, task.dX, task.dU
    X, U = np.empty((T, dX)), np.empty((T, dU))
    Fm, fv = np.empty((T - 1, dX, dX + dU)), np.empty((T - 1, dX))
    x, _ = task.reset(condition)
    for t in range(T):
        X[t] = x
        U[t] = controller.act(t, x)
        if t < T - 1:
            Fx, Fu, x_next = task.linearize_step(U[t], eps=eps)
            Fm[t, :, :dX], Fm[t, :, dX:] = Fx, Fu
            fv[t] = x_next - Fx @ X[t] - Fu @ U[t]
            x, _ = task.step(U[t])
    small = 1e-10 * np.eye(dX)
    dyn = LinearGaussianDynamics(Fm, fv, np.tile(small, (T - 1, 1, 1)), X[0], small)
    return X, U, dyn


def regularized(cost: QuadraticCost, U: np.ndarray, dX: int, mu: float) -> QuadraticCost:
    """cost + ½ μ |u − U_t|² (absolute coordinates)."""
    if mu == 0:
        return cost
    Cm, cv, cc = cost.Cm.copy(), cost.cv.copy(), cost.cc.copy()
    dU = U.shape[1]
    Cm[:, dX:, dX:] += mu * np.eye(dU)
    cv[:, dX:] -= mu * U
    cc += 0.5 * mu * np.einsum("tu,tu->t", U, U)
    return QuadraticCost._unchecked(Cm, cv, cc)


def clamp_saturated(controller: LinearGaussianController, U: np.ndarray, low: np.ndarray,
                    high: np.ndarray) -> LinearGaussianController:
    """Where the nominal action U [T, dU] is beyond the action limits (which the simulator clips
    to), replace the controller's row by the constant limit: the nominal trajectory is unchanged
    and the feedback that cannot act is dropped (the "clamping" of control-limited DDP)."""
    sat = (U > high) | (U < low)
    if not sat.any():
        return controller
    K, k = controller.K.copy(), controller.k.copy()
    K[sat] = 0.0
    k[sat] = np.clip(U, low, high)[sat]
    return LinearGaussianController._unchecked(K, k, controller.covar)


def ilqg_step(task, cost, controller: LinearGaussianController, condition: int, mu: float,
              config: ILQGConfig) -> tuple[LinearGaussianController, float, dict]:
    """One iLQG iteration on one condition; returns the new controller, mu and diagnostics."""
    X, U, dyn = linearize(task, controller, condition, config.fd_eps)
    J0 = float(cost.evaluate(X, U).sum())
    qc = quadratic_expansion(cost, X, U)
    dX = task.dX
    rollouts, not_pd = 1, 0
    info = {"cost_before": J0, "alpha": 0.0, "distance": float(task.distance(X))}
    while mu <= config.mu_max:
        try:
            new = lqr_backward(dyn, regularized(qc, U, dX, mu))
        except NotPositiveDefiniteError:
            not_pd += 1
            mu = max(mu * config.mu_factor, config.mu_min, 1e-12)
            continue
        K, k = new.K, new.k
        k_dev = np.einsum("tux,tx->tu", K, X) + k - U          # full step's change of the nominal action
        for i in range(config.line_search):
            alpha = 0.5 ** i
            cand = LinearGaussianController._unchecked(K, U + alpha * k_dev - np.einsum("tux,tx->tu", K, X),
                                                       controller.covar)
            traj = rollout(task, cand, condition, None, noisy=False)
            rollouts += 1
            J = float(cost.evaluate(traj.X, traj.U).sum())
            if np.isfinite(J) and J < J0:
                mu = max(mu / config.mu_factor, config.mu_min)
                info.update(cost_after=J, alpha=alpha, not_pd=not_pd, rollouts=rollouts, mu=mu)
                return clamp_saturated(cand, traj.U, task.action_low, task.action_high), mu, info
        mu = max(mu * config.mu_factor, config.mu_min, 1e-12)
    info.update(cost_after=J0, not_pd=not_pd, rollouts=rollouts, mu=config.mu_max)
    return controller, config.mu_max, info


class ILQG(ControllerAlgorithm):
    """Runner adapter for iLQG with the true dynamics (needs ``task.linearize_step``)."""

    name = "ilqg"
    config_field = "ilqg"
    state_class = ILQGState

    @staticmethod
    def default_samples(config) -> int:
        """One rollout per iteration: the (nearly noiseless) nominal trajectory."""
        return 1

    def _nominal(self, c: LinearGaussianController) -> LinearGaussianController:
        var = self.config.action_var * np.eye(c.dU)
        return LinearGaussianController(c.K, c.k, np.tile(var, (c.T, 1, 1)))

    def init_state(self, initial_controllers, seed):
        if not initial_controllers:
            raise ValueError("controllers: need one initial controller per condition, got none")
        if type(self.task).linearize_step is Task.linearize_step:
            linearize(self.task, initial_controllers[0], 0, self.config.fd_eps)  # raises the clear error
        ctrls = [self._nominal(c) for c in initial_controllers]
        return ILQGState(0, 0, 0, ctrls, [float(self.config.mu_init)] * len(ctrls), [None] * len(ctrls))

    def iteration(self, state: ILQGState, batches: list[SampleBatch], extra=None):
        self.check_batches(state, batches, extra)
        new, mus, infos = [], [], []
        for c, (ctrl, mu) in enumerate(zip(state.controllers, state.mu)):
            cost = self.task.cost_for(c)
            cand, mu, info = ilqg_step(self.task, cost, ctrl, c, mu, self.config)
            new.append(self._nominal(cand))
            mus.append(float(mu))
            infos.append(info)
        n = sum(b.N for b in batches)
        used = sum(i["rollouts"] for i in infos)
        costs = [self.task.cost_for(b.condition).evaluate(b.X, b.U).sum(axis=1) for b in batches]
        metrics = {"iteration": state.iteration, "samples": state.samples + n,
                   "distance": float(np.mean([i["distance"] for i in infos])),
                   "cost": float(np.mean([i["cost_before"] for i in infos])),
                   "distance_sampled": float(np.mean(np.concatenate([b.distance for b in batches]))),
                   "cost_sampled": float(np.concatenate(costs).mean()), "rollouts": state.rollouts + used + n,
                   "mu": float(np.mean(mus)), "alpha": float(np.mean([i["alpha"] for i in infos])),
                   "not_pd": int(sum(i["not_pd"] for i in infos))}
        return replace(state, iteration=state.iteration + 1, samples=state.samples + n,
                       rollouts=state.rollouts + used + n, controllers=new, mu=mus,
                       prev_controllers=list(state.controllers)), metrics
