"""The trajectory step of LQR-FLM, GPS and MDGPS: its settings, the KL-constrained update and
the adaptation of the step size from predicted against actual improvement."""

from __future__ import annotations

import logging
from dataclasses import dataclass, replace
from typing import Literal

import numpy as np

from gpskit._checks import check_bools, check_fraction, check_ints, check_literal, check_positive
from gpskit.costs import Cost, quadratic_expansion
from gpskit.trajopt.dual import KLUpdate, kl_constrained_update, policy_constrained_update
from gpskit.trajopt.lqr import forward_pass
from gpskit.types import LinearGaussianController, LinearGaussianDynamics, QuadraticCost

log = logging.getLogger(__name__)


def expected_cost(controller: LinearGaussianController, dynamics: LinearGaussianDynamics, cost: QuadraticCost) -> float:
    """Σ_t E[l_t(z_t)] with z_t from the forward pass (the Laplace estimate of the cost)."""
    mu, sigma = forward_pass(controller, dynamics)
    return float(cost.expected(mu, sigma).sum())


@dataclass(frozen=True)
class TrajectoryStepConfig:
    """Settings of the KL-constrained trajectory step (LQR-FLM's step, GPS's trajectory step,
    MDGPS's C-step)."""

    kl_step: float = 0.2
    """Base KL bound per time step; the bound is kl_step · T · step_mult."""
    adaptive_step: bool = True
    """Adapt step_mult from predicted against actual improvement (else keep it at 1; LQR-FLM's
    narrowing after a fallback or a failed eta search then lasts one step)."""
    min_step_mult: float = 0.01
    """Lower clip of the step multiplier."""
    max_step_mult: float = 10.0
    """Upper clip of the step multiplier."""
    kl_tolerance: float = 0.1
    """Relative tolerance of the eta search on the KL bound."""
    init_eta: float = 1.0
    """Where the first eta search starts (later ones start from the previous eta)."""
    action_limits: bool = False
    """Control-limited step: the backward pass keeps the mean action at the nominal states
    inside the task's action limits (clamped actions get no feedback gain)."""
    cost_hessian: Literal["exact", "gauss-newton"] = "gauss-newton"
    """The Hessian of the cost's expansion that the step optimises: the cost's exact one, or its
    Gauss-Newton (positive semi-definite) approximation, which keeps value and gradient but not
    the negative curvature of the peg cost's log term near the target (docs/algorithms.md,
    "The cost's curvature"; GPS's and MDGPS's default: exact)."""
    exploration_decay: float = 0.97
    """Factor on the covariance of every stepped controller (1: none), so the exploration noise
    falls geometrically over the iterations."""
    actual_improvement: Literal["across-models", "new-model"] = "across-models"
    """How the step adaptation measures the actual improvement of a step: ``across-models``
    (the paper's), the previous controller under the previous model against the new one under
    the new model; ``new-model``, both controllers under the model fitted to the new batch, so
    that the two fits' disagreement about the level of every cost cancels."""
    solved_shrink: float = 0.3
    """Factor on the covariance of a step taken from a batch whose every rollout succeeded by the
    task's success test (explore less once the task is solved; 1: no shrink; tasks without a
    success test are never solved). The rule off: ``solved_shrink`` 1 and
    ``solved_max_step_mult`` at least ``max_step_mult`` (GPS's default; MDGPS's keeps the step
    bound; docs/algorithms.md, "Explore less once solved")."""
    solved_max_shrinks: int = 10
    """At most this many solved steps per condition shrink the covariance (where each step
    starts from the previous controller, as LQR-FLM's and GPS's do, to ``solved_shrink **
    solved_max_shrinks`` of what the steps leave it, 6e-6 at 0.3, the noise's spread to 0.0024):
    enough to stop the misses that exploration causes, short of round-off, where the KL of every
    step is noise and the eta search fails."""
    solved_max_step_mult: float = 1.0
    """The step multiplier after a batch with at least ``solved_share`` of its rollouts succeeding
    (at 1, a solved batch) is at most this (the nominal KL step at 1; below
    ``min_step_mult`` it acts as ``min_step_mult`` unless ``solved_below_floor``, at
    ``max_step_mult`` or above it never binds): once every rollout succeeds there is little left
    to gain from a wider step, and near convergence the adaptation's predicted and actual
    improvements are both near zero, so their ratio can take the multiplier to its maximum and
    the next step out of the hole."""
    solved_below_floor: bool = False
    """Let ``solved_max_step_mult`` bound the step below ``min_step_mult``: the floor keeps a run
    that has not succeeded yet moving, while a run that mostly succeeds changes its controller
    by small steps only (LQR-FLM's default; docs/algorithms.md, "Small steps once mostly in")."""
    solved_share: float = 1.0
    """The share of a batch's rollouts that must succeed for ``solved_max_step_mult`` to bound
    the next step (1: every rollout, a solved batch; the covariance shrink always needs every
    rollout). Below 1 the bound also acts on a batch that is mostly in, where one wide step can
    take the next batch out of the hole before the task was ever solved."""

    def __post_init__(self):
        check_positive(self, ("kl_step", "min_step_mult", "max_step_mult", "init_eta", "solved_max_step_mult"))
        check_fraction(self, "exploration_decay")
        check_fraction(self, "solved_shrink")
        check_fraction(self, "solved_share")
        check_ints(self, (("solved_max_shrinks", 0),))
        check_bools(self, ("adaptive_step", "action_limits", "solved_below_floor"))
        check_literal(self, "actual_improvement")
        check_literal(self, "cost_hessian")
        if self.min_step_mult > self.max_step_mult:
            raise ValueError(f"min_step_mult: must not exceed max_step_mult ({self.max_step_mult}), "
                             f"got {self.min_step_mult}")
        if isinstance(self.kl_tolerance, bool) or not 0 < self.kl_tolerance < 1:
            raise ValueError(f"kl_tolerance: expected a number in (0, 1), got {self.kl_tolerance!r}")

    def expand(self, cost: Cost, X: np.ndarray, U: np.ndarray) -> QuadraticCost:
        """The quadratic expansion of ``cost`` around the samples X, U with the chosen Hessian."""
        return quadratic_expansion(cost, X, U, gauss_newton=self.cost_hessian == "gauss-newton")

    def bound(self, T: int, step_mult: float) -> float:
        """The KL bound of a step over T time steps."""
        return self.kl_step * T * step_mult

    def mostly_in(self, share: float | None) -> bool:
        """Whether a success share (None: the task has no success test) is at least
        ``solved_share``."""
        return share is not None and share >= self.solved_share

    def solved_step_mult(self, step_mult: float, share: float | None) -> float:
        """The step multiplier of a step from a batch whose rollouts succeeded in the ``share``
        given (None: the task has no success test): at most ``solved_max_step_mult`` when the
        share is at least ``solved_share``, and never below ``min_step_mult`` unless
        ``solved_below_floor``."""
        if not self.mostly_in(share):
            return step_mult
        bound = self.solved_max_step_mult if self.solved_below_floor else max(self.solved_max_step_mult, self.min_step_mult)
        return min(step_mult, bound)

    def shrinks(self, solved: bool, shrinks: int) -> bool:
        """Whether a step from a batch that is ``solved`` shrinks the covariance, after
        ``shrinks`` such steps on its condition."""
        return solved and self.solved_shrink != 1.0 and shrinks < self.solved_max_shrinks


