"""Guided policy search under unknown dynamics (Levine & Abbeel 2014, Section 4).

The problem ``min_{theta, p} Σ_i E_{p_i}[l_i]  s.t.  p_i(u_t|x_t) = pi_theta(u_t|o_t)`` is
relaxed into a Lagrangian with one multiplier lambda_{i,t} per condition i and time step t on the
divergence between the policy and the local trajectory distribution, and solved by alternating,
once per iteration (or ``inner_iterations`` times on the same samples):

1. **Trajectory step** for each condition, on dynamics fitted to its samples (GMM prior as in
   LQR-FLM)::

       min_p  Σ_t E_p[l_t] + lambda_t E_{p(x_t)}[KL(p(u|x_t) ‖ pī_t(u|x_t))]
       s.t.   Σ_t E_{p(x_t)}[KL(p(u|x_t) ‖ p_prev(u|x_t))] ≤ epsilon

   where ``pī`` is the policy linearised around the samples (:func:`linearize_policy`) and
   ``p_prev`` the controller that drew them. With the step multiplier eta the Lagrangian is
   ``Σ_t E_p[l_t − lambda_t log pī_t − eta log p_prev] − (lambda_t + eta) H(p_t)``: a maximum-
   entropy LQR with a time-varying entropy weight w_t = lambda_t + eta, whose gains are the usual
   ones for that cost and whose covariance is ``w_t Q_uu⁻¹``. eta is found by a bracketing search
   on log eta so that the KL to p_prev meets epsilon = kl_step · T · step_mult (as LQR-FLM,
   including the adaptive step multiplier).
2. **Policy step**: supervised learning of the policy on every condition's sample observations,
   the targets being the new controllers' mean actions at the sample states, each point weighted
   by lambda_{i,t} times the controller's precision covar_t⁻¹ (:func:`gpskit.policies.fit_policy`;
   this minimises Σ lambda_t E[KL(pi ‖ p)]; the policy covariance comes out in closed form).
3. **Dual step**: lambda_{i,t} ← clip(lambda_{i,t} + lambda_step · (D_{i,t} − kl_target)) with
   D_{i,t} = E_{x_t}[KL(pi(u|o_t) ‖ p_i(u|x_t))] estimated on the samples: gradient ascent on the
   dual, so the multipliers grow where policy and trajectory still disagree.

The trajectory optimiser sees the full state x; the policy sees the task's observation
o = x[observation_index] (all of x unless the task says otherwise; the hole tasks drop the hole).
The runner samples the local controllers; :meth:`GPS.policy` is what evaluation runs (on
observations).
"""

from __future__ import annotations

import logging
import typing
from dataclasses import dataclass, field, replace
from typing import Literal

import numpy as np

from gpskit._checks import check_ints, check_literal, check_positive
from gpskit._arrays import stored_as
from gpskit.algorithms.base import Algorithm, StepCondition, inline
from gpskit.costs import quadratic_expansion
from gpskit.dynamics import DynamicsConfig, GMMPrior, fit_dynamics
from gpskit.sampling import SampleBatch
from gpskit.trajopt import EtaSearchError, KLUpdate, TrajectoryStepConfig, adapt_step_mult, trajectory_step
from gpskit.types import LinearGaussianController

if typing.TYPE_CHECKING:  # torch is imported only when a policy is built
    from gpskit.policies import GaussianPolicy, PolicySpec

log = logging.getLogger(__name__)


# ----------------------------------------------------------------------------- config

@dataclass(frozen=True)
class PolicyFitConfig:
    """The policy network and its supervised fit (GPS's policy step, MDGPS's S-step)."""

    hidden_layers: int = 1
    """Hidden layers of the policy's mean network (0: a linear policy)."""
    hidden_units: int = 40
    """Units per hidden layer."""
    activation: Literal["softplus", "relu", "tanh"] = "softplus"
    """Nonlinearity of the hidden layers (the paper: soft-plus)."""
    epochs: int = 100
    """Passes over the training points per policy step."""
    batch_size: int = 256
    """Minibatch size of the policy step."""
    lr: float = 1e-3
    """Adam step size of the policy step."""
    weight_decay: float = 0.0
    """L2 weight decay of the policy step."""
    init_var: float = 1.0
    """Initial policy covariance (times I), before the first fit sets it."""

    def __post_init__(self):
        check_positive(self, ("lr", "init_var"))
        if self.weight_decay < 0:
            raise ValueError(f"weight_decay: expected a non-negative number, got {self.weight_decay!r}")
        check_literal(self, "activation")
        check_ints(self, (("hidden_layers", 0), ("hidden_units", 1), ("epochs", 1), ("batch_size", 1)))


