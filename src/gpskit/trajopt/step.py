"""Expected costs under linear-Gaussian trajectory distributions and KL step adaptation."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from gpskit.trajopt.lqr import forward_pass
from gpskit.types import LinearGaussianController, LinearGaussianDynamics, QuadraticCost


def expected_cost(controller: LinearGaussianController, dynamics: LinearGaussianDynamics,
                  cost: QuadraticCost) -> float:
    """Σ_t E[l_t(z_t)] with z_t from the forward pass (the Laplace estimate of the cost)."""
    mu, sigma = forward_pass(controller, dynamics)
    return float(cost.expected(mu, sigma).sum())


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