def trajectory_step(config: TrajectoryStepConfig, dynamics: LinearGaussianDynamics, cost: QuadraticCost,
                    prev_controller: LinearGaussianController, step_mult: float, eta: float,
                    policy_term: tuple[LinearGaussianController, np.ndarray] | None = None,
                    limits=None, shrink: bool = False) -> KLUpdate:
    """The KL-constrained step from ``prev_controller`` with the bound ``config.bound(T, step_mult)``.

    ``eta``: where the eta search starts. ``policy_term = (policy_lin, lam)`` adds
    lam_t E[KL(p ‖ policy_lin)] to the cost (GPS). ``limits = (low, high)``: the task's action
    limits, required and used when ``config.action_limits``. ``shrink``: the covariance also
    takes ``config.solved_shrink`` (:meth:`TrajectoryStepConfig.shrinks`). Raises
    :class:`gpskit.trajopt.EtaSearchError` when no eta meets the bound; the caller picks the
    fallback.
    """
    if config.action_limits and limits is None:
        raise ValueError("limits: action_limits = true needs the task's action limits (low, high)")
    kw = dict(eta0=eta, tolerance=config.kl_tolerance, action_limits=limits if config.action_limits else None)
    bound = config.bound(dynamics.T, step_mult)
    if policy_term is None:
        result = kl_constrained_update(dynamics, cost, prev_controller, bound, **kw)
    else:
        result = policy_constrained_update(dynamics, cost, prev_controller, *policy_term, bound, **kw)
    for factor in (config.exploration_decay, config.solved_shrink if shrink else 1.0):
        if factor != 1.0:
            result = replace(result, controller=scaled_covariance(result.controller, factor))
    return result


