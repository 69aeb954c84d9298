"""What the episodic baselines (REPS, RWR, CEM) share: sample weights from the rollouts' total costs
or costs-to-go, and the weighted refit of a time-varying linear-Gaussian controller
(docs/comparison.md, "Documented choices of the episodic baselines")."""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Literal

import numpy as np

from gpskit._checks import as_array, check_float, check_literal
from gpskit._arrays import stored_as
from gpskit.algorithms.base import ControllerAlgorithm, Counters
from gpskit.dynamics import GMMPrior
from gpskit.sampling import SampleBatch
from gpskit.types import LinearGaussianController

Weighting = Literal["episodic", "per-step"]


# ---------------------------------------------------------------------------------- weights
def _check_costs(costs) -> np.ndarray:
    c = as_array("costs", costs)
    if c.ndim < 1 or c.shape[-1] < 1:
        raise ValueError(f"costs: expected an array [..., N] with N >= 1, got shape {list(c.shape)}")
    return c


def kl_to_uniform(w: np.ndarray) -> np.ndarray:
    """KL(w ‖ uniform) = Σ_i w_i log(N w_i) of normalised weights w [..., N]; returns [...]."""
    w = np.asarray(w, dtype=np.float64)
    N = w.shape[-1]
    with np.errstate(divide="ignore", invalid="ignore"):
        terms = np.where(w > 0, w * np.log(N * w), 0.0)
    return terms.sum(axis=-1)


def effective_samples(w: np.ndarray) -> np.ndarray:
    """n_eff = 1 / Σ w_i² of normalised weights [..., N]."""
    return 1.0 / np.sum(np.asarray(w) ** 2, axis=-1)


def _softmin(c: np.ndarray, eta: np.ndarray) -> np.ndarray:
    """softmax(−c/η) along the last axis (c already shifted so that its minimum is 0)."""
    a = -c / eta[..., None]
    a -= a.max(axis=-1, keepdims=True)
    e = np.exp(a)
    return e / e.sum(axis=-1, keepdims=True)


@dataclass(frozen=True)
class REPSWeights:
    """REPS weights [..., N], their temperatures η [...] (in the costs' units), the KL of the
    weights to the uniform distribution [...] and the dual value [...]."""

    w: np.ndarray
    eta: np.ndarray
    kl: np.ndarray
    dual: np.ndarray


def reps_weights(costs, epsilon: float, iterations: int = 100) -> REPSWeights:
    """REPS weights p_i ∝ exp(−c_i/η) of samples with ``costs`` [..., N] under the KL bound ``epsilon``:
    η minimises the dual ``g(η) = η ε + η log mean_i exp(−c_i/η)``, found by bisection on log η on
    the sign of g' = ε − KL(p_η ‖ uniform); η is the final bracket's upper end, so the KL never
    exceeds ε. Where no η meets the bound the smallest, 1e-8 times the cost range, is used; equal
    costs give uniform weights (η = inf)."""
    c = _check_costs(costs)
    check_float("epsilon", epsilon, 0.0, strict=True)
    c = c - c.min(axis=-1, keepdims=True)
    span = c.max(axis=-1)
    flat = span <= 0
    scale = np.where(flat, 1.0, span)
    cn = c / scale[..., None]
    lo = np.full(span.shape, np.log(1e-8))      # KL(lo) >= eps  (too small a temperature)
    hi = np.full(span.shape, np.log(1e8))       # KL(hi) <  eps
    for _ in range(iterations):
        mid = 0.5 * (lo + hi)
        kl = kl_to_uniform(_softmin(cn, np.exp(mid)))
        over = kl > epsilon
        lo = np.where(over, mid, lo)
        hi = np.where(over, hi, mid)
    eta_n = np.exp(hi)
    w = _softmin(cn, eta_n)
    w = np.where(flat[..., None], 1.0 / c.shape[-1], w)
    eta = np.where(flat, np.inf, eta_n * scale)
    kl = kl_to_uniform(w)
    with np.errstate(over="ignore"):
        a = -cn / eta_n[..., None]
        amax = a.max(axis=-1)
        logmean = amax + np.log(np.mean(np.exp(a - amax[..., None]), axis=-1))
    dual = np.where(flat, 0.0, eta_n * scale * (epsilon + logmean))
    return REPSWeights(w, eta, kl, dual)


