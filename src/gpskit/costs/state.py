"""State costs: distances of selected points to targets, a plain quadratic in the state, and a
quadratic in the state (an observation, for a gymnasium env) and the action."""

from __future__ import annotations

from typing import Sequence

import numpy as np

from gpskit._checks import as_array, check_pd
from gpskit.costs.base import Cost, CostDerivatives
from gpskit.costs.ramps import _check_ramp, _check_xu, _per_item, _ramped, _zeros_derivs


def _check_target(name: str, target, dim: int) -> np.ndarray:
    """A fixed target [dim] or a time-varying one [T, dim]."""
    tgt = as_array(name, target)
    if tgt.ndim == 0 and dim == 1:
        tgt = tgt.reshape(1)
    if not ((tgt.ndim == 1 and tgt.shape[0] == dim) or (tgt.ndim == 2 and tgt.shape[1] == dim and tgt.shape[0] >= 1)):
        raise ValueError(f"{name}: expected shape [{dim}] or [T, {dim}], got {list(tgt.shape)}")
    return tgt


def _target_for(name: str, tgt: np.ndarray, T: int) -> np.ndarray:
    """The target as [dim] or [T, dim], checked against the trajectories' length ``T``."""
    if tgt.ndim == 2 and tgt.shape[0] != T:
        raise ValueError(f"{name}: time-varying target has {tgt.shape[0]} steps but the trajectories have T={T}")
    return tgt


def _check_index(name: str, idx, dX: int | None) -> np.ndarray:
    arr = np.asarray(idx)
    if arr.ndim == 0:
        raise ValueError(f"{name}: expected a 1-d array of state indices (e.g. [6, 7]), got {idx!r}; "
                         "points is a list with one index array per point")
    if arr.ndim != 1 or arr.size == 0:
        raise ValueError(f"{name}: expected a non-empty 1-d array of state indices, got shape {arr.shape}")
    if arr.dtype == bool or not np.issubdtype(arr.dtype, np.integer):
        raise ValueError(f"{name}: expected integer state indices, got dtype {arr.dtype}")
    if np.any(arr < 0):
        raise ValueError(f"{name}: state indices must be >= 0, got {arr.tolist()}")
    if dX is not None and np.any(arr >= dX):
        raise ValueError(f"{name}: state indices must be < dX={dX}, got {arr.tolist()}")
    if np.unique(arr).size != arr.size:
        raise ValueError(f"{name}: repeated state index in {arr.tolist()}")
    return arr.astype(np.intp)


