"""What GPS and MDGPS share: the policy and its fit, the per-condition models, the policy's extra
rollouts and the metrics row."""

from __future__ import annotations

import typing
from dataclasses import dataclass, replace
from typing import Literal

import numpy as np

from gpskit._checks import check_ints, check_literal, check_nonnegative, check_positive
from gpskit.algorithms.base import Algorithm, inline
from gpskit.dynamics import DynamicsConfig, fit_dynamics
from gpskit.sampling import SampleBatch
from gpskit.trajopt import TrajectoryStepConfig
from gpskit.types import LinearGaussianController

if typing.TYPE_CHECKING:  # torch is imported only when a policy is built
    from gpskit.policies import GaussianPolicy, PolicySpec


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
        check_nonnegative(self, ("weight_decay",))
        check_literal(self, "activation")
        check_ints(self, (("hidden_layers", 0), ("hidden_units", 1), ("epochs", 1), ("batch_size", 1)))


@dataclass(frozen=True)
class PolicyAlgorithmConfig:
    """The settings GPS and MDGPS share: the step, the dynamics, the policy and its training rollouts."""

    step: TrajectoryStepConfig = inline(TrajectoryStepConfig)
    """The trajectory step."""
    dynamics: DynamicsConfig = inline(DynamicsConfig)
    """The dynamics fit and its prior."""
    policy: PolicyFitConfig = inline(PolicyFitConfig)
    """The policy and its fit."""
    clip_targets: bool = True
    """Clip the controllers' mean actions to the action limits when training the policy on them
    and when measuring the policy-trajectory KL."""
    sample_policy: bool = False
    """Sample the policy (on observations) instead of the local controllers after the first
    iteration (on-policy: the dynamics, the linearisation and the policy step's data all come
    from the policy's own state distribution)."""
    policy_samples: int = 0
    """Rollouts of the policy (on observations) per condition per iteration besides the
    controllers', from the second iteration on (DAgger-style): the policy step also trains on the
    states they visit, labelled by the condition's new local controller (GPS: weighted by its
    lambda like the controllers' own states), and the dynamics prior sees their transitions. They
    count as real samples."""

    def __post_init__(self):
        check_ints(self, (("policy_samples", 0),))
        if self.sample_policy and self.policy_samples:
            raise ValueError(f"policy_samples: must be 0 with sample_policy = true (the policy is then "
                             f"sampled already), got {self.policy_samples}")


# ----------------------------------------------------------------------------- the policy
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


def policy_trajectory_kl(policy: GaussianPolicy, controller: LinearGaussianController, X, O, limits=None) -> np.ndarray:
    """D_t = mean over samples of KL(pi(u|o_it) ‖ p(u|x_it)) for X [N, T, dX], O [N, T, dO]; returns [T].
    ``limits`` = (low, high) clips the controller's means first, as the policy's targets are."""
    mu = policy.mean(O)                                          # [N, T, dU]
    m = np.einsum("tux,ntx->ntu", controller.K, X) + controller.k
    if limits is not None:
        m = np.clip(m, limits[0], limits[1])
    P = controller.inv_covar                                     # [T, dU, dU]
    d = m - mu
    maha = np.einsum("ntu,tuv,ntv->nt", d, P, d).mean(axis=0)
    trace = np.einsum("tuv,vu->t", P, policy.covariance)
    return 0.5 * (trace + maha - policy.dU + controller.logdet_covar - policy.logdet_covar)


def policy_training_set(batches, controllers, weights=None, limits=None):
    """The policy step's data, stacked over conditions: O [M, dO], teacher means U [M, dU], precisions
    P [M, dU, dU] and weights w [M], M = Σ_i N_i T (``weights``: one [T] array per condition, e.g. lambda,
    or None); ``limits`` = (low, high) clips the teacher means to what the simulator would execute
    (docs/gps.md, "The policy step", says why)."""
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


class ObservationActor:
    """A policy as an actor on full states: ``act(t, x, noise) = policy.act(t, x[obs_index], noise)``
    (for samplers that hand actors the state)."""

    def __init__(self, policy: GaussianPolicy, obs_index):
        self.policy = policy
        self.obs_index = np.asarray(obs_index, dtype=int)

    def act(self, t: int, x: np.ndarray, noise: np.ndarray | None = None) -> np.ndarray:
        return self.policy.act(t, x[self.obs_index], noise)


# ----------------------------------------------------------------------------- extra rollouts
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
    if prior is not None:
        rollouts = [batch] if extra is None else [batch, extra]
        prior.update(np.concatenate([r.X for r in rollouts]), np.concatenate([r.U for r in rollouts]))


