"""PILCO with Gaussian-process dynamics and analytic moment matching (PyTorch, imported lazily).

:mod:`gpskit.algorithms.pilco.algorithm` holds the config, the state and the runner adapter
(no torch at import); :mod:`gpskit.algorithms.pilco.gp` the numerics.
"""

from gpskit.algorithms.pilco.algorithm import PILCO, GPHyper, PILCOConfig, PILCOState, transitions

__all__ = ["PILCO", "PILCOConfig", "PILCOState", "GPHyper", "transitions"]
