"""The dual search on eta: the KL-constrained trajectory updates of LQR-FLM and GPS.

Minimise E[l] subject to Σ_t E[KL(p(u|x_t) ‖ p_prev(u|x_t))] ≤ ε. For a multiplier eta the
Lagrangian's minimiser is the max-entropy LQR solution of ``l/eta − log p_prev``, whose KL falls
as eta grows; :func:`search_log_eta` finds the eta that meets the bound, each evaluation one
backward pass, one forward pass and one KL. GPS's step adds a KL term to the linearised policy
to the cost; its search is the same.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from gpskit._checks import check_float
from gpskit.trajopt.kl import expected_kl_per_step, neg_log_prob_quadratic
from gpskit.trajopt.lqr import _check_pair, backward_sweep, homogeneous_cost, homogeneous_dynamics, state_marginals
from gpskit.types import LinearGaussianController, LinearGaussianDynamics, QuadraticCost

log = logging.getLogger(__name__)


class EtaSearchError(ArithmeticError):
    """No eta gave a positive-definite Q_uu with a KL within the bound.

    Seen when fitted dynamics are strongly expansive in directions the samples barely span
    (e.g. peg points that are functions of the joint angles): the value function then grows
    backwards in time faster than any eta can damp, and Q_uu fails for every eta. Carries the
    search's ``kl_bound``, ``not_pd`` and ``evaluations`` for the caller's fallback.
    """

    def __init__(self, message: str, kl_bound: float = float("nan"), not_pd: int = 0, evaluations: int = 0):
        super().__init__(message)
        self.kl_bound, self.not_pd, self.evaluations = kl_bound, not_pd, evaluations


@dataclass(frozen=True, eq=False)
class KLUpdate:
    """Result of a KL-constrained update; unpacks as ``controller, eta, kl``.

    converged: the returned KL lies within ``tolerance`` of the bound, or below it with the
    constraint inactive (eta at ``eta_min``). not_pd: candidate etas whose Q_uu was not positive
    definite. evaluations: etas tried. message: a one-line account when not converged.
    """

    controller: LinearGaussianController
    eta: float
    kl: float
    kl_bound: float
    converged: bool
    not_pd: int
    evaluations: int
    message: str = ""

    def __iter__(self):
        yield from (self.controller, self.eta, self.kl)


def kl_constrained_update(dynamics: LinearGaussianDynamics, cost: QuadraticCost,
                          prev_controller: LinearGaussianController, kl_bound: float, *,
                          eta0: float = 1.0, tolerance: float = 0.1, eta_min: float = 1e-8,
                          eta_max: float = 1e16, max_evaluations: int = 40,
                          action_limits: tuple[np.ndarray, np.ndarray] | None = None) -> KLUpdate:
    """Find eta such that the new controller's KL from ``prev_controller`` meets ``kl_bound``.

    Accepts a KL in [(1 − tolerance)·bound, (1 + tolerance)·bound], or any KL below the bound
    when eta is at ``eta_min`` (the constraint is inactive). If the search ends without either,
    it returns the evaluated controller with the largest KL not above (1 + tolerance)·bound,
    with ``converged=False`` and a logged warning saying so; if there is none it raises
    :class:`EtaSearchError`.
    ``eta0`` (typically the previous iteration's eta) is where the search starts.
    ``action_limits = (low, high)`` makes every backward pass control-limited around the previous
    controller's mean states on ``dynamics`` (see :func:`gpskit.trajopt.lqr.backward_sweep`).
    Where the previous controller's own mean actions leave the box, no eta gives back the
    previous controller, so the KL has a floor; a bound below it raises :class:`EtaSearchError`.
    """
    _check_pair(dynamics, cost)
    C_cost = homogeneous_cost(cost.Cm, cost.cv, cost.cc, dynamics.dX)
    return _eta_search(dynamics, prev_controller, kl_bound, lambda eta, C_prev: C_cost / eta + C_prev, None,
                       eta0, tolerance, eta_min, eta_max, max_evaluations, action_limits)


def policy_constrained_update(dynamics: LinearGaussianDynamics, cost: QuadraticCost,
                              prev_controller: LinearGaussianController,
                              policy_lin: LinearGaussianController, lam, kl_bound: float, *,
                              eta0: float = 1.0, tolerance: float = 0.1, eta_min: float = 1e-8,
                              eta_max: float = 1e16, max_evaluations: int = 50,
                              action_limits: tuple[np.ndarray, np.ndarray] | None = None) -> KLUpdate:
    """The GPS trajectory step: minimise Σ_t E[l_t] + lam_t E[KL(p ‖ policy_lin)] subject to
    Σ_t E[KL(p ‖ prev_controller)] ≤ kl_bound (KLs under p's state marginals).

    For a multiplier eta the minimiser is the max-entropy LQR of the cost
    ``l − lam_t log policy_lin − eta log prev`` with entropy weight ``lam_t + eta`` at step t
    (its covariance is ``(lam_t + eta) Q_uu⁻¹``). The search, its acceptance, its failure
    (:class:`EtaSearchError`) and ``action_limits`` are those of :func:`kl_constrained_update`,
    which this is with lam = 0.
    """
    _check_pair(dynamics, cost)
    dX, T = dynamics.dX, dynamics.T
    lam = np.broadcast_to(np.asarray(lam, dtype=np.float64), (T,))
    if np.any(lam < 0) or not np.all(np.isfinite(lam)):
        raise ValueError("lam: expected finite non-negative multipliers")
    _check_controller("policy_lin", policy_lin, dynamics)
    C_base = homogeneous_cost(cost.Cm, cost.cv, cost.cc, dX)
    C_base = C_base + lam[:, None, None] * homogeneous_cost(*neg_log_prob_quadratic(policy_lin), dX)
    return _eta_search(dynamics, prev_controller, kl_bound, lambda eta, C_prev: C_base + eta * C_prev,
                       lambda eta: (lam + eta)[:, None, None], eta0, tolerance, eta_min, eta_max,
                       max_evaluations, action_limits)


def _check_controller(name: str, c: LinearGaussianController, dynamics: LinearGaussianDynamics) -> None:
    if (c.T, c.dX, c.dU) != (dynamics.T, dynamics.dX, dynamics.dU):
        raise ValueError(f"{name}: shape (T, dX, dU) = {(c.T, c.dX, c.dU)} does not match the "
                         f"dynamics {(dynamics.T, dynamics.dX, dynamics.dU)}")


def _eta_search(dynamics, prev, kl_bound, cost_at, covar_scale, eta0, tolerance, eta_min, eta_max,
                max_evaluations, action_limits) -> KLUpdate:
    """The eta search of both updates: ``cost_at(eta, C_prev)`` is the homogeneous cost of the
    backward pass for eta, ``covar_scale(eta)`` (or None) the factor on its covariance."""
    _check_controller("prev_controller", prev, dynamics)
    check_float("kl_bound", kl_bound, 0.0, strict=True)
    if not 0 < tolerance < 1:
        raise ValueError(f"tolerance: expected a number in (0, 1), got {tolerance!r}")
    if not 0 < eta_min < eta_max:
        raise ValueError(f"eta_min, eta_max: expected 0 < eta_min < eta_max, got {eta_min!r}, {eta_max!r}")
    check_float("eta0", eta0, 0.0, strict=True)

    dX, dU = dynamics.dX, dynamics.dU
    F = homogeneous_dynamics(dynamics.Fm, dynamics.fv)
    C_prev = homogeneous_cost(*neg_log_prob_quadratic(prev), dX)
    limits = None
    if action_limits is not None:
        lo, hi = (np.broadcast_to(np.asarray(a, dtype=float), (dU,)) for a in action_limits)
        if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi)) and np.all(lo < hi)):
            raise ValueError(f"action_limits: expected finite low < high per action, got {lo!r}, {hi!r}")
        x_nom, _ = state_marginals(prev.K, prev.k, prev.covar, dynamics.Fm, dynamics.fv, dynamics.covar,
                                   dynamics.x0_mean, dynamics.x0_covar)
        limits = (lo, hi, x_nom)
    hi_kl = (1 + tolerance) * kl_bound
    results: dict[float, tuple] = {}
    not_pd = 0

    def kl_at(log_eta: float) -> float:
        """KL of the controller for eta = exp(log_eta); inf when Q_uu is not PD."""
        nonlocal not_pd
        eta = float(np.exp(log_eta))
        K, k, S, _, fail = backward_sweep(F, cost_at(eta, C_prev), dU, limits)
        if fail >= 0:
            not_pd += 1
            log.debug("eta=%.4g: Q_uu not positive definite at t=%d; raising eta", eta, fail)
            return np.inf
        if covar_scale is not None:
            S = S * covar_scale(eta)
        mu_x, sig_x = state_marginals(K, k, S, dynamics.Fm, dynamics.fv, dynamics.covar,
                                      dynamics.x0_mean, dynamics.x0_covar)
        logdet = np.linalg.slogdet(S)[1]
        kl = float(expected_kl_per_step(K, k, S, prev.K, prev.k, prev.inv_covar, logdet,
                                        prev.logdet_covar, mu_x, sig_x).sum())
        if not np.isfinite(kl):
            return np.inf
        kl = max(kl, 0.0)
        results[log_eta] = (K, k, S, kl)
        return kl

    chosen, converged, evaluations = search_log_eta(kl_at, kl_bound, eta0=eta0, tolerance=tolerance, eta_min=eta_min,
                                                    eta_max=eta_max, max_evaluations=max_evaluations)
    if chosen is None:
        raise EtaSearchError(f"eta search failed: no eta in [{eta_min:.3g}, {eta_max:.3g}] gave a positive-definite "
                             f"Q_uu with KL below {hi_kl:.4g} after {evaluations} evaluations ({not_pd} not PD)",
                             float(kl_bound), not_pd, evaluations)
    K, k, S, kl = results[chosen]
    message = ""
    if not converged:
        message = (f"eta search did not meet the KL bound {kl_bound:.4g} within {tolerance:.0%} in "
                   f"{evaluations} evaluations; using eta={np.exp(chosen):.4g} with KL {kl:.4g} (below the bound)")
        log.warning(message)
    controller = LinearGaussianController._unchecked(K, k, S)
    return KLUpdate(controller, float(np.exp(chosen)), kl, float(kl_bound), converged, not_pd, evaluations, message)


def search_log_eta(kl_at, kl_bound: float, *, eta0: float, tolerance: float, eta_min: float,
                   eta_max: float, max_evaluations: int):
    """The search on log eta shared by the KL-constrained updates.

    ``kl_at(log_eta)`` returns the KL of the controller for that eta (inf when its Q_uu is not
    positive definite); the KL must fall as eta grows. From ``eta0`` the search steps by decades
    (doubling the step) until the band [(1 − tolerance), (1 + tolerance)]·bound is bracketed,
    then narrows the bracket by regula falsi on (log eta, log KL), bisecting when an end is not
    PD. Returns ``(log_eta, converged, evaluations)``: converged when the KL is in the band, or
    below it at ``eta_min`` (constraint inactive); otherwise the evaluated eta with the largest
    KL not above the band, or None when there is none.
    """
    hi_kl, lo_kl = (1 + tolerance) * kl_bound, (1 - tolerance) * kl_bound
    lmin, lmax = np.log(eta_min), np.log(eta_max)
    evaluated: dict[float, float] = {}

    def f(le: float) -> float:
        value = kl_at(le)
        if np.isfinite(value):
            evaluated[le] = value
        return value

    l = float(np.clip(np.log(eta0), lmin, lmax))
    kl = f(l)
    evaluations = 1
    la = lb = kla = klb = None          # la: KL above the band (or not PD); lb: below it
    step = np.log(10.0)
    while evaluations < max_evaluations:
        if lo_kl <= kl <= hi_kl:
            return l, True, evaluations
        if kl > hi_kl:
            la, kla = l, kl
            if lb is None:
                if l >= lmax:
                    break
                l = min(lmax, l + step)
                step *= 2
                kl, evaluations = f(l), evaluations + 1
                continue
        else:
            lb, klb = l, kl
            if la is None:
                if l <= lmin:
                    return l, True, evaluations      # constraint inactive
                l = max(lmin, l - step)
                step *= 2
                kl, evaluations = f(l), evaluations + 1
                continue
        if abs(lb - la) < 1e-9:
            break
        if np.isfinite(kla) and kla > 0 and klb > 0:
            fa, fb = np.log(kla / kl_bound), np.log(klb / kl_bound)
            l = la + float(np.clip(fa / (fa - fb), 0.02, 0.98)) * (lb - la)
        else:
            l = 0.5 * (la + lb)
        kl, evaluations = f(l), evaluations + 1
    if lo_kl <= kl <= hi_kl:
        return l, True, evaluations
    feasible = [le for le, v in evaluated.items() if v <= hi_kl]
    if not feasible:
        return None, False, evaluations
    return max(feasible, key=evaluated.__getitem__), False, evaluations
