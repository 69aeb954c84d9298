"""Input validation shared by the math layers.

Every check raises ``ValueError`` naming the argument, the expected shape or property and what
it got. Nothing here clips or repairs input.
"""

from __future__ import annotations

import numbers
import typing
from typing import Sequence

import numpy as np


def as_array(name: str, value, ndim: int | None = None, shape: Sequence[int | None] | None = None) -> np.ndarray:
    """Convert to a float64 array, refusing a wrong number of dimensions, NaN/inf and, given
    ``shape``, a shape :func:`check_shape` refuses (in that order)."""
    arr = np.asarray(value, dtype=np.float64)
    ndim = len(shape) if shape is not None else ndim
    if ndim is not None and arr.ndim != ndim:
        raise ValueError(f"{name}: expected a {ndim}-d array, got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        bad = np.argwhere(~np.isfinite(arr))[0]
        raise ValueError(f"{name}: contains NaN or inf (first at index {tuple(int(i) for i in bad)})")
    if shape is not None:
        check_shape(name, arr, shape)
    return arr


def check_shape(name: str, arr: np.ndarray, shape: Sequence[int | None]) -> None:
    """Check ``arr.shape`` against ``shape``; ``None`` entries match any size."""
    ok = arr.ndim == len(shape) and all(s is None or s == a for s, a in zip(shape, arr.shape))
    if not ok:
        want = "[" + ", ".join("*" if s is None else str(s) for s in shape) + "]"
        raise ValueError(f"{name}: expected shape {want}, got {list(arr.shape)}")


def check_symmetric(name: str, arr: np.ndarray, rtol: float = 1e-6, atol: float = 1e-9) -> None:
    """Refuse matrices (or stacks of them) that are not symmetric."""
    diff = np.abs(arr - np.swapaxes(arr, -1, -2))
    scale = np.abs(arr).max(initial=0.0)
    if np.any(diff > atol + rtol * scale):
        idx = np.unravel_index(int(np.argmax(diff)), diff.shape)
        raise ValueError(
            f"{name}: not symmetric (largest asymmetry {diff[idx]:.3g} at index {tuple(int(i) for i in idx)})"
        )


def check_pd(name: str, arr: np.ndarray, semi: bool = False) -> None:
    """Refuse matrices (or stacks) that are not positive (semi-)definite."""
    check_symmetric(name, arr)
    mats = arr.reshape((-1,) + arr.shape[-2:])
    sym = 0.5 * (mats + np.swapaxes(mats, -1, -2))
    if _passes_by_cholesky(sym, semi):
        return
    eig = np.linalg.eigvalsh(sym)
    lo = eig[:, 0]
    scale = np.maximum(np.abs(eig).max(axis=1), 1e-300)
    # Semi-definite: round-off below zero is accepted, relative to the matrix's scale and, for a
    # matrix that is itself round-off (a conditional covariance of deterministic dynamics fitted
    # to two rollouts: eigenvalues of 1e-17 either sign), absolutely.
    bad = lo < -(1e-10 * scale + 1e-14) if semi else lo <= 1e-14 * scale
    if np.any(bad):
        i = int(np.argmax(bad))
        where = f" (matrix {np.unravel_index(i, arr.shape[:-2])})" if arr.ndim > 2 else ""
        kind = "positive semi-definite" if semi else "positive definite"
        raise ValueError(f"{name}: not {kind}{where}; smallest eigenvalue {lo[i]:.3g}")


def _passes_by_cholesky(mats: np.ndarray, semi: bool) -> bool:
    """A sufficient test for :func:`check_pd`'s eigenvalue test, five to ten times cheaper: a
    Cholesky factorisation of every matrix M, shifted. Semi-definite: the eigenvalue test
    accepts a smallest eigenvalue down to −(1e-10 · scale + 1e-14), scale the largest absolute
    eigenvalue; M + δI with δ = 0.5 (1e-10 · max|diag| + 1e-14) factorising puts it above −δ
    (less the factorisation's round-off, some 1e-15 · scale), and max|diag| <= scale. Definite:
    the test wants it above 1e-14 · scale; M − 2e-14 · |trace| · I factorising puts it above
    twice that (less the same round-off), as |trace| >= scale for a definite M. The halving and
    the doubling leave room for that round-off. False sends the stack to the eigenvalue test,
    which decides and names the matrix."""
    if mats.shape[-1] == 0 or not np.all(np.isfinite(mats)):
        return False
    diag = np.diagonal(mats, axis1=-2, axis2=-1)
    shift = 0.5 * (1e-10 * np.abs(diag).max(axis=-1) + 1e-14) if semi else -2e-14 * np.abs(diag.sum(axis=-1))
    try:
        np.linalg.cholesky(mats + shift[:, None, None] * np.eye(mats.shape[-1]))
    except np.linalg.LinAlgError:
        return False
    return True


def check_integer(name: str, value, lo: int) -> int:
    """``value`` as an int if it is an integer (a bool is not) of at least ``lo``, else a ValueError naming ``name``."""
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < lo:
        raise ValueError(f"{name}: expected an integer >= {lo}, got {value!r}")
    return int(value)


def check_float(name: str, value, lo: float, *, strict: bool) -> float:
    """Return ``value`` as a finite float > lo (strict) or >= lo, else raise ``ValueError``."""
    ok = isinstance(value, numbers.Real) and not isinstance(value, bool)
    if ok:
        value = float(value)
        ok = np.isfinite(value) and (value > lo if strict else value >= lo)
    if not ok:
        rel = ">" if strict else ">="
        raise ValueError(f"{name}: expected a finite number {rel} {lo}, got {value!r}")
    return value


# Checks of config dataclass fields: each names the field.

def check_positive(obj, names) -> None:
    """Refuse fields that are not finite positive numbers (booleans included)."""
    for name in names:
        v = getattr(obj, name)
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not np.isfinite(v) or v <= 0:
            raise ValueError(f"{name}: expected a positive number, got {v!r}")


def check_nonnegative(obj, names) -> None:
    """Refuse fields that are not finite non-negative numbers (booleans included)."""
    for name in names:
        v = getattr(obj, name)
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not np.isfinite(v) or v < 0:
            raise ValueError(f"{name}: expected a non-negative number, got {v!r}")


def check_fraction(obj, name: str) -> None:
    """Refuse a field that is not a number in (0, 1]."""
    v = getattr(obj, name)
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not 0 < v <= 1:
        raise ValueError(f"{name}: expected a number in (0, 1], got {v!r}")


def check_bools(obj, names) -> None:
    """Refuse fields that are not true or false."""
    for name in names:
        if not isinstance(getattr(obj, name), bool):
            raise ValueError(f"{name}: expected true or false, got {getattr(obj, name)!r}")


def check_ints(obj, names_lo) -> None:
    """Refuse fields that are not integers at least their bound: ``names_lo`` = ((name, lo), ...)."""
    for name, lo in names_lo:
        check_integer(name, getattr(obj, name), lo)


def check_literal(obj, name: str, prefix: str = "") -> None:
    """Refuse a field whose value is not one its ``Literal[...]`` annotation allows (the message
    names it as ``prefix + name``, e.g. the section it is in)."""
    allowed = typing.get_args(typing.get_type_hints(type(obj))[name])
    value = getattr(obj, name)
    if value not in allowed:
        raise ValueError(f"{prefix}{name}: expected one of {', '.join(map(repr, allowed))}, got {value!r}")
