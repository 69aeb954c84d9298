"""Combining costs (weighted sums) and costs given as PyTorch functions."""

from __future__ import annotations

import inspect
from typing import Callable, Sequence

import numpy as np

from gpskit._checks import check_integer
from gpskit.costs.base import Cost, CostDerivatives
from gpskit.costs.ramps import _check_xu, _per_item, _zeros_derivs


class CostSum(Cost):
    """``l = Σ_i weights_i · costs_i`` (weights: None, all 1, or one number >= 0 per cost); ``a + b``
    on costs builds one, and adding to a CostSum appends rather than nests."""

    def __init__(self, costs: Sequence[Cost], weights=None):
        costs = list(costs)
        if not costs:
            raise ValueError("costs: expected at least one cost")
        for i, c in enumerate(costs):
            if not isinstance(c, Cost):
                raise ValueError(f"costs[{i}]: expected a gpskit.costs.Cost, got {type(c).__name__}")
        self.costs = costs
        self.weights = np.ones(len(costs)) if weights is None else _per_item("weights", weights, len(costs), "cost")

    def __repr__(self) -> str:
        return f"CostSum({self.costs!r}, weights={self.weights.tolist()})"

    def __add__(self, other: Cost) -> "CostSum":
        if not isinstance(other, Cost):
            return NotImplemented
        return CostSum(self.costs + [other], np.append(self.weights, 1.0))

    def _sum(self, part: Callable, scale: Callable, in_place: Callable | None = None):
        """Σ_i weights_i · part(costs_i) in cost order, ``scale(value, w)`` applied where w != 1.
        ``in_place(total, value)``: adds into ``total``, used once ``total`` is arrays of this
        sum's own (a term's fresh derivatives, a scaled copy or an earlier sum), so that a sum
        of large derivative arrays allocates no more of them than its first term did."""
        total, owned = None, False
        for w, c in zip(self.weights, self.costs):
            v = part(c) if w == 1.0 else scale(part(c), w)
            if total is None:
                total, owned = v, w != 1.0 or vars(type(c)).get("_fresh_derivatives", False)
            elif owned and in_place is not None:
                total = in_place(total, v)
            else:
                total, owned = total + v, True
        return total

    def evaluate(self, X, U) -> np.ndarray:
        return self._sum(lambda c: c.evaluate(X, U), lambda l, w: w * l)

    def derivatives(self, X, U) -> CostDerivatives:
        return self._sum(lambda c: c.derivatives(X, U), lambda d, w: d.scale(w), CostDerivatives._add_in_place)

    def gauss_newton_derivatives(self, X, U) -> CostDerivatives:
        return self._sum(lambda c: c.gauss_newton_derivatives(X, U), lambda d, w: d.scale(w),
                         CostDerivatives._add_in_place)


def _takes_time(fn: Callable) -> bool:
    """True if ``fn`` can be called as fn(x, u, t), False if only as fn(x, u)."""
    target = fn
    if callable(getattr(fn, "forward", None)):
        import torch

        if isinstance(fn, torch.nn.Module):
            # Its __call__ takes (*args, **kwargs); the real signature is forward's.
            target = fn.forward
    try:
        sig = inspect.signature(target)
    except (TypeError, ValueError):
        return False
    for n in (3, 2):
        try:
            sig.bind(*range(n))
            return n == 3
        except TypeError:
            continue
    raise ValueError(f"fn: must accept (x, u) or (x, u, t), got signature {sig}")


class FunctionCost(Cost):
    """A cost given as a PyTorch function ``fn(x, u)`` or ``fn(x, u, t)`` -> l [B] on x [B, dX], u [B, dU]
    (float64) and t [B] (int64), differentiated exactly with ``torch.func``: rows must be independent
    and fn traceable by ``vmap``/``jacrev`` (no in-place updates of the inputs, no ``.item()`` or
    NumPy round trips, no data-dependent Python control flow)."""

    def __init__(self, fn: Callable, dX: int, dU: int):
        if not callable(fn):
            raise ValueError(f"fn: expected a callable fn(x, u) or fn(x, u, t), got {type(fn).__name__}")
        self.dX, self.dU = check_integer("dX", dX, 1), check_integer("dU", dU, 1)
        self.fn = fn
        self.takes_time = _takes_time(fn)

    def __repr__(self) -> str:
        return f"FunctionCost({getattr(self.fn, '__name__', type(self.fn).__name__)}, dX={self.dX}, dU={self.dU})"

    def _inputs(self, X, U):
        import torch

        X, U = _check_xu(X, U, dX=self.dX, dU=self.dU)
        lead = X.shape[:-1]
        T = X.shape[-2]
        x = torch.from_numpy(np.ascontiguousarray(X.reshape(-1, self.dX)))
        u = torch.from_numpy(np.ascontiguousarray(U.reshape(-1, self.dU)))
        t = torch.from_numpy(np.tile(np.arange(T, dtype=np.int64), x.shape[0] // T))
        return lead, x, u, t

    def _call(self, x, u, t):
        return self.fn(x, u, t) if self.takes_time else self.fn(x, u)

    def _value(self, x, u, t) -> np.ndarray:
        import torch

        with torch.no_grad():
            out = self._call(x, u, t)
        if not isinstance(out, torch.Tensor):
            raise ValueError(f"fn: must return a torch tensor [B], got {type(out).__name__}")
        if tuple(out.shape) != (x.shape[0],):
            raise ValueError(f"fn: must return shape [B] = [{x.shape[0]}] for x [B, dX], got {list(out.shape)}")
        val = out.detach().to(torch.float64).numpy()
        if not np.all(np.isfinite(val)):
            raise ValueError("fn: returned NaN or inf")
        return val

    def evaluate(self, X, U) -> np.ndarray:
        lead, x, u, t = self._inputs(X, U)
        if x.shape[0] == 0:
            return np.zeros(lead)
        return self._value(x, u, t).reshape(lead)

    def derivatives(self, X, U) -> CostDerivatives:
        import torch
        from torch.func import jacrev, vmap

        lead, x, u, t = self._inputs(X, U)
        dX, dU = self.dX, self.dU
        if x.shape[0] == 0:
            return CostDerivatives(**_zeros_derivs(lead, dX, dU))
        l = self._value(x, u, t)

        def single(z, ti):
            out = self._call(z[:dX].unsqueeze(0), z[dX:].unsqueeze(0), ti.unsqueeze(0))
            return out.reshape(()).to(torch.float64)

        def grad_with_aux(z, ti):
            g = jacrev(single)(z, ti)
            return g, g

        z = torch.cat([x, u], dim=1)
        # Reverse over reverse: dX+dU is small, and it needs no forward-mode formulas (some ops lack
        # them; torch's forward-mode set-up also emits a deprecation warning on first use).
        H, g = vmap(jacrev(grad_with_aux, has_aux=True))(z, t)
        H = H.detach().numpy()
        g = g.detach().numpy()
        H = 0.5 * (H + np.swapaxes(H, -1, -2))
        if not (np.all(np.isfinite(g)) and np.all(np.isfinite(H))):
            raise ValueError("fn: its derivatives contain NaN or inf")
        g = g.reshape(lead + (dX + dU,))
        H = H.reshape(lead + (dX + dU, dX + dU))
        parts = (g[..., :dX], g[..., dX:], H[..., :dX, :dX], H[..., dX:, dX:], H[..., dX:, :dX])  # lx lu lxx luu lux
        return CostDerivatives(l.reshape(lead), *(np.ascontiguousarray(p) for p in parts))
