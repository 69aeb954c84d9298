"""Priors for :func:`gpskit.dynamics.fit_dynamics`: the protocol and a Gaussian-mixture prior.

The GMM prior (Levine & Abbeel 2014; Levine et al. 2016) fits a mixture to the
``[x_t, u_t, x_{t+1}]`` points of the most recent trajectories. For the points of one step it
returns the moment-matched Gaussian of the mixture, the components weighted by the mean
responsibility of those points, as a normal-inverse-Wishart prior.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal, Mapping, Protocol, runtime_checkable

import numpy as np

from gpskit._checks import (as_array, check_float, check_integer, check_ints, check_literal, check_nonnegative,
                            check_positive)
from gpskit.dynamics.fit import check_samples, transition_points
from gpskit.dynamics.gmm import GaussianMixture

_STATE_VERSION = 1


@runtime_checkable
class DynamicsPrior(Protocol):
    """What :func:`~gpskit.dynamics.fit_dynamics` needs from a prior.

    ``niw(XUX)`` gets the points of every step, XUX [T-1, N, D] with D = dX + dU + dX and rows
    ``[x_t, u_t, x_{t+1}]``, and returns the normal-inverse-Wishart parameters per step:
    mu0 [T-1, D], Phi [T-1, D, D] (symmetric PSD), m [T-1] and n0 [T-1] (both >= 0; scalars are
    broadcast), which ``fit_dynamics`` blends with the samples' moments (its docstring has the
    formulas): ``Phi = n0 * sigma0`` makes the fitted covariance a blend of the prior covariance
    sigma0 (weight n0) and the empirical one (weight N).
    """

    def niw(self, XUX: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]: ...


class MixturePrior:
    """What :class:`GMMPrior` and :class:`gpskit.policies.PolicyPrior` share: the settings
    (``_configure`` validates and sets them, ``_config`` returns them), the buffer of recent
    trajectories' points and the mixture fitted to it (``_add_and_refit``), the NIW parameters
    per step (``_niw``), and the part of a state dict they share (``_mixture_state``,
    ``_read_state``: settings, buffer, fitted mixture)."""

    def _configure(self, *, max_clusters, min_points_per_cluster, max_trajectories, strength,
                   em_iterations, em_tol, reg_covar, seed) -> None:
        self.max_clusters = check_integer("max_clusters", max_clusters, 1)
        self.min_points_per_cluster = check_integer("min_points_per_cluster", min_points_per_cluster, 1)
        self.max_trajectories = check_integer("max_trajectories", max_trajectories, 1)
        self.strength = check_float("strength", strength, 0.0, strict=True)
        self.em_iterations = check_integer("em_iterations", em_iterations, 1)
        self.em_tol = check_float("em_tol", em_tol, 0.0, strict=False)
        self.reg_covar = check_float("reg_covar", reg_covar, 0.0, strict=True)
        self.seed = check_integer("seed", seed, 0)

    def _config(self) -> dict:
        names = ("max_clusters", "min_points_per_cluster", "max_trajectories", "strength", "em_iterations", "em_tol",
                 "reg_covar", "seed")
        return {name: getattr(self, name) for name in names}

    @property
    def n_trajectories(self) -> int:
        return self._buffer.shape[0]

    def _add_and_refit(self, pts: np.ndarray) -> None:
        """Add the points of trajectories, pts [N, steps, D], to the buffer of the newest
        ``max_trajectories`` and refit the mixture: K = clip(points // min_points_per_cluster, 1,
        max_clusters), warm-started from the previous fit when K is unchanged."""
        buf = pts if not self.n_trajectories else np.concatenate([self._buffer, pts])
        self._buffer = np.ascontiguousarray(buf[-self.max_trajectories:])
        n = self._buffer.shape[0] * self._buffer.shape[1]
        K = int(np.clip(n // self.min_points_per_cluster, 1, self.max_clusters))
        if self._gmm is None:
            self._gmm = GaussianMixture(reg_covar=self.reg_covar, seed=self.seed)
        self._gmm.fit(self._buffer.reshape(n, -1), n_components=K, max_iter=self.em_iterations,
                      tol=self.em_tol, warm_start=True)

    def _niw(self, Z: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """NIW parameters per step for points Z [steps, N, D]: the mixture's moments with the
        components weighted by the mean responsibility of the step's points, ``m = n0 =
        strength`` and ``Phi = n0 sigma0``."""
        S, N, D = Z.shape
        resp = self._gmm.responsibilities(Z.reshape(S * N, D)).reshape(S, N, -1).mean(axis=1)
        mu0, sigma0 = self._gmm.moments(resp)
        return mu0, sigma0 * self.strength, np.full(S, self.strength), np.full(S, self.strength)

    def _mixture_state(self, **extra) -> dict:
        d = {"version": _STATE_VERSION, **self._config(), "buffer": self._buffer.copy(), **extra,
             "fitted": self._gmm is not None}
        if self._gmm is not None:
            d.update({f"gmm_{k}": v for k, v in self._gmm.state_dict().items()})
        return d

    def _read_state(self, d: Mapping, what: str):
        """Check the version of state dict ``d`` and take its settings; returns a reader of its
        scalars (a missing key: an error naming ``what``) and its mixture (None if unfitted)."""
        def scalar(key):
            if key not in d:
                raise ValueError(f"{what}: missing key {key!r}")
            return np.asarray(d[key]).item()

        if scalar("version") != _STATE_VERSION:
            raise ValueError(f"{what}: version {scalar('version')} is not {_STATE_VERSION}")
        self._configure(**{k: scalar(k) for k in self._config()})
        gmm = None
        if bool(scalar("fitted")):
            gmm = GaussianMixture.from_state_dict({k[4:]: d[k] for k in d.keys() if k.startswith("gmm_")})
        return scalar, gmm


class GMMPrior(MixturePrior):
    """Gaussian-mixture dynamics prior, refitted on each batch with ``update(X, U)``.

    The mixture has K = clip(n_points // ``min_points_per_cluster``, 1, ``max_clusters``)
    components (both >= 1) on a buffer of the newest ``max_trajectories`` trajectories, refitted
    by at most ``em_iterations`` EM iterations (or until the mean log-likelihood per point changes
    by less than ``em_tol``), ``reg_covar`` (> 0) added to each component covariance's diagonal,
    ``seed`` seeding the k-means++ initialisation used whenever K changes. ``strength`` (> 0) is
    the prior's pseudo-count: ``m = n0 = strength`` per step and ``Phi = n0 * sigma0``. With N
    samples the fitted covariance is ``(strength sigma0 + N empcov + ...) / (N + strength)``, so
    the prior fills the directions the few samples do not span while the data dominates where
    they do; it does not grow with N.
    """

    def __init__(self, max_clusters: int = 8, min_points_per_cluster: int = 40,
                 max_trajectories: int = 20, strength: float = 1.0, em_iterations: int = 100,
                 em_tol: float = 1e-3, reg_covar: float = 1e-6, seed: int = 0):
        self._configure(max_clusters=max_clusters, min_points_per_cluster=min_points_per_cluster,
                        max_trajectories=max_trajectories, strength=strength,
                        em_iterations=em_iterations, em_tol=em_tol, reg_covar=reg_covar, seed=seed)
        self._buffer = np.zeros((0, 0, 0))     # [n_traj, T-1, D]
        self._dims = (0, 0)                    # (dX, dU)
        self._gmm: GaussianMixture | None = None

    @property
    def gmm(self) -> GaussianMixture | None:
        """The fitted mixture (``None`` before the first update)."""
        return self._gmm

    def update(self, X, U) -> "GMMPrior":
        """Add trajectories X [N, T, dX], U [N, T, dU] (T, dX and dU those of earlier updates) to
        the buffer and refit the mixture (:meth:`_add_and_refit`: K and the warm start)."""
        X, U = check_samples(X, U)
        pts = transition_points(X, U).transpose(1, 0, 2)           # [N, T-1, D]
        dims = (X.shape[2], U.shape[2])
        if self.n_trajectories and (dims != self._dims or pts.shape[1] != self._buffer.shape[1]):
            raise ValueError(f"X, U: expected T={self._buffer.shape[1] + 1}, dX={self._dims[0]}, dU={self._dims[1]} "
                             f"as in earlier updates, got T={X.shape[1]}, dX={dims[0]}, dU={dims[1]}")
        self._add_and_refit(pts)
        self._dims = dims
        return self

    def niw(self, XUX) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Normal-inverse-Wishart prior per step for points XUX [T-1, N, D] (see DynamicsPrior
        and ``_niw``)."""
        if self._gmm is None:
            raise RuntimeError("GMMPrior.niw: the prior has no data yet; call update(X, U) first")
        Z = as_array("XUX", XUX, 3)
        Tm1, N, D = Z.shape
        if D != self._gmm.dim or N < 1:
            raise ValueError(f"XUX: expected shape [T-1, N>=1, {self._gmm.dim}] "
                             f"(dX={self._dims[0]}, dU={self._dims[1]}), got {list(Z.shape)}")
        return self._niw(Z)

    def state_dict(self) -> dict:
        """Configuration, buffer and mixture as plain arrays and scalars (``np.savez``-able)."""
        return self._mixture_state(dX=self._dims[0], dU=self._dims[1])

    def load_state_dict(self, d: Mapping) -> "GMMPrior":
        """Restore configuration, buffer and mixture from :meth:`state_dict` output (a dict, or an
        ``np.load``-ed .npz); the configuration given to the constructor is replaced."""
        scalar, gmm = self._read_state(d, "state_dict")
        buffer = as_array("buffer", d["buffer"], 3)
        dims = (int(scalar("dX")), int(scalar("dU")))
        if buffer.shape[0] and buffer.shape[2] != 2 * dims[0] + dims[1]:
            raise ValueError(f"state_dict: buffer shape {list(buffer.shape)} does not fit dX, dU = {dims}")
        self._buffer, self._dims, self._gmm = buffer.copy(), dims, gmm
        return self


@dataclass(frozen=True)
class DynamicsConfig:
    """Settings of the dynamics fit and its GMM prior (LQR-FLM, GPS, MDGPS)."""

    regularization: float = 1e-6
    """Ridge added to the [x, u] block when fitting dynamics (MDGPS: and the policy linearisation)."""
    prior: Literal["gmm", "none"] = "gmm"
    """Dynamics prior per condition: a Gaussian mixture over recent transitions, or none."""
    prior_max_clusters: int = 8
    """Most mixture components of the dynamics prior."""
    prior_min_points: int = 40
    """Fewest transitions per mixture component."""
    prior_max_trajectories: int = 20
    """Trajectories kept in the dynamics prior's buffer (newest first)."""
    prior_strength: float = 1.0
    """Strength of the normal-inverse-Wishart dynamics prior."""

    def __post_init__(self):
        check_nonnegative(self, ("regularization",))
        check_literal(self, "prior")
        check_ints(self, (("prior_max_clusters", 1), ("prior_min_points", 1), ("prior_max_trajectories", 1)))
        check_positive(self, ("prior_strength",))

    def make_prior(self, seed: int) -> GMMPrior | None:
        if self.prior == "none":
            return None
        return GMMPrior(max_clusters=self.prior_max_clusters, min_points_per_cluster=self.prior_min_points,
                        max_trajectories=self.prior_max_trajectories, strength=self.prior_strength, seed=seed)
