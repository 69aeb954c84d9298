"""Quadratic action (torque) penalty."""

from __future__ import annotations

import numpy as np

from gpskit._checks import as_array
from gpskit.costs.base import Cost, CostDerivatives
from gpskit.costs.ramps import _check_nonneg, _check_ramp, _check_xu, _ramped, _zeros_derivs


class ActionCost(Cost):
    """``l_t = ramp_t · ½ Σ_i w_i u_i²``: weights a scalar or a vector [dU], all >= 0; ramp optional [T]."""

    _fresh_derivatives = True

    def __init__(self, weights, ramp=None):
        w = as_array("weights", weights)
        if w.ndim > 1 or w.size == 0:
            raise ValueError(f"weights: expected a scalar or a non-empty vector [dU], got shape {w.shape}")
        _check_nonneg("weights", w)
        self.weights = w
        self.dU = None if w.ndim == 0 else w.shape[0]
        self.ramp = _check_ramp(ramp)

    def __repr__(self) -> str:
        return f"ActionCost(weights={self.weights.tolist()!r}, ramp={'None' if self.ramp is None else f'[{self.ramp.shape[0]}]'})"

    def _weights(self, dU: int) -> np.ndarray:
        return np.broadcast_to(self.weights, (dU,))

    def evaluate(self, X, U) -> np.ndarray:
        X, U = _check_xu(X, U, dU=self.dU)
        w = self._weights(U.shape[-1])
        l = 0.5 * np.einsum("...i,i->...", U * U, w)
        return _ramped(l, self.ramp, U.shape[-2])

    def derivatives(self, X, U) -> CostDerivatives:
        X, U = _check_xu(X, U, dU=self.dU)
        dX, dU = X.shape[-1], U.shape[-1]
        w = self._weights(dU)
        d = _zeros_derivs(U.shape[:-1], dX, dU)
        d["lu"] = U * w
        d["l"] = 0.5 * np.einsum("...i,...i->...", d["lu"], U)
        d["luu"][...] = np.diag(w)
        return _ramped(CostDerivatives(**d), self.ramp, U.shape[-2])
