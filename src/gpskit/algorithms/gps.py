"""Guided policy search under unknown dynamics (Levine & Abbeel 2014, Section 4): per iteration a
trajectory step against the policy linearised around the samples, a policy step weighted by the
multipliers lambda, and a dual step on lambda (docs/gps.md, "GPS", gives the equations). The
trajectory step sees the state x, the policy the observation o = x[observation_index]."""

from __future__ import annotations

import logging
import typing
from dataclasses import dataclass, field

import numpy as np

from gpskit._arrays import stored_as
from gpskit._checks import check_ints, check_nonnegative, check_positive
from gpskit.algorithms.base import Counters, StepCondition, inline
from gpskit.algorithms.policy_algorithm import (PolicyAlgorithm, PolicyAlgorithmConfig,  # noqa: F401
                                                PolicyFitConfig, check_policy_for, policy_spec,
                                                policy_trajectory_kl, policy_training_set, torch_seed,
                                                train_policy, with_extra)
from gpskit.dynamics import GMMPrior
from gpskit.sampling import SampleBatch
from gpskit.trajopt import EtaSearchError, KLUpdate, TrajectoryStepConfig, adapt_step_mult, trajectory_step

if typing.TYPE_CHECKING:  # torch is imported only when a policy is built
    from gpskit.policies import GaussianPolicy

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class GPSConfig(PolicyAlgorithmConfig):
    """Settings of guided policy search (trajectory step as LQR-FLM, plus the policy and the dual)."""

    step: TrajectoryStepConfig = inline(lambda: TrajectoryStepConfig(exploration_decay=1.0, solved_shrink=1.0,
                                                                     solved_max_step_mult=1e6, cost_hessian="exact"))
    """The trajectory step (its KL bound to the previous controller; no exploration decay and no
    solved rule: on the hole tasks they cost the policy its held-out holes, see docs/algorithms.md;
    the cost's exact Hessian, with which the hole tasks' policies were measured)."""
    init_lambda: float = 1.0
    """Initial Lagrange multiplier lambda_t of every condition and step (chosen on hole2d)."""
    lambda_step: float = 2.0
    """Dual gradient step: lambda_t += lambda_step · (KL_t − kl_target) (chosen on hole2d)."""
    kl_target: float = 0.0
    """KL per step at which lambda_t stops growing (0: the exact constraint pi = p)."""
    lambda_min: float = 1e-6
    """Lower clip of lambda_t."""
    lambda_max: float = 1e4
    """Upper clip of lambda_t."""
    inner_iterations: int = 1
    """Trajectory/policy/dual rounds per iteration on the same samples."""

    def __post_init__(self):
        super().__post_init__()
        check_positive(self, ("init_lambda", "lambda_step", "lambda_min", "lambda_max"))
        check_nonnegative(self, ("kl_target",))
        if not self.lambda_min <= self.init_lambda <= self.lambda_max:
            raise ValueError(f"init_lambda: expected a value in [lambda_min, lambda_max] = "
                             f"[{self.lambda_min}, {self.lambda_max}], got {self.init_lambda}")
        check_ints(self, (("inner_iterations", 1),))


def guided_step(step: TrajectoryStepConfig, dynamics, cost, prev_controller, policy_lin, lam, step_mult: float,
                eta: float, limits=None, shrink: bool = False) -> KLUpdate:
    """GPS's trajectory step (:func:`gpskit.trajopt.trajectory_step` with the policy term). Where no
    eta meets the bound, ``prev_controller`` (the limit eta -> inf) is kept unshrunk, with a warning,
    and ``eta`` handed on so that the next search starts where this one did."""
    try:
        return trajectory_step(step, dynamics, cost, prev_controller, step_mult, eta, (policy_lin, lam), limits,
                               shrink=shrink)
    except EtaSearchError as err:
        message = f"GPS trajectory step: {err}; keeping the previous controller"
        log.warning(message)
        return KLUpdate(prev_controller, float(eta), 0.0, err.kl_bound, False, err.not_pd, err.evaluations, message)


