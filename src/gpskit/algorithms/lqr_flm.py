"""LQR-FLM: linear-Gaussian controllers improved under fitted time-varying linear dynamics.

One iteration, per condition, on the samples drawn from the current controller:
update the GMM prior with them, fit the dynamics, expand the cost around them, adapt the KL
step from the improvement the previous models predicted against the one the new models
measure, and take the KL-constrained step. Everything is a function of the config, the state
dataclass and the sample batches; nothing here touches a simulator or a file.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field, replace
from typing import Literal

import numpy as np

from gpskit.algorithms.base import (Algorithm, controller_arrays, controller_from, cost_arrays, cost_from,
                                    dynamics_arrays, dynamics_from, scalar)
from gpskit.costs import Cost, quadratic_expansion
from gpskit.dynamics import GMMPrior, fit_dynamics
from gpskit.sampling import SampleBatch
from gpskit.trajopt import EtaSearchError, StepAdaptation, expected_cost, kl_constrained_update
from gpskit.types import LinearGaussianController, LinearGaussianDynamics, QuadraticCost

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class LQRFLMConfig:
    """Settings of LQR-FLM (defaults: the paper's setting as measured in the peg2d study)."""

    kl_step: float = 0.2
    """Base KL bound per time step; the bound is kl_step · T · step_mult."""
    adaptive_step: bool = True
    """Adapt step_mult from predicted against actual improvement (else keep it at 1)."""
    min_step_mult: float = 0.01
    """Lower clip of the step multiplier."""
    max_step_mult: float = 10.0
    """Upper clip of the step multiplier."""
    kl_tolerance: float = 0.1
    """Relative tolerance of the eta search on the KL bound."""
    init_eta: float = 1.0
    """Where the first eta search starts (later ones start from the previous eta)."""
    regularization: float = 1e-6
    """Ridge added to the [x, u] block when fitting dynamics."""
    prior: Literal["gmm", "none"] = "gmm"
    """Dynamics prior: a Gaussian mixture over recent transitions, or none."""
    prior_max_clusters: int = 8
    """Most mixture components of the GMM prior."""
    prior_min_points: int = 40
    """Fewest transitions per mixture component."""
    prior_max_trajectories: int = 20
    """Trajectories kept in the prior's buffer (newest first)."""
    prior_strength: float = 1.0
    """Strength of the normal-inverse-Wishart prior."""
    action_limits: bool = False
    """Control-limited step: the backward pass keeps the mean action at the nominal states
    inside the task's action limits (clamped actions get no feedback gain)."""

    def __post_init__(self):
        positive = ("kl_step", "min_step_mult", "max_step_mult", "init_eta", "prior_strength")
        for name in positive:
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and np.isfinite(v) and v > 0):
                raise ValueError(f"{name}: expected a positive number, got {v!r}")
        if self.min_step_mult > self.max_step_mult:
            raise ValueError(f"min_step_mult: must not exceed max_step_mult ({self.max_step_mult}), "
                             f"got {self.min_step_mult}")
        if not 0 < self.kl_tolerance < 1:
            raise ValueError(f"kl_tolerance: expected a number in (0, 1), got {self.kl_tolerance!r}")
        if self.regularization < 0:
            raise ValueError(f"regularization: expected a non-negative number, got {self.regularization!r}")
        if self.prior not in ("gmm", "none"):
            raise ValueError(f"prior: expected one of 'gmm', 'none', got {self.prior!r}")
        for name in ("prior_max_clusters", "prior_min_points", "prior_max_trajectories"):
            v = getattr(self, name)
            if not isinstance(v, (int, np.integer)) or v < 1:
                raise ValueError(f"{name}: expected an integer >= 1, got {v!r}")

    def make_prior(self, seed: int) -> GMMPrior | None:
        if self.prior == "none":
            return None
        return GMMPrior(max_clusters=self.prior_max_clusters, min_points_per_cluster=self.prior_min_points,
                        max_trajectories=self.prior_max_trajectories, strength=self.prior_strength,
                        seed=seed)


