"""Reward-weighted regression (Peters & Schaal 2007) over time-varying linear-Gaussian controllers,
with a temperature relative to the batch's cost range (docs/comparison.md)."""

from __future__ import annotations

from dataclasses import dataclass

from gpskit.algorithms.episodic import EpisodicAlgorithm, EpisodicConfig, check_number, kl_to_uniform, rwr_weights


@dataclass(frozen=True)
class RWRConfig(EpisodicConfig):
    """Settings of RWR (reward-weighted regression)."""

    temperature: float = 0.1
    """Temperature as a fraction of the batch's cost range: the best sample weighs exp(1/τ) times the worst."""

    def __post_init__(self):
        super().__post_init__()
        check_number(self, "temperature", lo=0.0, strict=True)


class RWR(EpisodicAlgorithm):
    """RWR: exponentiated, normalised weights, then the weighted ML refit."""

    name = "rwr"
    config_field = "rwr"

    def weights(self, costs):
        w = rwr_weights(costs, self.config.temperature)
        return w, {"kl": float(kl_to_uniform(w).mean())}
