"""PILCO (Deisenroth & Rasmussen 2011): per condition, GP dynamics fitted to all its transitions,
the state distribution propagated by moment matching, and L-BFGS on the expected saturating cost
over the controller (numerics in :mod:`gpskit.algorithms.pilco.gp`; docs/comparison.md, "PILCO,
simplifications against the original")."""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace

import numpy as np

from gpskit._arrays import stored_as
from gpskit.algorithms.base import ControllerAlgorithm, Counters
from gpskit._checks import check_ints
from gpskit.algorithms.episodic import batch_metrics, check_number
from gpskit.sampling import SampleBatch
from gpskit.types import LinearGaussianController


@dataclass(frozen=True, eq=False)
class GPHyper:
    """Hyperparameters of E independent GPs in standardised coordinates: log length-scales
    [E, D], log signal std [E], log noise std [E]."""

    log_ell: np.ndarray
    log_sf: np.ndarray
    log_sn: np.ndarray


@dataclass(frozen=True)
class PILCOConfig:
    """Settings of PILCO (GP dynamics, moment matching, policy gradients by autodiff)."""

    inducing: int = 50
    """Inducing inputs of the sparse GP (drawn from the data); the full GP below that many points."""
    max_data: int = 3000
    """Most transitions the sparse GP is conditioned on (a random subset; the newest batch always)."""
    hyp_points: int = 300
    """Transitions (a random subset) whose exact evidence the hyperparameters maximise."""
    hyp_iterations: int = 50
    """L-BFGS iterations of the evidence maximisation per PILCO iteration (warm-started)."""
    policy_iterations: int = 20
    """L-BFGS iterations of the policy optimisation per PILCO iteration."""
    cost_width: float = 1.0
    """Width w of the saturating cost 1 − exp(−d²/(2w²)) on the target points (0.25 saturates on
    the peg tasks, whose start is 1.7 from the target: docs/comparison.md)."""
    action_weight: float = 0.0
    """Weight of ½|u|² added to the saturating cost."""
    action_var: float = 0.0
    """Exploration variance per action dimension of the sampled controller (0: keep the initial
    controller's covariance)."""

    def __post_init__(self):
        check_ints(self, (("inducing", 1), ("max_data", 1), ("hyp_points", 2), ("hyp_iterations", 0),
                          ("policy_iterations", 1)))
        check_number(self, "cost_width", lo=0.0, strict=True)
        check_number(self, "action_weight", "action_var", lo=0.0)


@dataclass(eq=False)
class PILCOState(Counters):
    controllers: list[LinearGaussianController] = field(metadata=stored_as("cond{}/controller"))
    prev_controllers: list[LinearGaussianController | None] = field(metadata=stored_as("cond{}/prev_controller"))
    data_X: list[np.ndarray | None] = field(metadata=stored_as("cond{}/X"))     # per condition [n_rollouts, T, dX]
    data_U: list[np.ndarray | None] = field(metadata=stored_as("cond{}/U"))
    hyper: list[GPHyper | None] = field(metadata=stored_as("cond{}/hyper"))


def transitions(X: np.ndarray, U: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """GP inputs [x_t, u_t] and targets x_{t+1} − x_t of rollouts X [N, T, dX], U [N, T, dU]."""
    Zin = np.concatenate([X[:, :-1], U[:, :-1]], axis=-1).reshape(-1, X.shape[2] + U.shape[2])
    Y = (X[:, 1:] - X[:, :-1]).reshape(-1, X.shape[2])
    return Zin, Y


class PILCO(ControllerAlgorithm):
    """Runner adapter for PILCO on time-varying linear-Gaussian controllers."""

    name = "pilco"
    config_field = "pilco"
    state_class = PILCOState

    def init_state(self, initial_controllers, seed):
        if not initial_controllers:
            raise ValueError("controllers: need one initial controller per condition, got none")
        ctrls = [self._with_noise(c) for c in initial_controllers]
        n = len(ctrls)
        return PILCOState(0, 0, int(seed), ctrls, [None] * n, [None] * n, [None] * n, [None] * n)

    def _with_noise(self, c: LinearGaussianController) -> LinearGaussianController:
        if self.config.action_var <= 0:
            return c
        return LinearGaussianController(c.K, c.k, np.tile(self.config.action_var * np.eye(c.dU), (c.T, 1, 1)))

    def iteration(self, state: PILCOState, batches: list[SampleBatch], extra=None):
        self.check_batches(state, batches, extra)
        from gpskit.algorithms.pilco.gp import fit_model, optimise_policy, saturating_cost_for

        cfg = self.config
        new, hypers, dX_list, dU_list, infos, totals = [], [], [], [], [], []
        for c, (ctrl, batch) in enumerate(zip(state.controllers, batches)):
            X = batch.X if state.data_X[c] is None else np.concatenate([state.data_X[c], batch.X])
            U = batch.U if state.data_U[c] is None else np.concatenate([state.data_U[c], batch.U])
            dX_list.append(X)
            dU_list.append(U)
            task_cost = self.task.cost_for(batch.condition)
            totals.append(task_cost.evaluate(batch.X, batch.U).sum(axis=1))
            rng = np.random.default_rng(np.random.SeedSequence([state.seed, state.iteration, c, 2]))
            t0 = time.perf_counter()
            gp, hyp, nle = fit_model(X, U, batch.N, cfg, rng, state.hyper[c])
            t1 = time.perf_counter()
            sat = saturating_cost_for(task_cost, cfg.cost_width, cfg.action_weight, T=X.shape[1])
            x0 = X[:, 0]
            x0_cov = np.cov(x0.T, bias=True).reshape(X.shape[2], X.shape[2]) + 1e-8 * np.eye(X.shape[2])
            K, k, before, after = optimise_policy(gp, ctrl, x0.mean(axis=0), x0_cov, sat, cfg.policy_iterations)
            t2 = time.perf_counter()
            new.append(LinearGaussianController(K, k, ctrl.covar))
            hypers.append(hyp)
            infos.append({"gp_nle": nle, "predicted_before": before, "predicted_after": after,
                          "time_gp": t1 - t0, "time_policy": t2 - t1,
                          "actual_saturating": float(sat.value(batch.X, batch.U).sum(axis=1).mean())})
        metrics = batch_metrics(state, batches, totals, infos)
        return replace(state, iteration=state.iteration + 1, samples=metrics["samples"], controllers=new,
                       prev_controllers=list(state.controllers), data_X=dX_list, data_U=dU_list,
                       hyper=hypers), metrics
