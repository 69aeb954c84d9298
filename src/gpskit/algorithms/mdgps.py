"""Mirror-descent guided policy search (Montgomery & Levine 2016) on samples of the local controllers:
per iteration the dynamics fits, the policy's linearisation, a C-step bounded by the KL to it and
an S-step fitting the policy to the new controllers (docs/gps.md, "MDGPS")."""

from __future__ import annotations

import logging
import typing
from dataclasses import dataclass, field, replace
from typing import Literal

import numpy as np

from gpskit._arrays import stored_as
from gpskit._checks import check_ints, check_literal, check_positive
from gpskit.algorithms.base import Counters, StepCondition, inline
from gpskit.algorithms.policy_algorithm import (PolicyAlgorithm, PolicyAlgorithmConfig, _States, torch_seed,
                                                train_policy, with_extra)
from gpskit.dynamics import GMMPrior
from gpskit.sampling import SampleBatch
from gpskit.trajopt import EtaSearchError, KLUpdate, TrajectoryStepConfig, adapt_step_mult, trajectory_step
from gpskit.types import LinearGaussianController

if typing.TYPE_CHECKING:
    from gpskit.policies import GaussianPolicy, PolicyPrior

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class MDGPSConfig(PolicyAlgorithmConfig):
    """Settings of mirror-descent GPS (C-step as LQR-FLM but against the linearised policy)."""

    step: TrajectoryStepConfig = inline(lambda: TrajectoryStepConfig(max_step_mult=2.0, exploration_decay=1.0,
                                                                     solved_shrink=1.0, cost_hessian="exact"))
    """The C-step (its KL bound to the linearised policy; max_step_mult 2: larger C-steps let
    the controllers go where the policy has no data; no exploration decay and no solved shrink:
    on hole2d they cost the policy its held-out holes, while the solved step bound helps it; the
    cost's exact Hessian, with which the hole tasks' policies were measured; see
    docs/algorithms.md)."""
    linearization: Literal["gmm", "jacobian"] = "gmm"
    """Policy linearisation: regression on the samples with a GMM prior, or the policy's Jacobians."""
    policy_prior_max_clusters: int = 20
    """Most mixture components of the policy-linearisation prior."""
    policy_prior_min_points: int = 40
    """Fewest (x, u) points per component of the policy-linearisation prior."""
    policy_prior_max_trajectories: int = 40
    """Trajectories (of all conditions) kept in the policy-linearisation prior's buffer."""
    policy_prior_strength: float = 1.0
    """Strength of the normal-inverse-Wishart policy-linearisation prior."""
    augment: int = 0
    """Perturbed copies of each S-step state (observed entries only, each perturbed by
    ``augment_scale`` times its spread over the condition's rollouts at that step), labelled by
    the controllers: teaches the policy the controllers' feedback gains, not only their means."""
    augment_scale: float = 1.0
    """Size of the S-step's state perturbations, in units of the per-step spread of the samples."""

    def __post_init__(self):
        super().__post_init__()
        check_literal(self, "linearization")
        check_ints(self, (("augment", 0), ("policy_prior_max_clusters", 1), ("policy_prior_min_points", 1),
                          ("policy_prior_max_trajectories", 1)))
        check_positive(self, ("policy_prior_strength", "augment_scale"))

    def make_policy_prior(self, seed: int) -> "PolicyPrior | None":
        if self.linearization != "gmm":
            return None
        from gpskit.policies import PolicyPrior

        return PolicyPrior(max_clusters=self.policy_prior_max_clusters,
                           min_points_per_cluster=self.policy_prior_min_points,
                           max_trajectories=self.policy_prior_max_trajectories,
                           strength=self.policy_prior_strength, seed=seed)


@dataclass(frozen=True, eq=False)
class MDGPSCondition(StepCondition):
    """Per-condition state: the trajectory step's, and the policy linearisation of the last C-step."""

    prev_policy_lin: LinearGaussianController | None = None


@dataclass(eq=False)
class MDGPSState(Counters):
    """Algorithm state; ``priors``, ``policy_prior`` and ``policy`` are updated in place."""

    conditions: list[MDGPSCondition] = field(metadata=stored_as("cond{}"))
    policy: "GaussianPolicy"
    priors: list[GMMPrior | None] = field(default_factory=list, metadata=stored_as("prior{}"))
    policy_prior: "PolicyPrior | None" = None