@dataclass(frozen=True)
class GPSConfig:
    """Settings of guided policy search (trajectory step as LQR-FLM, plus the policy and the dual)."""

    step: TrajectoryStepConfig = inline(lambda: TrajectoryStepConfig(exploration_decay=1.0))
    """The trajectory step (its KL bound to the previous controller; no exploration decay: on
    hole3d it cost the policy its held-out holes, see docs/algorithms.md)."""
    dynamics: DynamicsConfig = inline(DynamicsConfig)
    """The dynamics fit and its prior."""
    policy: PolicyFitConfig = inline(PolicyFitConfig)
    """The policy and its fit."""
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
    clip_targets: bool = True
    """Clip the controllers' mean actions to the action limits when training the policy on them
    and when measuring the policy-trajectory KL."""
    sample_policy: bool = False
    """Sample the policy (on observations) instead of the local controllers after the first iteration."""
    policy_samples: int = 0
    """Rollouts of the policy (on observations) per condition per iteration besides the
    controllers', from the second iteration on (DAgger-style): the policy step also trains on the
    states they visit, labelled by the condition's new local controller (weighted by its lambda
    like the controllers' own states), and the dynamics prior sees their transitions. They count
    as real samples."""

    def __post_init__(self):
        check_ints(self, (("policy_samples", 0),))
        if self.sample_policy and self.policy_samples:
            raise ValueError(f"policy_samples: must be 0 with sample_policy = true (the policy is then "
                             f"sampled already), got {self.policy_samples}")
        check_positive(self, ("init_lambda", "lambda_step", "lambda_min", "lambda_max"))
        if self.kl_target < 0:
            raise ValueError(f"kl_target: expected a non-negative number, got {self.kl_target!r}")
        if not self.lambda_min <= self.init_lambda <= self.lambda_max:
            raise ValueError(f"init_lambda: expected a value in [lambda_min, lambda_max] = "
                             f"[{self.lambda_min}, {self.lambda_max}], got {self.init_lambda}")
        check_ints(self, (("inner_iterations", 1),))


# ----------------------------------------------------------------------------- task helpers

def policy_spec(cfg: PolicyFitConfig, task) -> "PolicySpec":
    from gpskit.policies import PolicySpec

    return PolicySpec(dO=task.dO, dU=task.dU, hidden_layers=cfg.hidden_layers, hidden_units=cfg.hidden_units,
                      activation=cfg.activation, obs_names=tuple(task.observation_names), task=task.name)


def check_policy_for(policy: GaussianPolicy, cfg: PolicyFitConfig, task) -> None:
    """Refuse a policy whose architecture, observation layout or task does not fit ``cfg``/``task``."""
    from gpskit.policies import check_layout

    spec = policy.spec
    check_layout(spec, task.observation_names, task.name)
    want = policy_spec(cfg, task)
    for name in ("dU", "hidden_layers", "hidden_units", "activation"):
        if getattr(spec, name) != getattr(want, name):
            raise ValueError(f"policy: {name} is {getattr(spec, name)!r} in the checkpoint but "
                             f"{getattr(want, name)!r} in the config")


def torch_seed(seed: int, *keys: int) -> int:
    """A torch seed for one policy fit, from the run seed and (iteration, round, ...)."""
    return int(np.random.SeedSequence([int(seed), *map(int, keys)]).generate_state(1, dtype=np.uint64)[0] >> 1)


# ----------------------------------------------------------------------------- the math

def guided_step(step: TrajectoryStepConfig, dynamics, cost, prev_controller, policy_lin, lam, step_mult: float,
                eta: float, limits=None) -> KLUpdate:
    """GPS's trajectory step (:func:`gpskit.trajopt.trajectory_step` with the policy term).

    Where no eta meets the bound (fitted dynamics so stiff that even eta = 1e16 moves too far),
    the previous controller (the limit eta -> inf, KL 0) is kept with a warning, and ``eta`` is
    handed on so that the next search starts where this one did."""
    try:
        return trajectory_step(step, dynamics, cost, prev_controller, step_mult, eta, (policy_lin, lam), limits)
    except EtaSearchError as err:
        message = f"GPS trajectory step: {err}; keeping the previous controller"
        log.warning(message)
        return KLUpdate(prev_controller, float(eta), 0.0, err.kl_bound, False, err.not_pd, err.evaluations, message)


