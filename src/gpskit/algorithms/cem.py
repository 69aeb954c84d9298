"""The cross-entropy method (Rubinstein 1999) over time-varying linear-Gaussian controllers: equal
weights on the elites, the shared refit, and optional extra noise against covariance collapse (the
noisy CEM of Szita & Lőrincz 2006); docs/comparison.md."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from gpskit.algorithms.episodic import EpisodicAlgorithm, EpisodicConfig, cem_weights, check_number, kl_to_uniform
from gpskit.types import LinearGaussianController


@dataclass(frozen=True)
class CEMConfig(EpisodicConfig):
    """Settings of CEM (the cross-entropy method)."""

    elite_fraction: float = 0.2
    """Fraction of the samples (lowest cost) the refit uses, each with equal weight."""
    extra_noise: float = 0.0
    """Variance added to each action dimension after the refit, against covariance collapse."""
    noise_decay: float = 1.0
    """Factor applied to extra_noise per iteration (1: constant)."""

    def __post_init__(self):
        super().__post_init__()
        check_number(self, "elite_fraction", "noise_decay", lo=0.0, hi=1.0, strict=True)
        check_number(self, "extra_noise", lo=0.0)


class CEM(EpisodicAlgorithm):
    """CEM: equal weights on the elites, the weighted ML refit, optional extra noise."""

    name = "cem"
    config_field = "cem"

    def weights(self, costs):
        w = cem_weights(costs, self.config.elite_fraction)
        return w, {"kl": float(kl_to_uniform(w).mean())}

    def post_refit(self, controller: LinearGaussianController, state) -> LinearGaussianController:
        extra = self.config.extra_noise * self.config.noise_decay ** state.iteration
        if extra <= 0:
            return controller
        return LinearGaussianController(controller.K, controller.k, controller.covar + extra * np.eye(controller.dU))