# ----------------------------------------------------------------------------- the base
class PolicyAlgorithm(Algorithm):
    """An algorithm that trains a policy on observations besides its local controllers: config a
    :class:`PolicyAlgorithmConfig`, state ``iteration``, ``samples``, ``seed``, ``conditions``
    (:class:`~gpskit.algorithms.base.StepCondition`), ``policy``, ``priors``."""

    def __init__(self, config, task):
        super().__init__(config, task)
        self.obs_index = np.asarray(task.observation_index, dtype=int)

    def new_condition(self, controller: LinearGaussianController):
        """A condition's state before the first iteration."""
        raise NotImplementedError

    def init_state(self, initial_controllers, seed):
        if not initial_controllers:
            raise ValueError("controllers: need one initial controller per condition, got none")
        conds = [self.new_condition(c) for c in initial_controllers]
        priors = [self.config.dynamics.make_prior(seed + i) for i in range(len(conds))]
        return self.state_class(0, 0, int(seed), conds, self.new_policy(seed), priors)

    def new_policy(self, seed: int) -> GaussianPolicy:
        from gpskit.policies import GaussianPolicy

        cfg = self.config.policy
        return GaussianPolicy(policy_spec(cfg, self.task), seed=seed, init_var=cfg.init_var)

    def policy(self, state) -> GaussianPolicy:
        """The policy, which evaluation runs on observations (``observe=True``)."""
        return state.policy

    def state_loaders(self) -> dict:
        return {"policy": self._load_policy}

    def _load_policy(self, arrays) -> GaussianPolicy:
        from gpskit.policies import GaussianPolicy

        policy = GaussianPolicy.from_arrays(arrays)
        check_policy_for(policy, self.config.policy, self.task)
        return policy

    def actors(self, state):
        """The local controllers, or (with ``sample_policy``, after the first iteration) the
        policy itself, acting on each state's observation."""
        if self.config.sample_policy and state.iteration > 0:
            return [ObservationActor(state.policy, self.obs_index)] * len(state.conditions)
        return [cs.controller for cs in state.conditions]

    def previous_actors(self, state):
        """The local controllers that drew the last batch (None if the policy drew it)."""
        prev = [cs.prev_controller for cs in state.conditions]
        if any(c is None for c in prev) or (self.config.sample_policy and state.iteration > 1):
            return None
        return prev

    def extra_actors(self, state):
        """The policy, ``policy_samples`` rollouts per condition, once it has been fitted."""
        m = self.config.policy_samples
        if m == 0 or state.iteration == 0:
            return None
        return [ObservationActor(state.policy, self.obs_index)] * len(state.conditions), m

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
        if self.config.clip_targets:
            return (np.asarray(self.task.action_low, dtype=float), np.asarray(self.task.action_high, dtype=float))
        return None

    def fit_models(self, state, batches, extra):
        """Check the batches, add them (and the extra rollouts) to the dynamics priors, fit each
        condition's dynamics and expand its cost: returns (costs, dynamics, cost expansions)."""
        self.check_batches(state, batches)
        if extra is not None:
            self.check_batches(state, extra, "extra")
        costs = [self.task.cost_for(b.condition) for b in batches]
        dyns, qcs = [], []
        for b, e, prior, cost in zip(batches, extra or [None] * len(batches), state.priors, costs):
            update_prior(prior, b, e)
            dyns.append(fit_dynamics(b.X, b.U, prior=prior, regularization=self.config.dynamics.regularization))
            qcs.append(self.config.step.expand(cost, b.X, b.U))
        return costs, dyns, qcs

    def catch_up(self, state, batches) -> None:
        """On the first iteration, fit the fresh policy to the initial controllers before it guides them."""
        if state.iteration == 0:
            train_policy(self.config.policy, state.policy, batches, [cs.controller for cs in state.conditions],
                         None, torch_seed(state.seed, 0, 0, 1), self.limits())

    def policy_kls(self, state, controllers, batches) -> list[np.ndarray]:
        """Per condition the policy's KL to its controller on the batch's samples (:func:`policy_trajectory_kl`)."""
        return [policy_trajectory_kl(state.policy, c, b.X, b.O, self.limits()) for c, b in zip(controllers, batches)]

    def next_state(self, state, conditions, batches, costs, extra, updates, kl_before, kl_after, fit, **more):
        """The next state and its metrics row; ``more``: the algorithm's own columns (before ``policy_loss``)."""
        n = sum(b.N for b in batches)
        total = np.concatenate([c.evaluate(b.X, b.U).sum(axis=1) for b, c in zip(batches, costs)])
        row = {"iteration": state.iteration, "samples": state.samples + n,
               "distance": float(np.mean(np.concatenate([b.distance for b in batches]))), "cost": float(total.mean())}
        if extra is not None:  # the extra rollouts count as samples
            row["samples"] += sum(e.N for e in extra)
            row["policy_distance"] = float(np.mean(np.concatenate([e.distance for e in extra])))
        row.update({
            **{key: float(np.mean([getattr(u, key) for u in updates])) for key in ("kl", "kl_bound", "eta")},
            "step_mult": float(np.mean([c.step_mult for c in conditions])),
            "not_pd": int(sum(u.not_pd for u in updates)),
            "kl_converged": bool(all(u.converged for u in updates)),
            "policy_kl_before": float(np.mean([d.mean() for d in kl_before])),
            "policy_kl": float(np.mean([d.mean() for d in kl_after])),
            **more,
            "policy_loss": fit.loss_after,
        })
        return replace(state, iteration=state.iteration + 1, samples=row["samples"], conditions=conditions), row


__all__ = ["PolicyAlgorithm", "PolicyFitConfig", "ObservationActor", "policy_spec", "check_policy_for",
           "torch_seed", "policy_trajectory_kl", "policy_training_set", "train_policy", "with_extra",
           "update_prior", "PolicyAlgorithmConfig"]
