"""The cost interface: per-step values l [..., T] and exact derivatives on trajectories
X [..., T, dX], U [..., T, dU], and their quadratic expansion around samples."""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass

import numpy as np

from gpskit._checks import as_array
from gpskit.types import QuadraticCost


@dataclass(frozen=True, eq=False)
class CostDerivatives:
    """Per-step value and derivatives: l [..., T], lx [..., T, dX], lu [..., T, dU],
    lxx [..., T, dX, dX], luu [..., T, dU, dU], lux [..., T, dU, dX]."""

    l: np.ndarray
    lx: np.ndarray
    lu: np.ndarray
    lxx: np.ndarray
    luu: np.ndarray
    lux: np.ndarray

    def __add__(self, other: "CostDerivatives") -> "CostDerivatives":
        return CostDerivatives(self.l + other.l, self.lx + other.lx, self.lu + other.lu,
                               self.lxx + other.lxx, self.luu + other.luu, self.lux + other.lux)

    def scale(self, w) -> "CostDerivatives":
        """Multiply by a scalar or by per-step weights ``w`` [T]."""
        w = np.asarray(w, dtype=float)
        return CostDerivatives(self.l * w, self.lx * w[..., None], self.lu * w[..., None],
                               self.lxx * w[..., None, None], self.luu * w[..., None, None],
                               self.lux * w[..., None, None])

    def _add_in_place(self, other: "CostDerivatives") -> "CostDerivatives":
        """``self + other`` written into these arrays (as :meth:`_scale_in_place`: only for
        derivatives that nothing else holds); fields whose sum has another shape or type are
        added anew."""
        fields = {}
        for name in ("l", "lx", "lu", "lxx", "luu", "lux"):
            a, b = getattr(self, name), getattr(other, name)
            same = (np.shape(b) == a.shape or np.ndim(b) == 0) and np.result_type(a, b) == a.dtype
            fields[name] = np.add(a, b, out=a) if same else a + b
        return CostDerivatives(**fields)

    def _scale_in_place(self, w: np.ndarray) -> "CostDerivatives":
        """:meth:`scale` by per-step weights ``w`` [T] written into these arrays (the same
        products, no new arrays): only for derivatives that nothing else holds, as a cost's
        own freshly built ones."""
        for a, wa in ((self.l, w), (self.lx, w[..., None]), (self.lu, w[..., None]), (self.lxx, w[..., None, None]),
                      (self.luu, w[..., None, None]), (self.lux, w[..., None, None])):
            np.multiply(a, wa, out=a)
        return self


class Cost(ABC):
    """A differentiable per-step cost on (x_t, u_t)."""

    #: Whether :meth:`derivatives` and :meth:`gauss_newton_derivatives` return arrays that nothing
    #: else holds (built afresh per call), so that a :class:`~gpskit.costs.CostSum` may add the
    #: next terms into them in place. Read from the cost's own class only: a subclass that does
    #: not set it (one that caches its derivatives, say) counts as False.
    _fresh_derivatives = False

    @abstractmethod
    def derivatives(self, X: np.ndarray, U: np.ndarray) -> CostDerivatives:
        """Value and exact first/second derivatives at X [..., T, dX], U [..., T, dU]."""

    def evaluate(self, X: np.ndarray, U: np.ndarray) -> np.ndarray:
        """Per-step cost [..., T]. Subclasses may override with a cheaper path."""
        return self.derivatives(X, U).l

    def gauss_newton_derivatives(self, X: np.ndarray, U: np.ndarray) -> CostDerivatives:
        """Value and gradient of :meth:`derivatives` with a positive semi-definite Gauss-Newton
        Hessian where the exact one is indefinite; costs without such a form (or whose Hessian
        is semi-definite already) return their exact derivatives."""
        return self.derivatives(X, U)

    def __add__(self, other: "Cost") -> "Cost":
        if not isinstance(other, Cost):
            return NotImplemented
        from gpskit.costs.combine import CostSum

        return CostSum([self, other])


def quadratic_expansion(cost: Cost, X: np.ndarray, U: np.ndarray, gauss_newton: bool = False) -> QuadraticCost:
    """Second-order expansion of ``cost`` around samples X [N, T, dX], U [N, T, dU] (or one
    trajectory): the mean of the per-sample expansions in absolute coordinates,
    l(z) ≈ ½ zᵀ H z + zᵀ (g − H z₀) + l₀ − gᵀz₀ + ½ z₀ᵀ H z₀; H is the cost's Gauss-Newton
    Hessian with ``gauss_newton`` (:meth:`Cost.gauss_newton_derivatives`)."""
    X = as_array("X", X)
    U = as_array("U", U)
    if X.ndim == 2:
        X, U = X[None], U[None]
    if X.ndim != 3 or U.ndim != 3 or X.shape[:2] != U.shape[:2]:
        raise ValueError(f"X, U: expected shapes [N, T, dX] and [N, T, dU], got {list(X.shape)} and {list(U.shape)}")
    d = cost.gauss_newton_derivatives(X, U) if gauss_newton else cost.derivatives(X, U)
    dX = X.shape[-1]
    Z = np.concatenate([X, U], axis=-1)
    N, T, dZ = Z.shape
    # Only the symmetric part of H enters ½ zᵀHz; use it in the linear term too, so the model's
    # gradient at z₀ is g even when a cost hands back a (slightly) asymmetric lxx or luu. The
    # mixed blocks are lux and its transpose, symmetric as they stand, so only the diagonal
    # blocks take ½ (A + Aᵀ), each in its place in H (a whole-H sum would allocate and fault in
    # two more arrays of H's size).
    H = np.empty((N, T, dZ, dZ))
    for block, A in ((np.s_[..., :dX, :dX], d.lxx), (np.s_[..., dX:, dX:], d.luu)):
        A = np.broadcast_to(A, H[block].shape)          # a cost may hand back a shared block or a scalar
        np.add(A, np.swapaxes(A, -1, -2), out=H[block])
        H[block] *= 0.5
    H[..., dX:, :dX] = d.lux
    H[..., :dX, dX:] = np.swapaxes(d.lux, -1, -2)
    g = np.concatenate([d.lx, d.lu], axis=-1)
    Hz = np.einsum("ntij,ntj->nti", H, Z)
    cv = g - Hz
    cc = d.l - np.einsum("nti,nti->nt", g, Z) + 0.5 * np.einsum("nti,nti->nt", Z, Hz)
    return QuadraticCost._unchecked(H.mean(axis=0), cv.mean(axis=0), cc.mean(axis=0))