def policy_trajectory_kl(policy: GaussianPolicy, controller: LinearGaussianController, X, O,
                         limits=None) -> np.ndarray:
    """D_t = mean over samples of KL(pi(u|o_it) ‖ p(u|x_it)) for X [N, T, dX], O [N, T, dO]; returns [T].

    ``limits`` = (low, high): the controller's means are clipped to the action limits first (as
    the policy's training targets are)."""
    mu = policy.mean(O)                                          # [N, T, dU]
    m = np.einsum("tux,ntx->ntu", controller.K, X) + controller.k
    if limits is not None:
        m = np.clip(m, limits[0], limits[1])
    P = controller.inv_covar                                     # [T, dU, dU]
    d = m - mu
    maha = np.einsum("ntu,tuv,ntv->nt", d, P, d).mean(axis=0)
    trace = np.einsum("tuv,vu->t", P, policy.covariance)
    return 0.5 * (trace + maha - policy.dU + controller.logdet_covar - policy.logdet_covar)


def dual_update(lam, kl, step: float, target: float = 0.0, lo: float = 1e-6, hi: float = 1e4) -> np.ndarray:
    """One dual gradient-ascent step: ``clip(lam + step · (kl − target), lo, hi)`` (elementwise)."""
    return np.clip(np.asarray(lam, dtype=np.float64) + step * (np.asarray(kl, dtype=np.float64) - target), lo, hi)


def policy_training_set(batches, controllers, weights=None, limits=None):
    """Stack observations, teacher means and precisions over conditions: the policy step's data.

    ``weights``: one [T] array per condition (e.g. lambda) or None; ``limits`` = (low, high)
    clips the teacher means to the action limits (what the simulator would execute), so that a
    linear controller's extrapolation at an outlying sample (a mean of ±150 where the motors
    give ±10) cannot dominate the fit. Returns O [M, dO], U [M, dU], P [M, dU, dU], w [M] with
    M = Σ_i N_i T."""
    from gpskit.policies import teacher_targets

    Os, Us, Ps, ws = [], [], [], []
    for i, (b, c) in enumerate(zip(batches, controllers)):
        m, P = teacher_targets(c.K, c.k, c.covar, b.X)
        if limits is not None:
            m = np.clip(m, limits[0], limits[1])
        Os.append(b.O.reshape(-1, b.O.shape[-1]))
        Us.append(m.reshape(-1, m.shape[-1]))
        Ps.append(P.reshape(-1, *P.shape[-2:]))
        w = np.ones(b.X.shape[1]) if weights is None else np.asarray(weights[i], dtype=np.float64)
        ws.append(np.broadcast_to(w, b.X.shape[:2]).reshape(-1))
    return np.concatenate(Os), np.concatenate(Us), np.concatenate(Ps), np.concatenate(ws)


def train_policy(cfg: PolicyFitConfig, policy: GaussianPolicy, batches, controllers, weights, seed: int, limits=None):
    from gpskit.policies import fit_policy

    O, U, P, w = policy_training_set(batches, controllers, weights, limits)
    return fit_policy(policy, O, U, P, w, epochs=cfg.epochs, batch_size=cfg.batch_size, lr=cfg.lr,
                      weight_decay=cfg.weight_decay, seed=seed)


def batch_metrics(state, batches, costs) -> dict:
    n = sum(b.N for b in batches)
    total = np.concatenate([c.evaluate(b.X, b.U).sum(axis=1) for b, c in zip(batches, costs)])
    return {"iteration": state.iteration, "samples": state.samples + n,
            "distance": float(np.mean(np.concatenate([b.distance for b in batches]))),
            "cost": float(total.mean())}


# ----------------------------------------------------------------------------- state

@dataclass(frozen=True, eq=False)
class GPSCondition(StepCondition):
    """Per-condition state: the trajectory step's and the Lagrange multipliers lambda [T]."""

    lam: np.ndarray = field(kw_only=True)


@dataclass(eq=False)
class GPSState:
    """Algorithm state; ``priors`` and ``policy`` are updated in place by :meth:`GPS.iteration`."""

    iteration: int
    samples: int
    seed: int
    conditions: list[GPSCondition] = field(metadata=stored_as("cond{}"))
    policy: GaussianPolicy
    priors: list[GMMPrior | None] = field(default_factory=list, metadata=stored_as("prior{}"))


@dataclass(frozen=True, eq=False)
class _States:
    """States and observations of some rollouts: what the policy step's training set needs of a batch."""

    X: np.ndarray
    O: np.ndarray