def scaled_covariance(controller: LinearGaussianController, factor: float) -> LinearGaussianController:
    """The controller with its covariance times ``factor`` (same gains, same memory layout)."""
    return LinearGaussianController._unchecked(controller.K, controller.k, controller.covar * factor)


@dataclass(frozen=True, eq=False)
class BestController:
    """The best controller measured so far on one condition: its mean batch cost over ``count``
    batches and the standard error of that mean (``error``, 0 where unknown), the step
    multiplier and eta it was drawn with, the first batch's mean cost (the scale of the
    fallback tolerance), and the mean over those batches of the share of their rollouts that
    succeeded (``share``; None for a task without a success test or where unknown)."""

    controller: LinearGaussianController
    cost: float
    count: int
    first_cost: float
    step_mult: float
    eta: float
    error: float = 0.0
    share: float | None = None


def judge_batch(best: BestController | None, controller: LinearGaussianController, cost: float,
                step_mult: float, eta: float, resampled: bool, tolerance: float,
                error: float = 0.0, noise: float = 0.0, share: float | None = None) -> tuple[bool, BestController]:
    """Whether to step on from ``controller`` given its batch's mean ``cost``; returns
    ``(keep, best)``.

    ``error``: the standard error of ``cost`` (the rollouts' cost spread over √N). ``resampled``:
    the batch was drawn from ``best.controller`` itself (after a fallback), so it joins the
    best's mean. A cost below the best's makes ``controller`` the best; one above ``best.cost +
    max(tolerance · (first_cost − best.cost), noise · √2 · best.error)`` drops it (``keep``
    false). The second term keeps sampling noise from dropping a step before much has been
    gained: it is ``noise`` standard errors of the difference of two batch means as noisy as
    the best's own (the new batch's spread is not used, since one missed rollout inflates it).
    One batch is weak evidence that a controller is better, and a single missed rollout is
    strong evidence that it is worse, so the test is asymmetric. A non-finite cost drops a new
    controller (the best's own batches are kept, without joining its mean). ``share``: the
    batch's success share (None without a success test); a new best keeps it, and a batch of
    the best itself joins the best's mean of it as it joins the mean cost, so one lucky batch
    does not keep the best's noise on every later fallback after its re-draws miss.
    """
    if best is None:
        if not np.isfinite(cost):
            raise ValueError(f"cost: expected a finite mean batch cost, got {cost!r}")
        return True, BestController(controller, cost, 1, cost, step_mult, eta, error, share)
    if not np.isfinite(cost):
        return resampled, best          # no evidence for a controller whose batch cost overflowed
    if resampled:
        n = best.count + 1
        joined = float(np.hypot(best.error * best.count, error) / n)
        shared = None if best.share is None or share is None else (best.share * best.count + share) / n
        return True, replace(best, cost=(best.cost * best.count + cost) / n, count=n, error=joined, share=shared)
    if cost < best.cost:
        return True, BestController(controller, cost, 1, best.first_cost, step_mult, eta, error, share)
    margin = max(tolerance * max(best.first_cost - best.cost, 0.0), noise * np.sqrt(2.0) * best.error)
    return cost <= best.cost + margin, best