def rwr_weights(costs, temperature: float) -> np.ndarray:
    """Reward-weighted regression weights ``w_i ∝ exp(−(c_i − min c) / (τ (max c − min c)))`` along
    the last axis: the best sample weighs ``exp(1/τ)`` times the worst; equal costs give uniform weights."""
    c = _check_costs(costs)
    check_float("temperature", temperature, 0.0, strict=True)
    c = c - c.min(axis=-1, keepdims=True)
    span = c.max(axis=-1, keepdims=True)
    e = np.exp(-c / (temperature * np.where(span > 0, span, 1.0)))
    return e / e.sum(axis=-1, keepdims=True)


def cem_weights(costs, elite_fraction: float) -> np.ndarray:
    """Cross-entropy weights: ``1/n_e`` on the ``n_e = max(1, round(ρ N))`` lowest costs, 0
    elsewhere (ties broken by sample order, so the result is deterministic)."""
    c = _check_costs(costs)
    if not (0 < elite_fraction <= 1):
        raise ValueError(f"elite_fraction: expected a number in (0, 1], got {elite_fraction!r}")
    N = c.shape[-1]
    n_e = max(1, int(round(elite_fraction * N)))
    order = np.argsort(c, axis=-1, kind="stable")
    w = np.zeros_like(c)
    np.put_along_axis(w, order[..., :n_e], 1.0 / n_e, axis=-1)
    return w


def costs_to_go(step_costs: np.ndarray) -> np.ndarray:
    """Σ_{s >= t} l_s of per-step costs [N, T]; returns [N, T]."""
    return np.cumsum(step_costs[:, ::-1], axis=1)[:, ::-1]


def weight_costs(step_costs: np.ndarray, weighting: str) -> np.ndarray:
    """The costs the weights are computed from: [1, N] (episodic: totals) or [T, N] (per-step:
    costs-to-go), from per-step costs [N, T]."""
    if weighting == "episodic":
        return step_costs.sum(axis=1)[None, :]
    if weighting == "per-step":
        return np.ascontiguousarray(costs_to_go(step_costs).T)
    raise ValueError(f"weighting: expected 'episodic' or 'per-step', got {weighting!r}")


