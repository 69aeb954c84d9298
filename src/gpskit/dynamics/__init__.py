"""Dynamics fitting: time-varying linear-Gaussian models from samples, with a GMM prior."""

from gpskit.dynamics.fit import condition, fit_dynamics, transition_points
from gpskit.dynamics.gmm import GaussianMixture
from gpskit.dynamics.prior import DynamicsConfig, DynamicsPrior, GMMPrior

__all__ = ["fit_dynamics", "condition", "transition_points", "GaussianMixture", "DynamicsPrior",
           "GMMPrior", "DynamicsConfig"]