class MDGPS(PolicyAlgorithm):
    """Mirror-descent guided policy search (docs/gps.md)."""

    name = "mdgps"
    config_field = "mdgps"
    state_class = MDGPSState

    #: Whether the one-rollout warning of ``augment`` has been given.
    _warned_one_rollout = False

    def new_condition(self, controller):
        return MDGPSCondition(controller, eta=self.config.step.init_eta)

    def init_state(self, initial_controllers, seed):
        state = super().init_state(initial_controllers, seed)
        return replace(state, policy_prior=self.config.make_policy_prior(seed))

    def linearize(self, state: MDGPSState, batches) -> list[LinearGaussianController]:
        """The policy's linear-Gaussian approximation around each condition's samples."""
        from gpskit.policies import fit_policy_linearization, linearize_policy

        policy = state.policy
        if self.config.linearization == "jacobian":
            return [linearize_policy(policy, b.X, b.O, self.obs_index) for b in batches]
        means = [policy.mean(b.O) for b in batches]
        state.policy_prior.update(np.concatenate([b.X for b in batches]), np.concatenate(means))
        return [fit_policy_linearization(b.X, m, policy.covariance, prior=state.policy_prior,
                                         regularization=self.config.dynamics.regularization)
                for b, m in zip(batches, means)]

    def _augment(self, pts: _States, rng: np.random.Generator) -> _States:
        from gpskit.policies import perturbed_states

        if pts.X.shape[0] < 2 and not self._warned_one_rollout:
            self._warned_one_rollout = True
            log.warning("augment: a condition has one rollout, so its states have no spread to perturb by; "
                        "its copies are duplicates (use --samples 2 or more)")
        X = perturbed_states(pts.X, self.obs_index, self.config.augment, self.config.augment_scale, rng)
        return _States(X, X[..., self.obs_index])

    def iteration(self, state: MDGPSState, batches: list[SampleBatch], extra: list[SampleBatch] | None = None):
        cfg = self.config
        costs, dyns, qcs = self.fit_models(state, batches, extra)
        self.catch_up(state, batches)
        lins = self.linearize(state, batches)
        # C-step: each controller as good as it can be within the KL bound of the linearised policy
        updates, conds = [], []
        for cs, b, dyn, qc, lin in zip(state.conditions, batches, dyns, qcs, lins):
            mult = cfg.step.solved_step_mult(adapt_step_mult(cfg.step, cs.step_mult, (cs.prev_dynamics, cs.prev_cost),
                                                             (dyn, qc), cs.prev_policy_lin, cs.controller, measured=lin),
                                             b.success_share)
            shrink = cfg.step.shrinks(b.solved, cs.solved_shrinks)
            try:
                upd = trajectory_step(cfg.step, dyn, qc, lin, mult, cs.eta,
                                      limits=(self.task.action_low, self.task.action_high), shrink=shrink)
            except EtaSearchError as err:
                # Even the largest eta moves too far (stiff fitted contact dynamics): take the limit
                # eta -> inf, the linearised policy itself.
                log.warning("condition %d: %s; using the linearised policy as the controller", b.condition, err)
                upd, shrink = KLUpdate(lin, cs.eta, 0.0, err.kl_bound, False, 0, 0, str(err)), False
            updates.append(upd)
            conds.append(MDGPSCondition(upd.controller, mult, upd.eta, cs.controller, dyn, qc,
                                        cs.solved_shrinks + int(shrink), prev_policy_lin=lin))
        new = [u.controller for u in updates]
        before = self.policy_kls(state, new, batches)
        # S-step: the policy fitted to the new controllers on the samples' observations
        points = with_extra(batches, extra)
        if cfg.augment:
            rng = np.random.default_rng(torch_seed(state.seed, state.iteration, 0, 3))
            points = [self._augment(p, rng) for p in points]
        fit = train_policy(cfg.policy, state.policy, points, new, None, torch_seed(state.seed, state.iteration, 0, 2),
                           self.limits())
        after = self.policy_kls(state, new, batches)
        return self.next_state(state, conds, batches, costs, extra, updates, before, after, fit)

    def state_loaders(self) -> dict:
        return {**super().state_loaders(), "policy_prior": self._load_policy_prior}

    def _load_policy_prior(self, arrays) -> "PolicyPrior":
        from gpskit.policies import PolicyPrior

        return PolicyPrior().load_state_dict(arrays)


__all__ = ["MDGPS", "MDGPSConfig", "MDGPSState", "MDGPSCondition"]
