"""The core dataclasses, linear-Gaussian controllers and dynamics and quadratic costs (float64; ``T``
steps, ``dX`` state and ``dU`` action sizes): construction checks shapes, finiteness, symmetry
and definiteness, with a ``ValueError`` naming the field."""

from __future__ import annotations

from dataclasses import dataclass, field, fields
from functools import cached_property

import numpy as np

from gpskit._checks import as_array, check_pd, check_symmetric


class _Arrays:
    """What the three dataclasses share: building without validation, and their arrays by name."""

    @classmethod
    def _unchecked(cls, *values):
        """Build from the fields' values in order, unchecked (for arrays the math layer made)."""
        obj = object.__new__(cls)
        obj._store(*values)
        return obj

    def _store(self, *values) -> None:
        """Set the fields, in order, to ``values`` (which a frozen dataclass refuses to assign)."""
        for f, v in zip(fields(self), values):
            object.__setattr__(self, f.name, v)

    def to_arrays(self) -> dict[str, np.ndarray]:
        return {f.name: getattr(self, f.name) for f in fields(self)}


@dataclass(frozen=True, eq=False)
class LinearGaussianController(_Arrays):
    """Time-varying linear-Gaussian controller ``u_t ~ N(K_t x_t + k_t, covar_t)``: K [T, dU, dX],
    k [T, dU], covar [T, dU, dU] positive definite."""

    K: np.ndarray
    k: np.ndarray
    covar: np.ndarray

    def __post_init__(self):
        K = as_array("K", self.K, 3)
        T, dU, dX = K.shape
        k = as_array("k", self.k, shape=(T, dU))
        covar = as_array("covar", self.covar, shape=(T, dU, dU))
        check_pd("covar", covar)
        self._store(K, k, 0.5 * (covar + np.swapaxes(covar, 1, 2)))

    @property
    def T(self) -> int:
        return self.K.shape[0]

    @property
    def dU(self) -> int:
        return self.K.shape[1]

    @property
    def dX(self) -> int:
        return self.K.shape[2]

    @cached_property
    def chol(self) -> np.ndarray:
        """Lower Cholesky factors of ``covar``, [T, dU, dU]."""
        return np.linalg.cholesky(self.covar)

    @cached_property
    def inv_covar(self) -> np.ndarray:
        """Precision matrices, [T, dU, dU]."""
        inv = np.linalg.inv(self.covar)
        return 0.5 * (inv + np.swapaxes(inv, 1, 2))

    @cached_property
    def logdet_covar(self) -> np.ndarray:
        """log det covar_t, [T]."""
        return 2.0 * np.log(np.diagonal(self.chol, axis1=1, axis2=2)).sum(axis=1)

    def act(self, t: int, x: np.ndarray, noise: np.ndarray | None = None) -> np.ndarray:
        """Action at step ``t`` for state ``x``; ``noise`` is a standard-normal draw of size dU."""
        u = self.K[t] @ x + self.k[t]
        if noise is not None:
            u = u + self.chol[t] @ noise
        return u

    def log_prob(self, X: np.ndarray, U: np.ndarray) -> np.ndarray:
        """log N(u_t | K_t x_t + k_t, covar_t) for X [..., T, dX], U [..., T, dU]; returns [..., T]."""
        diff = U - (np.einsum("tux,...tx->...tu", self.K, X) + self.k)
        maha = np.einsum("...tu,tuv,...tv->...t", diff, self.inv_covar, diff)
        return -0.5 * (maha + self.logdet_covar + self.dU * np.log(2 * np.pi))

    def _joint_gains(self) -> bool:
        """Whether K and k are views of one [T, dU, dX+1] array, as the backward pass makes them."""
        base = self.K.base
        return (base is not None and self.k.base is base and getattr(base, "shape", None) == self.K.shape[:2] +
                (self.K.shape[2] + 1,) and self.K.strides == base.strides and self.k.strides == base.strides[:2])

    def to_arrays(self) -> dict[str, np.ndarray]:
        """K, k, covar and ``joint_gains``, the memory layout of K and k (for an exact resume)."""
        return {**super().to_arrays(), "joint_gains": np.array(self._joint_gains())}

    @classmethod
    def from_arrays(cls, a) -> "LinearGaussianController":
        """Inverse of :meth:`to_arrays`, laid out as the controller was (K and k views of one
        [T, dU, dX+1] array, also where ``joint_gains`` is missing, or contiguous): numpy rounds
        products of strided and contiguous arrays differently, and a resume must be exact."""
        c = cls(a["K"], a["k"], a["covar"])
        if not bool(np.asarray(a.get("joint_gains", True))):
            return c
        gains = np.empty(c.K.shape[:2] + (c.K.shape[2] + 1,))
        gains[..., :-1] = c.K
        gains[..., -1] = c.k
        return cls._unchecked(gains[..., :-1], gains[..., -1], c.covar)