class StateTargetCost(Cost):
    """``l_t = ramp_t · Σ_p (½ w_l2 d_p² + ½ w_log log(d_p² + alpha))``, d_p = |x[points[p]] − targets[p]|
    (a target [dim], or [T, dim] moving with time; w_l2, w_log, alpha scalars or one per point); no
    dependence on u. The log term rewards getting very close (what gets a peg into a tight hole,
    docs/algorithms.md, "Costs"); its curvature along r is w_log (alpha − d²)/(d² + alpha)², about
    −w_log/d² beyond sqrt(alpha), so a point's exact Hessian is indefinite from there out to about
    d = sqrt(w_log/w_l2) (0.32 on the peg tasks). The Gauss-Newton Hessian
    (:meth:`gauss_newton_derivatives`; with ``gauss_newton=True`` also :meth:`derivatives`) drops
    the negative part, −w_log·2 r rᵀ/(d² + alpha)², and keeps value and gradient. ``dX``, if
    given, is checked against the indices and against X."""

    _fresh_derivatives = True

    def __init__(self, points: Sequence, targets: Sequence, w_l2=1.0, w_log=1.0, alpha=1e-5,
                 ramp=None, dX: int | None = None, gauss_newton: bool = False):
        if dX is not None and (isinstance(dX, bool) or not isinstance(dX, (int, np.integer)) or dX < 1):
            raise ValueError(f"dX: expected an integer >= 1 or None, got {dX!r}")
        points = list(points)
        targets = list(targets)
        if len(points) == 0:
            raise ValueError("points: expected at least one point")
        if len(targets) != len(points):
            raise ValueError(f"targets: expected one target per point ({len(points)}), got {len(targets)}")
        self.points = [_check_index(f"points[{p}]", idx, dX) for p, idx in enumerate(points)]
        self.targets = [_check_target(f"targets[{p}]", tgt, idx.shape[0])
                        for p, (idx, tgt) in enumerate(zip(self.points, targets))]
        n = len(self.points)
        self.w_l2 = _per_item("w_l2", w_l2, n)
        self.w_log = _per_item("w_log", w_log, n)
        self.alpha = _per_item("alpha", alpha, n, positive=True)
        self.ramp = _check_ramp(ramp)
        self.dX = None if dX is None else int(dX)
        self.gauss_newton = bool(gauss_newton)
        self._max_index = max(int(idx.max()) for idx in self.points)

    def __repr__(self) -> str:
        return (f"StateTargetCost(points={[p.tolist() for p in self.points]}, w_l2={self.w_l2.tolist()}, "
                f"w_log={self.w_log.tolist()}, alpha={self.alpha.tolist()}, gauss_newton={self.gauss_newton})")

    def _check(self, X, U):
        X, U = _check_xu(X, U, dX=self.dX)
        if X.shape[-1] <= self._max_index:
            raise ValueError(f"X: has dX={X.shape[-1]} but points use state index {self._max_index}")
        return X, U

    def _residuals(self, X: np.ndarray):
        T = X.shape[-2]
        for p, idx in enumerate(self.points):
            tgt = _target_for(f"targets[{p}]", self.targets[p], T)
            yield p, idx, X[..., idx] - tgt  # [..., T, dim]

    def evaluate(self, X, U) -> np.ndarray:
        X, U = self._check(X, U)
        l = np.zeros(X.shape[:-1])
        for p, _, r in self._residuals(X):
            d2 = np.einsum("...i,...i->...", r, r)
            l += 0.5 * self.w_l2[p] * d2 + 0.5 * self.w_log[p] * np.log(d2 + self.alpha[p])
        return _ramped(l, self.ramp, X.shape[-2])

    def derivatives(self, X, U) -> CostDerivatives:
        return self._derivatives(X, U, self.gauss_newton)

    def gauss_newton_derivatives(self, X, U) -> CostDerivatives:
        return self._derivatives(X, U, True)

    def _derivatives(self, X, U, gauss_newton: bool) -> CostDerivatives:
        X, U = self._check(X, U)
        d = _zeros_derivs(X.shape[:-1], X.shape[-1], U.shape[-1])
        l, lx, lxx = d["l"], d["lx"], d["lxx"]
        for p, idx, r in self._residuals(X):
            wl2, wlog, alpha = self.w_l2[p], self.w_log[p], self.alpha[p]
            d2 = np.einsum("...i,...i->...", r, r)
            s = d2 + alpha
            l += 0.5 * wl2 * d2 + 0.5 * wlog * np.log(s)
            coef = wl2 + wlog / s                                   # [..., T]
            lx[..., idx] += coef[..., None] * r
            H = coef[..., None, None] * np.eye(idx.shape[0])
            if not gauss_newton:
                H = H - (2.0 * wlog / s**2)[..., None, None] * (r[..., :, None] * r[..., None, :])
            lxx[..., idx[:, None], idx[None, :]] += H
        return _ramped(CostDerivatives(**d), self.ramp, X.shape[-2])


