"""The import path that README and docs/gym.md gave for :class:`GymTask` in gpskit 0.1.0;
the class lives in :mod:`gpskit.tasks.gym_task`, the cost in :mod:`gpskit.costs`."""

from gpskit.costs import QuadraticObsCost
from gpskit.tasks.gym_task import GymTask

__all__ = ["GymTask", "QuadraticObsCost"]