def with_extra(batches, extra):
    """Per condition the states and observations of its batch and, if any, its extra rollouts
    (``policy_samples``): the policy step's training points."""
    if extra is None:
        return list(batches)
    return [_States(np.concatenate([b.X, e.X]), np.concatenate([b.O, e.O])) for b, e in zip(batches, extra)]


def update_prior(prior, batch, extra=None) -> None:
    """Add a condition's rollouts (and its extra rollouts, if any) to its dynamics prior."""
    if prior is None:
        return
    if extra is None:
        prior.update(batch.X, batch.U)
    else:
        prior.update(np.concatenate([batch.X, extra.X]), np.concatenate([batch.U, extra.U]))


def add_extra_metrics(row: dict, extra) -> None:
    """Count the extra rollouts as samples and report their mean final distance."""
    if extra is not None:
        row["samples"] += sum(e.N for e in extra)
        row["policy_distance"] = float(np.mean(np.concatenate([e.distance for e in extra])))


class ObservationActor:
    """A policy as an actor on full states: ``act(t, x, noise) = policy.act(t, x[obs_index], noise)``
    (for samplers that hand actors the state)."""

    def __init__(self, policy: GaussianPolicy, obs_index):
        self.policy = policy
        self.obs_index = np.asarray(obs_index, dtype=int)

    def act(self, t: int, x: np.ndarray, noise: np.ndarray | None = None) -> np.ndarray:
        return self.policy.act(t, x[self.obs_index], noise)


class PolicyAlgorithm(Algorithm):
    """An algorithm that trains a policy on observations besides its local controllers.

    ``policy(state)`` is the actor that evaluation runs with ``observe=True``."""

    def policy(self, state) -> GaussianPolicy:
        return state.policy

    def new_policy(self, seed: int) -> GaussianPolicy:
        from gpskit.policies import GaussianPolicy

        cfg = self.config.policy
        return GaussianPolicy(policy_spec(cfg, self.task), seed=seed, init_var=cfg.init_var)

    def check_batches(self, state, batches: list[SampleBatch], name: str = "batches") -> None:
        if len(batches) != len(state.conditions):
            raise ValueError(f"{name}: expected one per condition ({len(state.conditions)}), got {len(batches)}")
        for i, b in enumerate(batches):
            if b.condition != i:
                raise ValueError(f"{name}: expected them in condition order, got condition {b.condition} at "
                                 f"position {i}")
            if b.O.shape[-1] != state.policy.dO:
                raise ValueError(f"{name}, condition {b.condition}: observations of size {b.O.shape[-1]}, the "
                                 f"policy takes {state.policy.dO}")

    def limits(self):
        """Action limits for the policy's targets (None unless ``clip_targets``)."""
        if getattr(self.config, "clip_targets", False):
            return (np.asarray(self.task.action_low, dtype=float), np.asarray(self.task.action_high, dtype=float))
        return None

    def previous_actors(self, state):
        """The local controllers that drew the last batch (None if the policy drew it)."""
        if any(cs.prev_controller is None for cs in state.conditions):
            return None
        if getattr(self.config, "sample_policy", False) and state.iteration > 1:
            return None
        return [cs.prev_controller for cs in state.conditions]

    def actors(self, state):
        """What the runner samples: the local controllers, or (with ``sample_policy``, after the
        first iteration) the policy itself, acting on each state's observation."""
        if getattr(self.config, "sample_policy", False) and state.iteration > 0:
            return [ObservationActor(state.policy, self.obs_index)] * len(state.conditions)
        return [cs.controller for cs in state.conditions]

    def extra_actors(self, state):
        """The policy, ``policy_samples`` rollouts per condition, once it has been fitted."""
        m = getattr(self.config, "policy_samples", 0)
        if m == 0 or state.iteration == 0:
            return None
        return [ObservationActor(state.policy, self.obs_index)] * len(state.conditions), m

    def state_loaders(self) -> dict:
        return {"policy": self._load_policy}

    def _load_policy(self, arrays) -> GaussianPolicy:
        from gpskit.policies import GaussianPolicy

        policy = GaussianPolicy.from_arrays(arrays)
        check_policy_for(policy, self.config.policy, self.task)
        return policy


