"""LQR-FLM: linear-Gaussian controllers improved under fitted time-varying linear dynamics.

One iteration, per condition, on the samples drawn from the current controller:
update the GMM prior with them; judge the batch against the best controller measured so far
(a clearly worse batch drops its controller and the next batch is drawn from the best one
again); fit the dynamics, expand the cost around them, adapt the KL step from the improvement
the previous models predicted against the one the new models measure, and take the
KL-constrained step. Everything is a function of the config, the state
dataclass and the sample batches; nothing here touches a simulator or a file.
"""

from __future__ import annotations

import logging
import re
from dataclasses import dataclass, field, replace

import numpy as np

from gpskit._checks import check_bools, check_fraction, check_nonnegative
from gpskit._arrays import stored_as
from gpskit.algorithms.base import Algorithm, StepCondition, inline
from gpskit.costs import Cost
from gpskit.dynamics import DynamicsConfig, GMMPrior, fit_dynamics
from gpskit.sampling import SampleBatch
from gpskit.trajopt import (BestController, EtaSearchError, KLUpdate, TrajectoryStepConfig, adapt_step_mult,
                            judge_batch, scaled_covariance, trajectory_step)
from gpskit.types import LinearGaussianController

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class LQRFLMConfig:
    """Settings of LQR-FLM (defaults: the paper's setting as measured in the peg2d study)."""

    step: TrajectoryStepConfig = inline(lambda: TrajectoryStepConfig(
        min_step_mult=0.3, solved_share=0.6, solved_max_step_mult=0.15, solved_below_floor=True))
    """The KL-constrained step (a step floor of 0.3, so that a stalled run still moves, and from a
    batch with 3 of 5 rollouts in steps of multiplier 0.15, below the floor; docs/algorithms.md,
    "The floor", "Explore less once solved" and "Small steps once mostly in")."""
    dynamics: DynamicsConfig = inline(DynamicsConfig)
    """The dynamics fit and its prior."""
    fallback: bool = True
    """Accept a step on evidence: a controller whose batch costs clearly more than the best
    measured controller's is dropped, and the next batch is drawn from the best one again with
    half the step and ``fallback_shrink`` times its covariance."""
    fallback_tolerance: float = 0.1
    """How much more than the best controller's mean cost a batch may cost before its controller
    is dropped, as a fraction of the best's improvement over the first batch."""
    fallback_shrink: float = 0.2
    """Factor on the best controller's covariance when a step from it is dropped."""
    fallback_keeps_solved_noise: bool = True
    """A best controller whose batches had, on average, at least ``step.solved_share`` of their
    rollouts succeeding is drawn again at its own covariance (no ``fallback_shrink``): that noise
    is part of the distribution that succeeded, and a narrower one can miss where it hit."""
    fallback_noise: float = 2.0
    """A batch is dropped only if it also costs more than the best's mean by this many standard
    errors of the difference (from the best's own batch spread), so that sampling noise alone
    does not drop steps while little has been gained; 0: the tolerance alone."""
    line_search: str = ""
    """A sampled line search over the step's size: multipliers of the step's KL bound, separated by
    commas or spaces (e.g. 4,16,64,256,1024; spaces in gpskit compare's method list). After each
    update the step is also taken at these multiples from the same models; every candidate and the
    step itself get one noiseless rollout (counted as samples) and the cheapest draws the next
    batch. Empty: off."""

    def __post_init__(self):
        check_bools(self, ("fallback", "fallback_keeps_solved_noise"))
        check_nonnegative(self, ("fallback_tolerance", "fallback_noise"))
        check_fraction(self, "fallback_shrink")
        _ = self.line_search_mults      # a bad value is refused here, by name

    @property
    def line_search_mults(self) -> tuple[float, ...]:
        """:attr:`line_search` as numbers (empty when off)."""
        text = self.line_search
        if not isinstance(text, str):
            raise ValueError(f"line_search: expected comma-separated numbers, got {text!r}")
        try:
            mults = tuple(float(m) for m in re.split(r"[,\s]+", text.strip())) if text.strip() else ()
        except ValueError:
            raise ValueError(f"line_search: expected numbers separated by commas or spaces (e.g. 4,16,64), "
                             f"got {text!r}") from None
        if any(not (np.isfinite(m) and m > 0) for m in mults):
            raise ValueError(f"line_search: the multipliers must be positive and finite, got {text!r}")
        return mults


