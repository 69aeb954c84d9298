"""Algorithms the runner can drive, by command-line name."""

from gpskit.algorithms.base import Algorithm
from gpskit.algorithms.lqr_flm import LQRFLM, LQRFLMConfig, LQRFLMState

ALGORITHMS: dict[str, type[Algorithm]] = {"lqr-flm": LQRFLM}

__all__ = ["ALGORITHMS", "Algorithm", "LQRFLM", "LQRFLMConfig", "LQRFLMState"]