# ---------------------------------------------------------------------------------- refit
def weighted_refit(prev: LinearGaussianController, X: np.ndarray, U: np.ndarray, w: np.ndarray,
                   prior_strength: float = 1.0, state_ridge: float = 1e-4,
                   min_var: float = 1e-6) -> LinearGaussianController:
    """Weighted maximum-likelihood refit of ``prev`` to samples X [N, T, dX], U [N, T, dU] with
    normalised weights ``w`` [N] (episodic) or [T, N] (per step), all steps at once:

        Θ = (Σ_i W_i u_i x̄_iᵀ + Θ_old P)(Σ_i W_i x̄_i x̄_iᵀ + P)⁻¹,   x̄_i = [x_i − m_t; 1]

    with W_i = n_eff w_i, m_t the mean state, Θ_old = [K_t, K_t m_t + k_t] of ``prev`` and
    P = ν blockdiag(Σ_x + δ I, 1) (ν ``prior_strength``, δ ``state_ridge``); the covariance is
    (Σ_i W_i r_i r_iᵀ + ν S_old) / (n_eff + ν), eigenvalues floored at ``min_var``."""
    X = np.asarray(X, dtype=np.float64)
    U = np.asarray(U, dtype=np.float64)
    N, T, dX = X.shape
    dU = U.shape[2]
    if (prev.T, prev.dX, prev.dU) != (T, dX, dU):
        raise ValueError(f"X, U: shapes {list(X.shape)}, {list(U.shape)} do not match the controller "
                         f"(T, dX, dU) = {(prev.T, prev.dX, prev.dU)}")
    w = np.asarray(w, dtype=np.float64)
    if w.ndim == 1:
        w = np.broadcast_to(w, (T, N))
    if w.shape != (T, N) or np.any(w < 0) or not np.allclose(w.sum(axis=1), 1.0):
        raise ValueError(f"w: expected non-negative weights [N] or [T, N] summing to one, got shape "
                         f"{list(w.shape)}")
    nu = float(prior_strength)
    n_eff = effective_samples(w)                                # [T]
    W = w * n_eff[:, None]                                      # [T, N]
    Xt = np.ascontiguousarray(X.transpose(1, 0, 2))             # [T, N, dX]
    Ut = np.ascontiguousarray(U.transpose(1, 0, 2))             # [T, N, dU]
    m = Xt.mean(axis=1)                                         # [T, dX]
    Xc = Xt - m[:, None]
    Xh = np.concatenate([Xc, np.ones((T, N, 1))], axis=2)       # [T, N, dX+1]
    Sx = np.einsum("tni,tnj->tij", Xc, Xc) / N
    P = np.zeros((T, dX + 1, dX + 1))
    P[:, :dX, :dX] = nu * (Sx + state_ridge * np.eye(dX))
    P[:, dX, dX] = nu
    if nu == 0:
        P[:, :dX, :dX] += 1e-12 * np.eye(dX)
    theta_old = np.concatenate([prev.K, (np.einsum("tux,tx->tu", prev.K, m) + prev.k)[..., None]], axis=2)
    WX = Xh * W[..., None]
    A = np.einsum("tni,tnj->tij", WX, Xh) + P                   # [T, dX+1, dX+1]
    B = np.einsum("tnu,tnj->tuj", Ut, WX) + theta_old @ P       # [T, dU, dX+1]
    theta = np.swapaxes(np.linalg.solve(A, np.swapaxes(B, 1, 2)), 1, 2)
    K = np.ascontiguousarray(theta[:, :, :dX])
    k = theta[:, :, dX] - np.einsum("tux,tx->tu", K, m)
    R = Ut - np.einsum("tuj,tnj->tnu", theta, Xh)               # residuals [T, N, dU]
    S = (np.einsum("tn,tnu,tnv->tuv", W, R, R) + nu * prev.covar) / (n_eff + nu)[:, None, None]
    S = 0.5 * (S + np.swapaxes(S, 1, 2))
    evals, evecs = np.linalg.eigh(S)
    evals = np.maximum(evals, min_var)
    S = np.einsum("tij,tj,tkj->tik", evecs, evals, evecs)
    return LinearGaussianController(K, k, S)


# ---------------------------------------------------------------------------------- config
@dataclass(frozen=True)
class EpisodicConfig:
    """Settings shared by the episodic baselines (the weighted refit)."""

    weighting: Weighting = "episodic"
    """Sample weights from each rollout's total cost (episodic, the original formulation and the
    better of the two on peg2d) or, at each step, from its cost-to-go (per-step)."""
    prior_strength: float = 2.0
    """Pseudo-samples of the previous controller in the refit (keeps K, k, covar well posed with
    fewer samples than parameters)."""
    state_ridge: float = 1e-4
    """Variance added in every state direction to the prior's state spread (gains in directions
    no sample spans stay at their previous values)."""
    min_var: float = 1e-6
    """Floor on the eigenvalues of the refitted action covariance."""

    def __post_init__(self):
        check_literal(self, "weighting")
        check_number(self, "prior_strength", lo=0.0)
        check_number(self, "state_ridge", "min_var", lo=0.0, strict=True)


def check_number(cfg, *names: str, lo: float | None = None, hi: float | None = None, strict: bool = False) -> None:
    """Refuse non-numeric or out-of-range fields by name (``strict``: above ``lo``, not at it)."""
    for name in names:
        v = getattr(cfg, name)
        if isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating)) or not np.isfinite(v):
            raise ValueError(f"{name}: expected a finite number, got {v!r}")
        if lo is not None and (v <= lo if strict else v < lo):
            raise ValueError(f"{name}: expected a number {'>' if strict else '>='} {lo}, got {v!r}")
        if hi is not None and v > hi:
            raise ValueError(f"{name}: expected a number <= {hi}, got {v!r}")