@dataclass(frozen=True, eq=False)
class ConditionState(StepCondition):
    """Per-condition state: the trajectory step's, and the best controller measured so far."""

    best: BestController | None = None
    resampled: bool = False
    """``controller`` is ``best.controller`` drawn again after a fallback."""
    step_taken: float = 0.0
    """The step multiplier of the update that made ``controller`` (0: no step was taken: the
    first controller, a fallback or a failed eta search)."""
    mostly_in: bool = False
    """That update's batch had at least ``step.solved_share`` of its rollouts succeeding: its step
    took the mostly-in bound (``solved_max_step_mult``), and the line search leaves it as it is."""
    measured_cost: float | None = None
    """E[prev_controller] under (prev_dynamics, prev_cost), as the step adaptation that ran with
    them measured it: the next adaptation's cost of the controller it starts from (None: not
    computed, as after a fallback or in a checkpoint without it; then computed again, to the bit)."""


@dataclass(eq=False)
class LQRFLMState:
    """Algorithm state. ``priors`` are updated in place by :func:`iteration`."""

    iteration: int
    samples: int
    conditions: list[ConditionState] = field(metadata=stored_as("cond{}"))
    priors: list[GMMPrior | None] = field(default_factory=list, metadata=stored_as("prior{}"))


def init_state(config: LQRFLMConfig, controllers: list[LinearGaussianController], seed: int = 0) -> LQRFLMState:
    """Start from one initial controller per condition."""
    if not controllers:
        raise ValueError("controllers: need one initial controller per condition, got none")
    return LQRFLMState(iteration=0, samples=0,
                       conditions=[ConditionState(c, eta=config.step.init_eta) for c in controllers],
                       priors=[config.dynamics.make_prior(seed + i) for i in range(len(controllers))])


def update_condition(config: LQRFLMConfig, cs: ConditionState, batch: SampleBatch, cost: Cost,
                     prior: GMMPrior | None, limits=None, totals: np.ndarray | None = None) -> tuple[ConditionState, dict]:
    """One LQR-FLM step for one condition; returns the new condition state and diagnostics.
    ``totals``: the batch's trajectory costs, one per rollout, if the caller has them already."""
    if prior is not None:
        prior.update(batch.X, batch.U)
    step = config.step
    best = cs.best
    if config.fallback:
        if totals is None:
            totals = cost.evaluate(batch.X, batch.U).sum(axis=1)
        error = float(np.std(totals, ddof=1) / np.sqrt(len(totals))) if len(totals) > 1 else 0.0
        keep, best = judge_batch(cs.best, cs.controller, float(np.mean(totals)), cs.step_mult, cs.eta, cs.resampled,
                                 config.fallback_tolerance, error if np.isfinite(error) else 0.0, config.fallback_noise,
                                 batch.success_share)
        if not keep:
            return fall_back(config, cs, best, batch.condition)
    dyn = fit_dynamics(batch.X, batch.U, prior=prior, regularization=config.dynamics.regularization)
    qc = step.expand(cost, batch.X, batch.U)
    known = {"previous": cs.measured_cost}
    step_mult = adapt_step_mult(step, cs.step_mult, (cs.prev_dynamics, cs.prev_cost), (dyn, qc),
                                cs.prev_controller, cs.controller, known=known)
    step_mult = step.solved_step_mult(step_mult, batch.success_share)
    solved = step.shrinks(batch.solved, cs.solved_shrinks)
    failed = False
    try:
        result = trajectory_step(step, dyn, qc, cs.controller, step_mult, cs.eta, limits=limits, shrink=solved)
    except EtaSearchError as err:
        # Keep the controller (a zero step) and shrink the next step, to no less than the floor
        # (the solved bound may take it below again); the next batch refits.
        log.warning("condition %d: %s; keeping the current controller and narrowing the step", batch.condition, err)
        result, failed = KLUpdate(cs.controller, cs.eta, 0.0, err.kl_bound, False, 0, 0, str(err)), True
        step_mult = max(step.min_step_mult, 0.1 * step_mult)
        solved = False
    # Without the adaptation the multiplier is 1: a narrowing (a failed search here, a fallback)
    # applies to the one step that follows it, not to every later one.
    stored = step_mult if step.adaptive_step or failed else 1.0
    new = ConditionState(controller=result.controller, step_mult=stored, eta=result.eta, prev_controller=cs.controller,
                         prev_dynamics=dyn, prev_cost=qc, best=best, solved_shrinks=cs.solved_shrinks + int(solved),
                         step_taken=0.0 if failed else step_mult, mostly_in=step.mostly_in(batch.success_share),
                         measured_cost=known.get("measured"))
    info = {"kl": result.kl, "kl_bound": result.kl_bound, "eta": result.eta, "step_mult": step_mult,
            "not_pd": result.not_pd, "kl_converged": result.converged, "update_failed": failed, "fallback": False,
            "solved": solved}
    return new, info