class StateQuadraticCost(Cost):
    """``l_t = ramp_t · ½ (x_t − x*_t)ᵀ Q (x_t − x*_t)``: Q [dX, dX] positive semi-definite, target [dX]
    or [T, dX], ramp optional [T]."""

    _fresh_derivatives = True

    def __init__(self, Q, target, ramp=None):
        Q = as_array("Q", Q, 2)
        if Q.shape[0] != Q.shape[1] or Q.shape[0] == 0:
            raise ValueError(f"Q: expected a square matrix [dX, dX], got shape {list(Q.shape)}")
        check_pd("Q", Q, semi=True)
        self.Q = 0.5 * (Q + Q.T)
        self.dX = Q.shape[0]
        self.target = _check_target("target", target, self.dX)
        self.ramp = _check_ramp(ramp)

    def __repr__(self) -> str:
        return f"StateQuadraticCost(dX={self.dX}, target shape={list(self.target.shape)})"

    def _residual(self, X, U):
        X, U = _check_xu(X, U, dX=self.dX)
        return X, U, X - _target_for("target", self.target, X.shape[-2])

    def evaluate(self, X, U) -> np.ndarray:
        X, U, r = self._residual(X, U)
        l = 0.5 * np.einsum("...i,ij,...j->...", r, self.Q, r)
        return _ramped(l, self.ramp, X.shape[-2])

    def derivatives(self, X, U) -> CostDerivatives:
        X, U, r = self._residual(X, U)
        d = _zeros_derivs(X.shape[:-1], self.dX, U.shape[-1])
        d["lx"] = r @ self.Q  # Q symmetric
        d["l"] = 0.5 * np.einsum("...i,...i->...", d["lx"], r)
        d["lxx"][...] = self.Q
        return _ramped(CostDerivatives(**d), self.ramp, X.shape[-2])


class DistanceCost(Cost):
    """``l_t = ramp_t · w · (sqrt(|r|² + smooth²) − smooth)`` with r = x[a] − x[b] or x[a] − target: the
    distance terms of gymnasium's MuJoCo rewards. ``smooth = 0`` is |r| itself with its exact
    derivatives (curvature unbounded as |r| → 0; at r = 0 the gradient 0 and the curvature of
    ``smooth = 1e-9``); ``smooth > 0`` rounds the cone's tip into a paraboloid of curvature w/smooth."""

    _fresh_derivatives = True

    def __init__(self, a, b=None, target=None, weight=1.0, smooth=0.0, ramp=None, dX: int | None = None):
        if dX is not None and (isinstance(dX, bool) or not isinstance(dX, (int, np.integer)) or dX < 1):
            raise ValueError(f"dX: expected an integer >= 1 or None, got {dX!r}")
        self.a = _check_index("a", a, dX)
        if (b is None) == (target is None):
            raise ValueError("b, target: give exactly one (the second point's state indices, or a fixed target)")
        self.b = None if b is None else _check_index("b", b, dX)
        if self.b is not None and self.b.shape != self.a.shape:
            raise ValueError(f"b: expected {self.a.shape[0]} indices like a, got {self.b.tolist()}")
        self.target = None if target is None else _check_target("target", target, self.a.shape[0])
        self.weight = _per_item("weight", weight, 1)[0]
        self.smooth = _per_item("smooth", smooth, 1)[0]
        self.ramp = _check_ramp(ramp)
        self.dX = None if dX is None else int(dX)
        self._max_index = int(max(self.a.max(), -1 if self.b is None else self.b.max()))

    def __repr__(self) -> str:
        other = f"b={self.b.tolist()}" if self.b is not None else f"target shape={list(self.target.shape)}"
        return f"DistanceCost(a={self.a.tolist()}, {other}, weight={self.weight}, smooth={self.smooth})"

    def _residual(self, X, U):
        X, U = _check_xu(X, U, dX=self.dX)
        if X.shape[-1] <= self._max_index:
            raise ValueError(f"X: has dX={X.shape[-1]} but the cost uses state index {self._max_index}")
        if self.b is not None:
            return X, U, X[..., self.a] - X[..., self.b]
        return X, U, X[..., self.a] - _target_for("target", self.target, X.shape[-2])

    def evaluate(self, X, U) -> np.ndarray:
        X, U, r = self._residual(X, U)
        s = np.sqrt(np.einsum("...i,...i->...", r, r) + self.smooth ** 2)
        l = self.weight * (s - self.smooth)
        return _ramped(l, self.ramp, X.shape[-2])

    def derivatives(self, X, U) -> CostDerivatives:
        X, U, r = self._residual(X, U)
        d = _zeros_derivs(X.shape[:-1], X.shape[-1], U.shape[-1])
        n = self.a.shape[0]
        s = np.sqrt(np.einsum("...i,...i->...", r, r) + self.smooth ** 2)
        d["l"] = self.weight * (s - self.smooth)
        safe = np.maximum(s, 1e-9)
        g = self.weight * r / safe[..., None]                                    # dl/dr
        H = (self.weight / safe)[..., None, None] * (np.eye(n) - r[..., :, None] * r[..., None, :]
                                                     / (safe ** 2)[..., None, None])
        d["lx"][..., self.a] += g
        d["lxx"][..., self.a[:, None], self.a[None, :]] += H
        if self.b is not None:   # r = x[a] - x[b]: the b block enters with the opposite sign
            d["lx"][..., self.b] -= g
            d["lxx"][..., self.b[:, None], self.b[None, :]] += H
            d["lxx"][..., self.a[:, None], self.b[None, :]] -= H
            d["lxx"][..., self.b[:, None], self.a[None, :]] -= H
        return _ramped(CostDerivatives(**d), self.ramp, X.shape[-2])


