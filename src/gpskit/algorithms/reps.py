"""Relative entropy policy search (Peters, Mülling & Altün 2010) over time-varying linear-Gaussian
controllers, and ``reps-synthetic``, whose refit also sees rollouts simulated on dynamics fitted to
the real samples (Lioutikov et al. 2014); docs/comparison.md describes both."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np

from gpskit._checks import check_ints, check_literal
from gpskit.algorithms.episodic import EpisodicAlgorithm, EpisodicConfig, EpisodicState, check_number, reps_weights
from gpskit.dynamics import GMMPrior, fit_dynamics
from gpskit.types import LinearGaussianController, LinearGaussianDynamics


@dataclass(frozen=True)
class REPSConfig(EpisodicConfig):
    """Settings of REPS (relative entropy policy search)."""

    epsilon: float = 1.0
    """KL bound between the reweighted and the sampling distribution over the samples, per dual
    (per step with per-step weighting)."""

    def __post_init__(self):
        super().__post_init__()
        check_number(self, "epsilon", lo=0.0, strict=True)


@dataclass(frozen=True)
class REPSSyntheticConfig(REPSConfig):
    """Settings of REPS with synthetic samples from fitted time-varying linear dynamics."""

    synthetic: int = 500
    """Synthetic rollouts per condition and iteration, drawn on the fitted dynamics."""
    dynamics_prior: Literal["none", "gmm"] = "none"
    """Prior of the dynamics fit: none (ridge only) or the GMM prior of LQR-FLM."""
    regularization: float = 1e-6
    """Ridge added to the [x, u] block when fitting dynamics."""

    def __post_init__(self):
        super().__post_init__()
        check_ints(self, (("synthetic", 0),))
        check_literal(self, "dynamics_prior")
        check_number(self, "regularization", lo=0.0)


class REPS(EpisodicAlgorithm):
    """REPS: temperature from the dual on the KL bound, then the weighted ML refit."""

    name = "reps"
    config_field = "reps"

    def weights(self, costs):
        r = reps_weights(costs, self.config.epsilon)
        finite = np.isfinite(r.eta)
        return r.w, {"eta": float(np.mean(r.eta[finite])) if finite.any() else float("inf"),
                     "kl": float(np.mean(r.kl)), "kl_bound": float(self.config.epsilon)}


def simulate(dynamics: LinearGaussianDynamics, controller: LinearGaussianController, n: int,
             rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """``n`` rollouts of ``controller`` on ``dynamics`` at once: X [n, T, dX], U [n, T, dU]."""
    T, dX, dU = dynamics.T, dynamics.dX, dynamics.dU
    X = np.empty((n, T, dX))
    U = np.empty((n, T, dU))
    jitter = 1e-12 * np.eye(dX)
    L0 = np.linalg.cholesky(dynamics.x0_covar + jitter)
    Ld = np.linalg.cholesky(dynamics.covar + jitter)
    Lu = controller.chol
    ex = rng.standard_normal((n, T, dX))
    eu = rng.standard_normal((n, T, dU))
    x = dynamics.x0_mean + ex[:, 0] @ L0.T
    for t in range(T):
        X[:, t] = x
        u = x @ controller.K[t].T + controller.k[t] + eu[:, t] @ Lu[t].T
        U[:, t] = u
        if t < T - 1:
            F = dynamics.Fm[t]
            x = x @ F[:, :dX].T + u @ F[:, dX:].T + dynamics.fv[t] + ex[:, t + 1] @ Ld[t].T
    return X, U


class REPSSynthetic(REPS):
    """REPS whose refit also sees rollouts simulated on dynamics fitted to the real samples."""

    name = "reps-synthetic"
    config_field = "reps_synthetic"

    def init_state(self, initial_controllers, seed):
        state = super().init_state(initial_controllers, seed)
        state.priors = [self._make_prior(seed + i) for i in range(len(initial_controllers))]
        return state

    def _make_prior(self, seed):
        return None if self.config.dynamics_prior == "none" else GMMPrior(seed=seed)

    def refit_data(self, state: EpisodicState, condition: int, batch, step_costs):
        cfg = self.config
        prior = state.priors[condition] if state.priors else None
        if prior is not None:
            prior.update(batch.X, batch.U)
        if cfg.synthetic == 0:
            return batch.X, batch.U, step_costs
        dyn = fit_dynamics(batch.X, batch.U, prior=prior, regularization=cfg.regularization)
        rng = np.random.default_rng(np.random.SeedSequence([state.seed, state.iteration, condition, 1]))
        Xs, Us = simulate(dyn, state.controllers[condition], cfg.synthetic, rng)
        cost = self.task.cost_for(batch.condition)
        sc = cost.evaluate(Xs, Us)
        if not np.all(np.isfinite(sc)):
            # A fitted model can be unstable under the controller: drop diverged rollouts.
            ok = np.all(np.isfinite(sc), axis=1)
            Xs, Us, sc = Xs[ok], Us[ok], sc[ok]
        return (np.concatenate([batch.X, Xs]), np.concatenate([batch.U, Us]), np.concatenate([step_costs, sc]))
