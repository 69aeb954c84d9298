"""Per-step cost weights ("ramps", non-negative vectors [T] that multiply a cost at each step)
and the input checks shared by the cost classes."""

from __future__ import annotations

import numpy as np

from gpskit._checks import as_array, check_integer

RAMP_KINDS = ("constant", "linear", "quadratic", "final_only")


def time_ramp(kind: str, T: int, final_weight: float = 1.0) -> np.ndarray:
    """Per-step weights ``[T]``: ``"constant"`` 1, ``"linear"`` (t+1)/T, ``"quadratic"`` ((t+1)/T)²,
    ``"final_only"`` 0 but 1 at the last step; the last step multiplied by ``final_weight``."""
    if not isinstance(kind, str) or kind not in RAMP_KINDS:
        raise ValueError(f"kind: unknown ramp kind {kind!r}; allowed: {', '.join(RAMP_KINDS)}")
    T = check_integer("T", T, 1)
    final_weight = _check_scalar("final_weight", final_weight, allow_zero=True)
    frac = np.arange(1, T + 1, dtype=np.float64) / T
    if kind == "constant":
        ramp = np.ones(T)
    elif kind == "linear":
        ramp = frac
    elif kind == "quadratic":
        ramp = frac**2
    else:
        ramp = np.zeros(T)
        ramp[-1] = 1.0
    ramp[-1] *= final_weight
    return ramp


# Shared validation (private to gpskit.costs)


def _check_scalar(name: str, value, allow_zero: bool = True) -> float:
    """A finite non-negative (or, with ``allow_zero=False``, positive) real number."""
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name}: expected a real number, got {value!r}") from None
    if not np.isfinite(v) or v < 0 or (v == 0 and not allow_zero):
        want = ">= 0" if allow_zero else "> 0"
        raise ValueError(f"{name}: expected a finite number {want}, got {value!r}")
    return v


def _check_nonneg(name: str, arr: np.ndarray) -> None:
    if np.any(arr < 0):
        i = tuple(int(j) for j in np.argwhere(arr < 0)[0])
        where = f" at index {i}" if arr.ndim else ""
        raise ValueError(f"{name}: must be >= 0, got {arr[i] if arr.ndim else float(arr):.6g}{where}")


def _per_item(name: str, value, n: int, item: str = "point", positive: bool = False) -> np.ndarray:
    """A scalar or one value per ``item`` (``n`` of them), finite and >= 0 (> 0 with ``positive``)."""
    arr = as_array(name, value)
    if arr.ndim == 0:
        arr = np.full(n, float(arr))
    if arr.shape != (n,):
        raise ValueError(f"{name}: expected a scalar or one value per {item} ({n}), got shape {list(arr.shape)}")
    _check_nonneg(name, arr)
    if positive and np.any(arr == 0):
        raise ValueError(f"{name}: must be > 0, got {arr.tolist()}")
    return arr


def _check_ramp(ramp) -> np.ndarray | None:
    """Validate a constructor's ``ramp`` argument: None or a non-negative finite vector [T]."""
    if ramp is None:
        return None
    r = as_array("ramp", ramp, 1)
    if r.size == 0:
        raise ValueError("ramp: expected a non-empty vector [T], got shape (0,)")
    _check_nonneg("ramp", r)
    return r


def _ramped(value, ramp: np.ndarray | None, T: int):
    """``value`` (costs [..., T], or CostDerivatives) weighted by the ramp, after checking the
    ramp against the trajectories' length ``T``; ``value`` itself without a ramp."""
    if ramp is None:
        return value
    if ramp.shape[0] != T:
        raise ValueError(f"ramp: has length {ramp.shape[0]} but the trajectories have T={T} steps")
    # ``value`` is the cost's own, just built: weighted in place, without a second set of arrays.
    if hasattr(value, "scale"):
        return value._scale_in_place(ramp)
    value *= ramp
    return value


def _check_xu(X, U, dX: int | None = None, dU: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Check X [..., T, dX] and U [..., T, dU] (same leading axes); returns float64 arrays."""
    X = as_array("X", X)
    U = as_array("U", U)
    if X.ndim < 2:
        raise ValueError(f"X: expected shape [..., T, dX], got {list(X.shape)}")
    if U.ndim < 2:
        raise ValueError(f"U: expected shape [..., T, dU], got {list(U.shape)}")
    if dX is not None and X.shape[-1] != dX:
        raise ValueError(f"X: expected last axis dX={dX}, got shape {list(X.shape)}")
    if dU is not None and U.shape[-1] != dU:
        raise ValueError(f"U: expected last axis dU={dU}, got shape {list(U.shape)}")
    if X.shape[:-1] != U.shape[:-1]:
        raise ValueError(f"X, U: leading axes [..., T] differ: X has shape {list(X.shape)}, U has shape "
                         f"{list(U.shape)}")
    return X, U


def _zeros_derivs(lead: tuple[int, ...], dX: int, dU: int) -> dict[str, np.ndarray]:
    """Zero arrays for every field of CostDerivatives with leading axes ``lead`` (= [..., T])."""
    shapes = {"l": (), "lx": (dX,), "lu": (dU,), "lxx": (dX, dX), "luu": (dU, dU), "lux": (dU, dX)}
    return {name: np.zeros(lead + shape) for name, shape in shapes.items()}