class QuadraticObsCost(Cost):
    """``l_t = ramp_t · ½ (o_t − o*_t)ᵀ Q (o_t − o*_t) + ½ u_tᵀ R u_t`` (docs/gym.md): Q [dO, dO] PSD or
    diagonal weights [dO], target [dO] or [T, dO], R a scalar, [dU] or [dU, dU] PSD; the ramp
    multiplies the observation term only."""

    _fresh_derivatives = True

    def __init__(self, Q, target, R=0.0, ramp=None):
        Q = as_array("Q", Q)
        if Q.ndim == 1:
            if np.any(Q < 0):
                raise ValueError(f"Q: diagonal weights must be >= 0, got {Q.tolist()}")
            Q = np.diag(Q)
        self._state = StateQuadraticCost(Q, target, ramp=ramp)
        self.dX = self._state.dX
        R = as_array("R", R)
        if R.ndim == 0:
            if R < 0:
                raise ValueError(f"R: must be >= 0, got {float(R)}")
            self.dU = None
        elif R.ndim == 1:
            if R.size == 0 or np.any(R < 0):
                raise ValueError(f"R: diagonal weights must be a non-empty vector >= 0, got {R.tolist()}")
            self.dU = R.shape[0]
        elif R.ndim == 2:
            if R.shape[0] != R.shape[1] or R.shape[0] == 0:
                raise ValueError(f"R: expected a square matrix [dU, dU], got shape {list(R.shape)}")
            check_pd("R", R, semi=True)
            R = 0.5 * (R + R.T)
            self.dU = R.shape[0]
        else:
            raise ValueError(f"R: expected a scalar, [dU] or [dU, dU], got shape {list(R.shape)}")
        self.R = R

    @property
    def Q(self) -> np.ndarray:
        return self._state.Q

    @property
    def target(self) -> np.ndarray:
        return self._state.target

    def __repr__(self) -> str:
        return f"QuadraticObsCost(dX={self.dX}, dU={self.dU}, R shape={list(self.R.shape)})"

    def _R(self, dU: int) -> np.ndarray:
        return self.R if self.R.ndim == 2 else np.diag(np.broadcast_to(self.R, (dU,)))

    def evaluate(self, X, U) -> np.ndarray:
        X, U = _check_xu(X, U, dX=self.dX, dU=self.dU)
        R = self._R(U.shape[-1])
        return self._state.evaluate(X, U) + 0.5 * np.einsum("...i,ij,...j->...", U, R, U)

    def derivatives(self, X, U) -> CostDerivatives:
        X, U = _check_xu(X, U, dX=self.dX, dU=self.dU)
        d = self._state.derivatives(X, U)
        R = self._R(U.shape[-1])
        lu = U @ R
        luu = np.broadcast_to(R, U.shape + (U.shape[-1],)).copy()
        return CostDerivatives(d.l + 0.5 * np.einsum("...i,...i->...", lu, U), d.lx, d.lu + lu,
                               d.lxx, d.luu + luu, d.lux)