class GPS(PolicyAlgorithm):
    """Guided policy search with per-step Lagrange multipliers (see the module docstring)."""

    name = "gps"
    config_field = "gps"
    state_class = GPSState

    def __init__(self, config: GPSConfig, task):
        super().__init__(config, task)
        self.obs_index = np.asarray(task.observation_index, dtype=int)

    def init_state(self, initial_controllers, seed):
        if not initial_controllers:
            raise ValueError("controllers: need one initial controller per condition, got none")
        T = initial_controllers[0].T
        conds = [GPSCondition(c, eta=self.config.step.init_eta, lam=np.full(T, self.config.init_lambda))
                 for c in initial_controllers]
        priors = [self.config.dynamics.make_prior(seed + i) for i in range(len(conds))]
        return GPSState(0, 0, int(seed), conds, self.new_policy(seed), priors)

    def iteration(self, state: GPSState, batches: list[SampleBatch], extra: list[SampleBatch] | None = None):
        from gpskit.policies import linearize_policy

        cfg = self.config
        self.check_batches(state, batches)
        if extra is not None:
            self.check_batches(state, extra, "extra")
        costs = [self.task.cost_for(b.condition) for b in batches]
        policy = state.policy
        dyns, qcs, mults = [], [], []
        extra_or_none = extra if extra is not None else [None] * len(batches)
        for cs, b, e, prior, cost in zip(state.conditions, batches, extra_or_none, state.priors, costs):
            update_prior(prior, b, e)
            dyn = fit_dynamics(b.X, b.U, prior=prior, regularization=cfg.dynamics.regularization)
            qc = quadratic_expansion(cost, b.X, b.U)
            mults.append(adapt_step_mult(cfg.step, cs.step_mult, (cs.prev_dynamics, cs.prev_cost), (dyn, qc),
                                         cs.prev_controller, cs.controller))
            dyns.append(dyn), qcs.append(qc)
        sampled = [cs.controller for cs in state.conditions]
        if state.iteration == 0:
            # Catch the fresh policy up with the initial controllers before it guides them.
            train_policy(cfg.policy, policy, batches, sampled, None, torch_seed(state.seed, 0, 0, 1), self.limits())
        lams = [cs.lam.copy() for cs in state.conditions]
        etas = [cs.eta for cs in state.conditions]
        before = [policy_trajectory_kl(policy, c, b.X, b.O, self.limits()) for c, b in zip(sampled, batches)]
        points = with_extra(batches, extra)
        for r in range(cfg.inner_iterations):
            updates = []
            for i, (cs, b) in enumerate(zip(state.conditions, batches)):
                lin = linearize_policy(policy, b.X, b.O, self.obs_index)
                upd = guided_step(cfg.step, dyns[i], qcs[i], cs.controller, lin, lams[i], mults[i], etas[i],
                                  (self.task.action_low, self.task.action_high))
                updates.append(upd)
                etas[i] = upd.eta
            new = [u.controller for u in updates]
            fit = train_policy(cfg.policy, policy, points, new, lams, torch_seed(state.seed, state.iteration, r, 2),
                               self.limits())
            kls = [policy_trajectory_kl(policy, c, b.X, b.O, self.limits()) for c, b in zip(new, batches)]
            lams = [dual_update(l, d, cfg.lambda_step, cfg.kl_target, cfg.lambda_min, cfg.lambda_max)
                    for l, d in zip(lams, kls)]
        conds = [GPSCondition(u.controller, mults[i], u.eta, cs.controller, dyns[i], qcs[i], lam=lams[i])
                 for i, (cs, u) in enumerate(zip(state.conditions, updates))]
        row = batch_metrics(state, batches, costs)
        add_extra_metrics(row, extra)
        row.update({
            "kl": float(np.mean([u.kl for u in updates])),
            "kl_bound": float(np.mean([u.kl_bound for u in updates])),
            "eta": float(np.mean([u.eta for u in updates])), "step_mult": float(np.mean(mults)),
            "not_pd": int(sum(u.not_pd for u in updates)),
            "kl_converged": bool(all(u.converged for u in updates)),
            "policy_kl_before": float(np.mean([d.mean() for d in before])),
            "policy_kl": float(np.mean([d.mean() for d in kls])),
            "lambda": float(np.mean([l.mean() for l in lams])),
            "policy_loss": fit.loss_after,
        })
        return replace(state, iteration=state.iteration + 1, samples=row["samples"], conditions=conds), row


__all__ = ["GPS", "GPSConfig", "PolicyFitConfig", "GPSState", "GPSCondition", "PolicyAlgorithm", "guided_step",
           "policy_trajectory_kl", "dual_update", "policy_spec",
           "check_policy_for", "train_policy", "policy_training_set", "torch_seed"]