def adapt_step_mult(config: TrajectoryStepConfig, step_mult: float, prev_model, new_model,
                    previous: LinearGaussianController, stepped: LinearGaussianController,
                    measured: LinearGaussianController | None = None, *,
                    known: dict | None = None) -> float:
    """The step multiplier for the next step (unchanged unless ``config.adaptive_step`` and there
    was a previous step).

    ``prev_model``, ``new_model``: the (dynamics, cost) the last step used (None, None before
    the first step) and the new ones. ``previous``: what the last step started from; ``stepped``: what
    it produced; ``measured``: what the new models judge (default ``stepped``). With ``prev =
    E[previous | prev_model]`` and ``predicted = E[stepped | prev_model]``, the actual cost is
    ``E[measured | new_model]`` (``across-models``) or ``prev − (E[previous | new_model] −
    E[measured | new_model])`` (``new-model``: the improvement the new model sees, so that a
    shift of the new fit's estimates as a whole does not read as a worse step), adapted by
    :class:`StepAdaptation` within the config's clips.

    ``known``: expected costs the caller has already, ``{"previous": E[previous | prev_model]}``
    (the ``"measured"`` of the adaptation before, when ``previous`` and ``prev_model`` are what
    that one measured); the call adds ``"measured"``, E[measured | new_model], when it computes it.

    Two fits to two batches of five rollouts can disagree about every controller's cost by more
    than a small step improves it. Across the models, that noise narrows the step as often as it
    widens it, and by more (a noisy "worse" reads as a factor near 0.1, a noisy "better" as at
    most 5), so the multiplier drifts to its lower clip; under one model it cancels.
    """
    if not config.adaptive_step or prev_model[0] is None:
        return step_mult
    adapt = StepAdaptation(mult_min=config.min_step_mult, mult_max=config.max_step_mult)
    measured = stepped if measured is None else measured
    known = {} if known is None else known
    with np.errstate(over="ignore", invalid="ignore"):
        before = known["previous"] if known.get("previous") is not None else expected_cost(previous, *prev_model)
        known["measured"] = expected_cost(measured, *new_model)
        costs = (before, expected_cost(stepped, *prev_model), known["measured"])
        if config.actual_improvement == "new-model":
            costs = (costs[0], costs[1], costs[0] - (expected_cost(previous, *new_model) - costs[2]))
    if not np.all(np.isfinite(costs)):
        # A fitted model under which a controller's state distribution overflows predicts
        # nothing; keep the multiplier rather than adapt it on inf or NaN.
        log.warning("step adaptation skipped: a model's expected cost overflowed "
                    "(previous, predicted, measured = %s); keeping step_mult %.3g", costs, step_mult)
        return step_mult
    return adapt.update(step_mult, *costs)


@dataclass(frozen=True)
class StepAdaptation:
    """Adapt the KL step from predicted against actual improvement.

    After an iteration, with the previous controller's estimated cost ``prev``, the cost the
    previous models predicted for the current controller ``predicted`` and the cost the new
    models assign it ``actual``: the multiplier is scaled by
    ``clip(pred_impr / (2 max(1e-4, pred_impr − act_impr)), factor_min, factor_max)`` where
    ``pred_impr = prev − predicted`` and ``act_impr = prev − actual``, then clipped to
    [mult_min, mult_max]. The factor is 1 exactly when the actual improvement is half the
    prediction; better than that widens the step, worse narrows it.
    """

    factor_min: float = 0.1
    factor_max: float = 5.0
    mult_min: float = 0.01
    mult_max: float = 10.0

    def __post_init__(self):
        if not 0 < self.factor_min <= 1 <= self.factor_max:
            raise ValueError(f"factor_min, factor_max: expected 0 < factor_min <= 1 <= factor_max, "
                             f"got {self.factor_min}, {self.factor_max}")
        if not 0 < self.mult_min <= self.mult_max:
            raise ValueError(f"mult_min, mult_max: expected 0 < mult_min <= mult_max, got "
                             f"{self.mult_min}, {self.mult_max}")

    def update(self, step_mult: float, prev: float, predicted: float, actual: float) -> float:
        vals = np.array([step_mult, prev, predicted, actual], dtype=float)
        if not np.all(np.isfinite(vals)):
            raise ValueError(f"step adaptation: non-finite input (step_mult, prev, predicted, actual) = {tuple(vals)}")
        pred_impr = prev - predicted
        act_impr = prev - actual
        factor = pred_impr / (2.0 * max(1e-4, pred_impr - act_impr))
        factor = float(np.clip(factor, self.factor_min, self.factor_max))
        return float(np.clip(step_mult * factor, self.mult_min, self.mult_max))