@dataclass(frozen=True, eq=False)
class ConditionState:
    """Per-condition state: the controller to sample next and what the last update used."""

    controller: LinearGaussianController
    step_mult: float = 1.0
    eta: float = 1.0
    prev_controller: LinearGaussianController | None = None
    prev_dynamics: LinearGaussianDynamics | None = None
    prev_cost: QuadraticCost | None = None


@dataclass(eq=False)
class LQRFLMState:
    """Algorithm state. ``priors`` are updated in place by :func:`iteration`."""

    iteration: int
    samples: int
    conditions: list[ConditionState]
    priors: list[GMMPrior | None] = field(default_factory=list)


def init_state(config: LQRFLMConfig, controllers: list[LinearGaussianController], seed: int = 0) -> LQRFLMState:
    """Start from one initial controller per condition."""
    if not controllers:
        raise ValueError("controllers: need one initial controller per condition, got none")
    return LQRFLMState(
        iteration=0, samples=0,
        conditions=[ConditionState(c, eta=config.init_eta) for c in controllers],
        priors=[config.make_prior(seed + i) for i in range(len(controllers))],
    )


def update_condition(config: LQRFLMConfig, cs: ConditionState, batch: SampleBatch, cost: Cost,
                     prior: GMMPrior | None, limits=None) -> tuple[ConditionState, dict]:
    """One LQR-FLM step for one condition; returns the new condition state and diagnostics."""
    if config.action_limits and limits is None:
        raise ValueError("limits: action_limits = true needs the task's action limits (low, high)")
    if prior is not None:
        prior.update(batch.X, batch.U)
    dyn = fit_dynamics(batch.X, batch.U, prior=prior, regularization=config.regularization)
    qc = quadratic_expansion(cost, batch.X, batch.U)
    step_mult = cs.step_mult
    if config.adaptive_step and cs.prev_dynamics is not None:
        adapt = StepAdaptation(mult_min=config.min_step_mult, mult_max=config.max_step_mult)
        prev_est = expected_cost(cs.prev_controller, cs.prev_dynamics, cs.prev_cost)
        predicted = expected_cost(cs.controller, cs.prev_dynamics, cs.prev_cost)
        actual = expected_cost(cs.controller, dyn, qc)
        step_mult = adapt.update(step_mult, prev_est, predicted, actual)
    bound = config.kl_step * batch.X.shape[1] * step_mult
    try:
        result = kl_constrained_update(dyn, qc, cs.controller, bound, eta0=cs.eta,
                                       tolerance=config.kl_tolerance,
                                       action_limits=limits if config.action_limits else None)
    except EtaSearchError as err:
        # Keep the controller (a zero step) and shrink the next step; the next batch refits.
        log.warning("condition %d: %s; keeping the current controller and narrowing the step",
                    batch.condition, err)
        step_mult = max(config.min_step_mult, 0.1 * step_mult)
        new = ConditionState(controller=cs.controller, step_mult=step_mult, eta=cs.eta,
                             prev_controller=cs.controller, prev_dynamics=dyn, prev_cost=qc)
        info = {"kl": 0.0, "kl_bound": bound, "eta": cs.eta, "step_mult": step_mult,
                "not_pd": 0, "kl_converged": False, "update_failed": True}
        return new, info
    new = ConditionState(controller=result.controller, step_mult=step_mult, eta=result.eta,
                         prev_controller=cs.controller, prev_dynamics=dyn, prev_cost=qc)
    info = {"kl": result.kl, "kl_bound": bound, "eta": result.eta, "step_mult": step_mult,
            "not_pd": result.not_pd, "kl_converged": result.converged, "update_failed": False}
    return new, info


