"""Costs on state-action trajectories with exact derivatives (pure numpy; torch only for FunctionCost)."""

from gpskit.costs.action import ActionCost
from gpskit.costs.base import Cost, CostDerivatives, quadratic_expansion
from gpskit.costs.combine import CostSum, FunctionCost
from gpskit.costs.ramps import RAMP_KINDS, time_ramp
from gpskit.costs.state import DistanceCost, QuadraticObsCost, StateQuadraticCost, StateTargetCost

__all__ = ["Cost", "CostDerivatives", "quadratic_expansion", "ActionCost", "StateTargetCost", "StateQuadraticCost",
           "DistanceCost", "QuadraticObsCost", "CostSum", "FunctionCost", "time_ramp", "RAMP_KINDS"]