def fall_back(config: LQRFLMConfig, cs: ConditionState, best: BestController,
              condition: int) -> tuple[ConditionState, dict]:
    """Drop ``cs.controller``: the next batch comes from the best controller, its covariance
    times ``fallback_shrink`` (the batch said the task is sensitive here: explore less; not
    when ``fallback_keeps_solved_noise`` and the best's batches were mostly in), with
    half the smaller of the two step multipliers, never below ``min_step_mult`` (after a small
    step from a mostly-in batch, below the floor, that is the floor; the solved bound narrows
    the step again if the resampled batch is mostly in). No step is taken and the next iteration
    does not adapt the step (there is no prediction of the resampled controller to check)."""
    log.info("condition %d: the batch costs clearly more than the best controller's (%.4g); "
             "drawing the best controller again", condition, best.cost)
    keep_noise = config.fallback_keeps_solved_noise and config.step.mostly_in(best.share)
    again = best.controller if keep_noise else scaled_covariance(best.controller, config.fallback_shrink)
    best = replace(best, controller=again)
    # Without the adaptation the multiplier is 1, so the narrowed step is half of it.
    base = min(cs.step_mult, best.step_mult) if config.step.adaptive_step else 1.0
    step_mult = max(config.step.min_step_mult, 0.5 * base)
    new = ConditionState(controller=again, step_mult=step_mult, eta=best.eta, prev_controller=cs.controller,
                         best=best, resampled=True, solved_shrinks=cs.solved_shrinks)
    info = {"kl": 0.0, "kl_bound": 0.0, "eta": best.eta, "step_mult": step_mult, "not_pd": 0,
            "kl_converged": True, "update_failed": False, "fallback": True, "solved": False}
    return new, info


def line_search_candidates(config: LQRFLMConfig, cs: ConditionState, limits=None) -> list[ConditionState]:
    """The step that made ``cs.controller`` taken again from the same models, controller and
    cost at each of ``config.line_search``'s multiples of its step multiplier (each candidate's
    ``step_taken`` says which); a multiple whose eta search fails is left out. None when no step
    was taken, or when the batch was mostly in: its small step is the one wanted there (a solved
    batch, whose step also shrinks the covariance, is mostly in). The adaptive ``step_mult``
    stays the step's own."""
    if cs.step_taken <= 0.0 or cs.prev_dynamics is None or cs.mostly_in:
        return []
    out = []
    for mult in config.line_search_mults:
        try:
            r = trajectory_step(config.step, cs.prev_dynamics, cs.prev_cost, cs.prev_controller,
                                mult * cs.step_taken, cs.eta, limits=limits)
        except EtaSearchError as err:
            log.info("line search at %g times the step: %s; left out", mult, err)
            continue
        out.append(replace(cs, controller=r.controller, eta=r.eta, step_taken=mult * cs.step_taken))
    return out


def choose(state: LQRFLMState, candidates: list[list[ConditionState]],
           trial_costs: list[list[float]]) -> tuple[LQRFLMState, dict]:
    """Per condition, the candidate whose noiseless rollout cost the least (``inf`` for one that
    went unstable; ties to the earlier, so to the step itself on equal cost); every trial counts
    as a sample. ``candidates[c]`` is empty (no search: the condition is kept) or starts with
    ``state.conditions[c]`` itself, the step as taken. ``line_search`` in the returned row: the
    mean over conditions of the chosen multiple of the step (1: the step itself, and a
    condition without a search)."""
    if len(candidates) != len(state.conditions) or len(trial_costs) != len(candidates):
        raise ValueError(f"candidates, trial_costs: expected one list per condition ({len(state.conditions)}), "
                         f"got {len(candidates)} and {len(trial_costs)}")
    conditions, chosen, trials = [], [], 0
    for cs, cands, tc in zip(state.conditions, candidates, trial_costs):
        if len(cands) != len(tc):
            raise ValueError(f"trial_costs: expected one per candidate ({len(cands)}), got {len(tc)}")
        trials += len(tc)
        if not cands:
            conditions.append(cs)
            chosen.append(1.0)
            continue
        costs = np.asarray(tc, dtype=float)
        i = int(np.argmin(np.where(np.isfinite(costs), costs, np.inf)))
        conditions.append(cands[i])
        chosen.append(cands[i].step_taken / cs.step_taken if cs.step_taken > 0 else 1.0)
    samples = state.samples + trials
    info = {"samples": samples, "line_search": float(np.mean(chosen))}
    return replace(state, samples=samples, conditions=conditions), info


