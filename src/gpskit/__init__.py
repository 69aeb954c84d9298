"""gpskit: guided policy search under unknown dynamics."""

from gpskit.types import LinearGaussianController, LinearGaussianDynamics, QuadraticCost

__version__ = "0.1.0"

__all__ = ["LinearGaussianController", "LinearGaussianDynamics", "QuadraticCost", "__version__"]
