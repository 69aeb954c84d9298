"""Algorithms the runner can drive, by command-line name."""

from gpskit.algorithms.base import Algorithm
from gpskit.algorithms.lqr_flm import LQRFLM, LQRFLMConfig, LQRFLMState
from gpskit.algorithms.gps import GPS, GPSConfig
from gpskit.algorithms.mdgps import MDGPS, MDGPSConfig
from gpskit.algorithms.reps import REPS, REPSConfig, REPSSynthetic, REPSSyntheticConfig
from gpskit.algorithms.rwr import RWR, RWRConfig
from gpskit.algorithms.cem import CEM, CEMConfig
from gpskit.algorithms.pilco import PILCO, PILCOConfig
from gpskit.algorithms.ilqg import ILQG, ILQGConfig

ALGORITHMS: dict[str, type[Algorithm]] = {"lqr-flm": LQRFLM, "gps": GPS, "mdgps": MDGPS}
ALGORITHMS.update({"reps": REPS, "reps-synthetic": REPSSynthetic, "rwr": RWR, "cem": CEM, "pilco": PILCO, "ilqg": ILQG})

__all__ = ["ALGORITHMS", "Algorithm", "LQRFLM", "LQRFLMConfig", "LQRFLMState", "GPS", "GPSConfig", "MDGPS",
           "MDGPSConfig", "REPS", "REPSConfig", "REPSSynthetic", "REPSSyntheticConfig", "RWR", "RWRConfig", "CEM",
           "CEMConfig", "PILCO", "PILCOConfig", "ILQG", "ILQGConfig"]
