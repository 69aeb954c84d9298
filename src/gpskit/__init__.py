"""gpskit: guided policy search under unknown dynamics. The core objects and functions are
importable from here; tasks, algorithms and the runner live in their subpackages."""

from gpskit.dynamics import GMMPrior, fit_dynamics
from gpskit.trajopt import forward_pass, kl_augmented_cost, kl_constrained_update, lqr_backward, trajectory_kl
from gpskit.types import LinearGaussianController, LinearGaussianDynamics, QuadraticCost

__version__ = "0.1.0"

__all__ = ["LinearGaussianController", "LinearGaussianDynamics", "QuadraticCost", "lqr_backward", "kl_augmented_cost",
           "forward_pass", "trajectory_kl", "kl_constrained_update", "fit_dynamics", "GMMPrior", "__version__"]