def iteration(config: LQRFLMConfig, state: LQRFLMState, batches: list[SampleBatch],
              costs: list[Cost], limits=None) -> tuple[LQRFLMState, dict]:
    """Improve every condition's controller from its batch; returns the state and a metrics row.

    ``limits = (low, high)``: the task's action limits, used when ``config.action_limits``.
    The metrics describe the batches (the controllers before this update): ``distance`` and
    ``cost`` are means over all samples, ``samples`` counts real rollouts including these.
    """
    if len(batches) != len(state.conditions) or len(costs) != len(state.conditions):
        raise ValueError(f"batches, costs: expected one per condition ({len(state.conditions)}), "
                         f"got {len(batches)} and {len(costs)}")
    new_conditions, infos = [], []
    for cs, batch, prior, cost in zip(state.conditions, batches, state.priors, costs):
        new, info = update_condition(config, cs, batch, cost, prior, limits)
        new_conditions.append(new)
        infos.append(info)
    n = sum(b.N for b in batches)
    total_cost = np.concatenate([c.evaluate(b.X, b.U).sum(axis=1) for b, c in zip(batches, costs)])
    metrics = {
        "iteration": state.iteration,
        "samples": state.samples + n,
        "distance": float(np.mean(np.concatenate([b.distance for b in batches]))),
        "cost": float(total_cost.mean()),
        "kl": float(np.mean([i["kl"] for i in infos])),
        "kl_bound": float(np.mean([i["kl_bound"] for i in infos])),
        "eta": float(np.mean([i["eta"] for i in infos])),
        "step_mult": float(np.mean([i["step_mult"] for i in infos])),
        "not_pd": int(sum(i["not_pd"] for i in infos)),
        "kl_converged": bool(all(i["kl_converged"] for i in infos)),
        "update_failed": int(sum(i["update_failed"] for i in infos)),
    }
    new_state = replace(state, iteration=state.iteration + 1, samples=state.samples + n,
                        conditions=new_conditions)
    return new_state, metrics


class LQRFLM(Algorithm):
    """Runner adapter for LQR-FLM: samples each condition's linear-Gaussian controller."""

    name = "lqr-flm"
    config_field = "lqr_flm"

    @staticmethod
    def default_samples(config: LQRFLMConfig) -> int:
        """The paper's: 5 with the GMM prior, 20 without."""
        return 5 if config.prior == "gmm" else 20

    def init_state(self, initial_controllers, seed):
        return init_state(self.config, initial_controllers, seed)

    def actors(self, state: LQRFLMState):
        return [cs.controller for cs in state.conditions]

    def previous_actors(self, state: LQRFLMState):
        """The controllers that drew the last batch (None before the first iteration)."""
        if any(cs.prev_controller is None for cs in state.conditions):
            return None
        return [cs.prev_controller for cs in state.conditions]

    def iteration(self, state, batches):
        costs = [self.task.cost_for(b.condition) for b in batches]
        return iteration(self.config, state, batches, costs, (self.task.action_low, self.task.action_high))

    def state_arrays(self, state: LQRFLMState) -> dict:
        out = {"iteration": state.iteration, "samples": state.samples}
        for i, cs in enumerate(state.conditions):
            out[f"cond{i}"] = {
                "controller": controller_arrays(cs.controller), "step_mult": cs.step_mult, "eta": cs.eta,
                "prev_controller": controller_arrays(cs.prev_controller),
                "prev_dynamics": dynamics_arrays(cs.prev_dynamics), "prev_cost": cost_arrays(cs.prev_cost),
            }
        for i, prior in enumerate(state.priors):
            if prior is not None:
                out[f"prior{i}"] = prior.state_dict()
        return out

    def load_state(self, arrays: dict) -> LQRFLMState:
        n = sum(1 for k in arrays if k.startswith("cond"))
        conditions, priors = [], []
        for i in range(n):
            a = arrays[f"cond{i}"]
            conditions.append(ConditionState(
                controller=controller_from(a["controller"]), step_mult=scalar(a["step_mult"]),
                eta=scalar(a["eta"]), prev_controller=controller_from(a.get("prev_controller")),
                prev_dynamics=dynamics_from(a.get("prev_dynamics")), prev_cost=cost_from(a.get("prev_cost"))))
            prior = self.config.make_prior(0)
            if prior is not None and f"prior{i}" in arrays:
                prior.load_state_dict(arrays[f"prior{i}"])
            priors.append(prior)
        return LQRFLMState(int(arrays["iteration"]), int(arrays["samples"]), conditions, priors)