def dual_update(lam, kl, step: float, target: float = 0.0, lo: float = 1e-6, hi: float = 1e4) -> np.ndarray:
    """One dual gradient-ascent step: ``clip(lam + step · (kl − target), lo, hi)`` (elementwise)."""
    return np.clip(np.asarray(lam, dtype=np.float64) + step * (np.asarray(kl, dtype=np.float64) - target), lo, hi)


@dataclass(frozen=True, eq=False)
class GPSCondition(StepCondition):
    """Per-condition state: the trajectory step's and the Lagrange multipliers lambda [T]."""

    lam: np.ndarray = field(kw_only=True)


@dataclass(eq=False)
class GPSState(Counters):
    """Algorithm state; ``priors`` and ``policy`` are updated in place by :meth:`GPS.iteration`."""

    conditions: list[GPSCondition] = field(metadata=stored_as("cond{}"))
    policy: GaussianPolicy
    priors: list[GMMPrior | None] = field(default_factory=list, metadata=stored_as("prior{}"))


class GPS(PolicyAlgorithm):
    """Guided policy search with per-step Lagrange multipliers (docs/gps.md)."""

    name = "gps"
    config_field = "gps"
    state_class = GPSState

    def new_condition(self, controller):
        lam = np.full(controller.T, self.config.init_lambda)
        return GPSCondition(controller, eta=self.config.step.init_eta, lam=lam)

    def iteration(self, state: GPSState, batches: list[SampleBatch], extra: list[SampleBatch] | None = None):
        from gpskit.policies import linearize_policy

        cfg, policy = self.config, state.policy
        costs, dyns, qcs = self.fit_models(state, batches, extra)
        mults = [cfg.step.solved_step_mult(adapt_step_mult(cfg.step, cs.step_mult, (cs.prev_dynamics, cs.prev_cost),
                                                           (dyn, qc), cs.prev_controller, cs.controller), b.success_share)
                 for cs, b, dyn, qc in zip(state.conditions, batches, dyns, qcs)]
        shrinks = [cfg.step.shrinks(b.solved, cs.solved_shrinks) for cs, b in zip(state.conditions, batches)]
        self.catch_up(state, batches)
        lams = [cs.lam.copy() for cs in state.conditions]
        etas = [cs.eta for cs in state.conditions]
        before = self.policy_kls(state, [cs.controller for cs in state.conditions], batches)
        points = with_extra(batches, extra)
        for r in range(cfg.inner_iterations):
            # 1. trajectory step against the policy linearised around the samples
            updates = []
            for i, (cs, b) in enumerate(zip(state.conditions, batches)):
                lin = linearize_policy(policy, b.X, b.O, self.obs_index)
                updates.append(guided_step(cfg.step, dyns[i], qcs[i], cs.controller, lin, lams[i], mults[i],
                                           etas[i], (self.task.action_low, self.task.action_high), shrinks[i]))
                etas[i] = updates[-1].eta
            new = [u.controller for u in updates]
            # 2. policy step, weighted by lambda
            fit = train_policy(cfg.policy, policy, points, new, lams, torch_seed(state.seed, state.iteration, r, 2),
                               self.limits())
            # 3. dual step
            kls = self.policy_kls(state, new, batches)
            lams = [dual_update(l, d, cfg.lambda_step, cfg.kl_target, cfg.lambda_min, cfg.lambda_max)
                    for l, d in zip(lams, kls)]
        # A step that kept the previous controller (no eta met the bound) did not shrink it.
        conds = [GPSCondition(u.controller, mults[i], u.eta, cs.controller, dyns[i], qcs[i],
                              cs.solved_shrinks + int(shrinks[i] and u.controller is not cs.controller), lam=lams[i])
                 for i, (cs, u) in enumerate(zip(state.conditions, updates))]
        return self.next_state(state, conds, batches, costs, extra, updates, before, kls, fit,
                               **{"lambda": float(np.mean([l.mean() for l in lams]))})


__all__ = ["GPS", "GPSConfig", "PolicyFitConfig", "GPSState", "GPSCondition", "PolicyAlgorithm", "guided_step",
           "policy_trajectory_kl", "dual_update", "policy_spec",
           "check_policy_for", "train_policy", "policy_training_set", "torch_seed"]