@dataclass(frozen=True, eq=False)
class LinearGaussianDynamics(_Arrays):
    """Time-varying linear-Gaussian dynamics ``x_{t+1} ~ N(Fm_t [x_t; u_t] + fv_t, covar_t)``: Fm
    [T-1, dX, dX+dU], fv [T-1, dX], covar [T-1, dX, dX] PSD, x0_mean [dX], x0_covar [dX, dX] PSD."""

    Fm: np.ndarray
    fv: np.ndarray
    covar: np.ndarray
    x0_mean: np.ndarray
    x0_covar: np.ndarray

    def __post_init__(self):
        Fm = as_array("Fm", self.Fm, 3)
        Tm1, dX, dXU = Fm.shape
        if dXU <= dX:
            raise ValueError(f"Fm: expected shape [T-1, dX, dX+dU] with dU >= 1, got {list(Fm.shape)}")
        fv = as_array("fv", self.fv, shape=(Tm1, dX))
        covar = as_array("covar", self.covar, shape=(Tm1, dX, dX))
        check_pd("covar", covar, semi=True)
        x0_mean = as_array("x0_mean", self.x0_mean, shape=(dX,))
        x0_covar = as_array("x0_covar", self.x0_covar, shape=(dX, dX))
        check_pd("x0_covar", x0_covar, semi=True)
        self._store(Fm, fv, 0.5 * (covar + np.swapaxes(covar, 1, 2)), x0_mean, 0.5 * (x0_covar + x0_covar.T))

    @property
    def T(self) -> int:
        return self.Fm.shape[0] + 1

    @property
    def dX(self) -> int:
        return self.Fm.shape[1]

    @property
    def dU(self) -> int:
        return self.Fm.shape[2] - self.Fm.shape[1]


@dataclass(frozen=True, eq=False)
class QuadraticCost(_Arrays):
    """Quadratic cost ``l_t(z) = ½ zᵀ Cm_t z + zᵀ cv_t + cc_t`` in ``z = [x; u]`` (absolute): Cm
    [T, dX+dU, dX+dU] symmetric, cv [T, dX+dU], cc [T]."""

    Cm: np.ndarray
    cv: np.ndarray
    cc: np.ndarray = field(default=None)  # type: ignore[assignment]

    def __post_init__(self):
        Cm = as_array("Cm", self.Cm, 3)
        T, dZ, dZ2 = Cm.shape
        if dZ != dZ2:
            raise ValueError(f"Cm: expected shape [T, dX+dU, dX+dU], got {list(Cm.shape)}")
        check_symmetric("Cm", Cm)
        cv = as_array("cv", self.cv, shape=(T, dZ))
        cc = np.zeros(T) if self.cc is None else as_array("cc", self.cc, shape=(T,))
        self._store(0.5 * (Cm + np.swapaxes(Cm, 1, 2)), cv, cc)

    @property
    def T(self) -> int:
        return self.Cm.shape[0]

    def evaluate(self, Z: np.ndarray) -> np.ndarray:
        """Cost of z-trajectories Z [..., T, dZ]; returns [..., T]."""
        return 0.5 * np.einsum("...ti,tij,...tj->...t", Z, self.Cm, Z) + np.einsum("...ti,ti->...t", Z, self.cv) + self.cc

    def expected(self, mu: np.ndarray, sigma: np.ndarray) -> np.ndarray:
        """Expected cost per step under z_t ~ N(mu_t, sigma_t); returns [T]."""
        return (0.5 * np.einsum("tij,tji->t", self.Cm, sigma)
                + 0.5 * np.einsum("ti,tij,tj->t", mu, self.Cm, mu)
                + np.einsum("ti,ti->t", mu, self.cv) + self.cc)