def iteration(config: LQRFLMConfig, state: LQRFLMState, batches: list[SampleBatch],
              costs: list[Cost], limits=None) -> tuple[LQRFLMState, dict]:
    """Improve every condition's controller from its batch; returns the state and a metrics row.

    ``limits = (low, high)``: the task's action limits, used when ``config.step.action_limits``.
    The metrics describe the batches (the controllers before this update): ``distance`` and
    ``cost`` are means over all samples, ``samples`` counts real rollouts including these.
    """
    if len(batches) != len(state.conditions) or len(costs) != len(state.conditions):
        raise ValueError(f"batches, costs: expected one per condition ({len(state.conditions)}), "
                         f"got {len(batches)} and {len(costs)}")
    sums = [c.evaluate(b.X, b.U).sum(axis=1) for b, c in zip(batches, costs)]
    new_conditions, infos = [], []
    for cs, batch, prior, cost, total in zip(state.conditions, batches, state.priors, costs, sums):
        new, info = update_condition(config, cs, batch, cost, prior, limits, total)
        new_conditions.append(new)
        infos.append(info)
    n = sum(b.N for b in batches)
    metrics = {"iteration": state.iteration, "samples": state.samples + n,
               "distance": float(np.mean(np.concatenate([b.distance for b in batches]))),
               "cost": float(np.concatenate(sums).mean()),
               **{key: float(np.mean([i[key] for i in infos])) for key in ("kl", "kl_bound", "eta", "step_mult")},
               "not_pd": int(sum(i["not_pd"] for i in infos)),
               "kl_converged": bool(all(i["kl_converged"] for i in infos)),
               "update_failed": int(sum(i["update_failed"] for i in infos)),
               "fallbacks": int(sum(i["fallback"] for i in infos))}
    new_state = replace(state, iteration=state.iteration + 1, samples=state.samples + n, conditions=new_conditions)
    return new_state, metrics


class LQRFLM(Algorithm):
    """Runner adapter for LQR-FLM: samples each condition's linear-Gaussian controller."""

    name = "lqr-flm"
    config_field = "lqr_flm"
    state_class = LQRFLMState

    @staticmethod
    def default_samples(config: LQRFLMConfig) -> int:
        """The paper's: 5 with the GMM prior, 20 without."""
        return 5 if config.dynamics.prior == "gmm" else 20

    @staticmethod
    def rollouts_per_iteration(config: LQRFLMConfig, samples: int) -> int:
        """The batch and, with ``line_search``, its noiseless trials: the step and each multiple
        (none after a fallback or once mostly in, so this is the most)."""
        mults = config.line_search_mults
        return samples + (1 + len(mults) if mults else 0)

    def init_state(self, initial_controllers, seed):
        return init_state(self.config, initial_controllers, seed)

    def actors(self, state: LQRFLMState):
        return [cs.controller for cs in state.conditions]

    def previous_actors(self, state: LQRFLMState):
        """The controllers that drew the last batch (None before the first iteration)."""
        if any(cs.prev_controller is None for cs in state.conditions):
            return None
        return [cs.prev_controller for cs in state.conditions]

    def iteration(self, state, batches, extra=None):
        self.check_no_extra(extra)
        costs = [self.task.cost_for(b.condition) for b in batches]
        return iteration(self.config, state, batches, costs, self._limits())

    def _limits(self):
        return self.task.action_low, self.task.action_high

    def candidates(self, state: LQRFLMState):
        """With ``line_search``: per condition the step as taken, then the larger ones."""
        if not self.config.line_search_mults:
            return None
        out = []
        for cs in state.conditions:
            more = line_search_candidates(self.config, cs, self._limits())
            out.append([(c.controller, c) for c in [cs, *more]] if more else [])
        return out

    def choose(self, state, candidates, trials):
        """The cheapest trial by the task's cost (an unstable one, None, scores infinite)."""
        costs = [[float(self.task.cost_for(c).evaluate(t.X, t.U).sum()) if t is not None else float("inf")
                  for t in trajs] for c, trajs in enumerate(trials)]
        return choose(state, [[c for _, c in cands] for cands in candidates], costs)