# ---------------------------------------------------------------------------------- algorithm
def batch_metrics(state, batches: list[SampleBatch], totals: list[np.ndarray], infos: list[dict]) -> dict:
    """A metrics row: the iteration, the samples after these batches, their mean final distance
    and total cost (``totals``: per condition [N]), then the mean of each of ``infos``' entries
    (one dict per condition)."""
    row = {"iteration": state.iteration, "samples": state.samples + sum(b.N for b in batches),
           "distance": float(np.mean(np.concatenate([b.distance for b in batches]))),
           "cost": float(np.concatenate(totals).mean())}
    return {**row, **{key: float(np.mean([i[key] for i in infos])) for key in infos[0]}}


@dataclass(eq=False)
class EpisodicState(Counters):
    """State of an episodic baseline: the controllers to sample next and those that drew the last batch."""

    controllers: list[LinearGaussianController] = field(metadata=stored_as("cond{}/controller"))
    prev_controllers: list[LinearGaussianController | None] = field(default_factory=list,
                                                                    metadata=stored_as("cond{}/prev_controller"))
    priors: list[GMMPrior | None] = field(default_factory=list, metadata=stored_as("prior{}"))
    """Per-condition dynamics priors (reps-synthetic with the GMM prior), updated in place."""


class EpisodicAlgorithm(ControllerAlgorithm):
    """Runner adapter shared by REPS, RWR and CEM: sample each condition's controller, weight the
    samples (:meth:`weights`), refit (:func:`weighted_refit`), then :meth:`post_refit`."""

    state_class = EpisodicState

    @staticmethod
    def default_samples(config) -> int:
        """20 rollouts per iteration (the paper also runs these baselines with 100)."""
        return 20

    def init_state(self, initial_controllers, seed):
        if not initial_controllers:
            raise ValueError("controllers: need one initial controller per condition, got none")
        return EpisodicState(0, 0, int(seed), list(initial_controllers), [None] * len(initial_controllers))

    def weights(self, costs: np.ndarray) -> tuple[np.ndarray, dict]:
        """Normalised weights [B, N] from costs [B, N] (B = 1 episodic, T per step) and diagnostics (scalars)."""
        raise NotImplementedError

    def refit_data(self, state: EpisodicState, condition: int, batch: SampleBatch, step_costs: np.ndarray):
        """(X, U, per-step costs) the weights and the refit use; the real samples by default."""
        return batch.X, batch.U, step_costs

    def post_refit(self, controller: LinearGaussianController, state: EpisodicState) -> LinearGaussianController:
        return controller

    def iteration(self, state: EpisodicState, batches: list[SampleBatch], extra=None):
        self.check_batches(state, batches, extra)
        cfg = self.config
        new, infos, totals = [], [], []
        for c, (ctrl, batch) in enumerate(zip(state.controllers, batches)):
            cost = self.task.cost_for(batch.condition)
            step_costs = cost.evaluate(batch.X, batch.U)            # [N, T]
            totals.append(step_costs.sum(axis=1))
            X, U, sc = self.refit_data(state, c, batch, step_costs)
            wc = weight_costs(sc, cfg.weighting)
            w, info = self.weights(wc)
            info["n_eff"] = float(np.mean(effective_samples(w)))
            w_fit = w[0] if w.shape[0] == 1 else w
            refit = weighted_refit(ctrl, X, U, w_fit, cfg.prior_strength, cfg.state_ridge, cfg.min_var)
            new.append(self.post_refit(refit, state))
            infos.append(info)
        metrics = batch_metrics(state, batches, totals, infos)
        new_state = replace(state, iteration=state.iteration + 1, samples=metrics["samples"],
                            controllers=new, prev_controllers=list(state.controllers))
        return new_state, metrics
