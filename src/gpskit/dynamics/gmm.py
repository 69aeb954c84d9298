"""Weighted EM for a full-covariance Gaussian mixture, vectorised over points and components.

Per EM iteration the E-step multiplies the shifted, augmented points ``[x - shift, 1]``
[n, D+1] by the K whitening maps ``[[L_k^{-T}], [-(mu_k - shift) L_k^{-T}]]`` [D+1, D] and takes
a row-wise sum of squares and a log-sum-exp over K (with several components only for the pairs
whose responsibility can matter: ``_log_joint_bounded``); the M-step accumulates
``G_k = Σ_i w_i r_ik [x_i; 1][x_i; 1]ᵀ`` (mass, first and second moments at once); then one
batched Cholesky of the K covariances and K triangular inversions prepare the next E-step.

Numerics: second moments are accumulated uncentred around the weighted mean of the points and
centred per component (``G_k / n_k - mu_k mu_kᵀ``); the rounding this leaves, about 1e-16 times
the squared distance of the points from that mean, is far below ``reg_covar`` (1e-6 by default,
added to every covariance's diagonal as in scikit-learn) for data of moderate scale.
"""

from __future__ import annotations

import numpy as np
from scipy.linalg import lapack

from gpskit._checks import as_array, check_float, check_integer, check_pd

_LOG_2PI = float(np.log(2.0 * np.pi))
_TINY = 10.0 * np.finfo(np.float64).eps
_SKIP = 1e-15  # M-step: responsibilities at or below this are treated as 0
# E-step: a log joint this far below the point's best has responsibility exp(-800) = 0 exactly
# (float64 underflows to 0 below exp(-745.2)); the margin, widened by 1e-12 of the best's size,
# covers the rounding of the bound.
_UNDERFLOW = 800.0
# EM's own E-steps cut closer: a pair this far below its point's best has a responsibility below
# exp(-60) ~ 9e-27 of the best's, which the sparse M-step skips (below _SKIP) and which in the
# point's normaliser (at least 1, the best's term) is about 1e-10 of its last bit, so it is left
# out uncomputed. The dense M-step weighs every responsibility (a dying component's moments are
# made of such tiny ones), so an iteration that takes it has its E-step redone with
# _UNDERFLOW; so do log_likelihood and responsibilities (what the dynamics prior's moments use).
_EM_CUT = 60.0
_ROW_TILE = 8  # rows per tile of the BLAS kernels' blocking that the bounded E-step keeps whole


def _dense_m_step(resp: np.ndarray, active: np.ndarray | None = None) -> bool:
    """Whether the M-step accumulates every pair (more than half of the responsibilities [n, K]
    above _SKIP) rather than each component's points above it."""
    active = resp > _SKIP if active is None else active
    return np.count_nonzero(active) > 0.5 * resp.size


def _augment(X: np.ndarray, shift: np.ndarray) -> np.ndarray:
    """[X - shift, 1] as a contiguous [n, D+1] array."""
    Xa = np.empty((X.shape[0], X.shape[1] + 1))
    np.subtract(X, shift, out=Xa[:, :-1])
    Xa[:, -1] = 1.0
    return Xa


class GaussianMixture:
    """Full-covariance Gaussian mixture fitted by weighted EM.

    ``reg_covar`` (> 0) is added to the diagonal of every component covariance after each
    M-step. ``seed`` seeds the k-means++ initialisation; every cold start uses
    ``default_rng(seed)`` afresh, so a fit depends only on its inputs and the previous fit (for a
    warm start). ``kmeans_iterations``: weighted Lloyd iterations after the seeding (they stop
    early once the assignment no longer changes).

    After a fit (``None`` before): ``weights_`` [K], ``means_`` [K, D], ``covars_`` [K, D, D];
    ``n_iter_``, ``converged_`` and ``lower_bound_`` are the EM iterations of the last fit,
    whether it met ``tol``, and the weighted mean log-likelihood per point at the start of its
    last iteration (as in scikit-learn).
    """

    def __init__(self, reg_covar: float = 1e-6, seed: int = 0, kmeans_iterations: int = 20):
        self.reg_covar = check_float("reg_covar", reg_covar, 0.0, strict=True)
        self.seed = check_integer("seed", seed, 0)
        self.kmeans_iterations = check_integer("kmeans_iterations", kmeans_iterations, 0)
        self.weights_: np.ndarray | None = None
        self.means_: np.ndarray | None = None
        self.covars_: np.ndarray | None = None
        self.n_iter_ = 0
        self.converged_ = False
        self.lower_bound_ = -np.inf
        self._shift: np.ndarray | None = None

    @classmethod
    def from_params(cls, weights, means, covars, *, shift=None, reg_covar: float = 1e-6,
                    seed: int = 0) -> "GaussianMixture":
        """Build a fitted mixture from weights [K] (summing to 1), means [K, D], covars [K, D, D].

        ``shift`` ([D], default: the weighted mean of the means) is the origin the evaluation
        works around; it changes results only by rounding.
        """
        gmm = cls(reg_covar=reg_covar, seed=seed)
        weights = as_array("weights", weights, 1)
        K = weights.shape[0]
        means = as_array("means", means, shape=(K, None))
        D = means.shape[1]
        covars = as_array("covars", covars, shape=(K, D, D))
        check_pd("covars", covars)
        if K < 1 or np.any(weights < 0) or abs(weights.sum() - 1.0) > 1e-8:
            raise ValueError(f"weights: expected K >= 1 non-negative weights summing to 1, got {weights}")
        shift = weights @ means if shift is None else as_array("shift", shift, shape=(D,))
        gmm._set_params(weights, means, 0.5 * (covars + np.swapaxes(covars, 1, 2)), shift)
        return gmm

    def state_dict(self) -> dict:
        """Parameters and diagnostics as plain arrays and scalars (``np.savez``-able)."""
        self._require_fitted()
        return {"reg_covar": self.reg_covar, "seed": self.seed, "kmeans_iterations": self.kmeans_iterations,
                "weights": self.weights_.copy(), "means": self.means_.copy(), "covars": self.covars_.copy(),
                "shift": self._shift.copy(), "n_iter": self.n_iter_, "converged": self.converged_,
                "lower_bound": self.lower_bound_}

    @classmethod
    def from_state_dict(cls, d) -> "GaussianMixture":
        """Inverse of :meth:`state_dict`; evaluates bit-for-bit like the saved mixture."""
        gmm = cls(reg_covar=float(d["reg_covar"]), seed=int(d["seed"]), kmeans_iterations=int(d["kmeans_iterations"]))
        means = as_array("means", d["means"], 2)
        K, D = means.shape
        weights = as_array("weights", d["weights"], shape=(K,))
        covars = as_array("covars", d["covars"], shape=(K, D, D))
        shift = as_array("shift", d["shift"], shape=(D,))
        gmm._set_params(weights.copy(), means.copy(), covars.copy(), shift.copy())
        gmm.n_iter_ = int(d["n_iter"])
        gmm.converged_ = bool(d["converged"])
        gmm.lower_bound_ = float(d["lower_bound"])
        return gmm

    @property
    def fitted(self) -> bool:
        return self.means_ is not None

    @property
    def n_components(self) -> int:
        return 0 if self.means_ is None else self.means_.shape[0]

    @property
    def dim(self) -> int:
        return 0 if self.means_ is None else self.means_.shape[1]

    def fit(self, points, weights=None, n_components: int = 1, max_iter: int = 100,
            tol: float = 1e-3, warm_start: bool = True) -> "GaussianMixture":
        """Fit K = ``n_components`` components by weighted EM to ``points`` [n, D], of which at
        least K must have positive weight. ``weights`` [n] (default all 1) are non-negative: a
        weight of 2 is the same as the point appearing twice (also in the initialisation), a
        weight of 0 as it being absent. EM stops after ``max_iter`` iterations (E-step + M-step)
        or once the weighted mean log-likelihood per point changes by less than ``tol``.
        ``warm_start``: start from the current parameters when already fitted with the same K and
        D; otherwise (or when False) initialise by weighted k-means++ and Lloyd iterations.
        """
        X = as_array("points", points, 2)
        n, D = X.shape
        K = check_integer("n_components", n_components, 1)
        max_iter = check_integer("max_iter", max_iter, 1)
        tol = check_float("tol", tol, 0.0, strict=False)
        if weights is None:
            w = np.ones(n)
        else:
            w = as_array("weights", weights, shape=(n,))
            if np.any(w < 0):
                raise ValueError(f"weights: must be non-negative, got minimum {w.min():.3g}")
        n_pos = int(np.count_nonzero(w > 0))
        if D < 1 or n_pos < K:
            raise ValueError(f"points: need at least n_components={K} points with positive weight "
                             f"and D >= 1, got {n_pos} of shape {list(X.shape)}")
        w_sum = float(w.sum())
        shift = (w @ X) / w_sum
        Xa = _augment(X, shift)
        buf = np.empty((n, K * (D + 1)))

        if warm_start and self.fitted and self.n_components == K and self.dim == D:
            self._set_params(self.weights_, self.means_, self.covars_, shift)
        else:
            labels = self._kmeans(Xa[:, :D], w, K)
            resp = np.zeros((n, K))
            resp[np.arange(n), labels] = 1.0
            self._m_step(Xa, resp, w, shift, buf)

        prev = -np.inf
        self.converged_ = False
        for it in range(1, max_iter + 1):
            resp, log_p = self._e_step(Xa, buf, _EM_CUT)
            if _dense_m_step(resp):      # the cut leaves the count of responsibilities above _SKIP as it is
                resp, log_p = self._e_step(Xa, buf)
            ll = float(w @ log_p) / w_sum
            self._m_step(Xa, resp, w, shift, buf)
            self.n_iter_, self.lower_bound_ = it, ll
            if abs(ll - prev) < tol:
                self.converged_ = True
                break
            prev = ll
        return self

    def log_likelihood(self, points) -> np.ndarray:
        """log p(x) under the mixture for points [n, D]; returns [n]."""
        return self._e_step(self._augmented(points), None)[1]

    def responsibilities(self, points) -> np.ndarray:
        """Posterior component probabilities p(k | x) for points [n, D]; returns [n, K]."""
        return self._e_step(self._augmented(points), None)[0]

    def moments(self, weights_over_components) -> tuple[np.ndarray, np.ndarray]:
        """Moment-matched Gaussian of the components mixed with the given weights.

        ``weights_over_components`` is [K] or [M, K] (non-negative, each row normalised here);
        returns mu [D] / [M, D] and sigma [D, D] / [M, D, D] with
        ``mu = Σ_k w_k mu_k`` and ``sigma = Σ_k w_k (Sigma_k + (mu_k - mu)(mu_k - mu)ᵀ)``.
        """
        self._require_fitted()
        w = as_array("weights_over_components", weights_over_components)
        if w.ndim not in (1, 2) or w.shape[-1] != self.n_components:
            raise ValueError(f"weights_over_components: expected shape [K] or [M, K] with "
                             f"K={self.n_components}, got {list(w.shape)}")
        single = w.ndim == 1
        w = np.atleast_2d(w)
        tot = w.sum(axis=1, keepdims=True)
        if np.any(w < 0) or np.any(tot <= 0):
            raise ValueError("weights_over_components: must be non-negative with a positive sum per row")
        w = w / tot
        K, D = self.means_.shape
        mu = w @ self.means_
        diff = self.means_[None] - mu[:, None]                    # [M, K, D]
        sigma = (w @ self.covars_.reshape(K, D * D)).reshape(-1, D, D)
        sigma += np.matmul(np.swapaxes(diff * w[:, :, None], 1, 2), diff)
        iu, ju = np.triu_indices(D, 1)
        sigma[:, ju, iu] = sigma[:, iu, ju]                         # exactly symmetric
        return (mu[0], sigma[0]) if single else (mu, sigma)

    def _require_fitted(self) -> None:
        if not self.fitted:
            raise RuntimeError("GaussianMixture: not fitted yet; call fit() or from_params() first")

    def _augmented(self, points) -> np.ndarray:
        self._require_fitted()
        return _augment(as_array("points", points, shape=(None, self.dim)), self._shift)

    def _set_params(self, weights, means, covars, shift) -> None:
        """Store parameters and precompute what the E-step needs (one Cholesky per component)."""
        K, D = means.shape
        try:
            L = np.linalg.cholesky(covars)
        except np.linalg.LinAlgError:
            raise np.linalg.LinAlgError("GaussianMixture: a component covariance is not positive definite; "
                                        "increase reg_covar") from None
        # P_k = L_k^{-T} (upper triangular): (x - mu_k) P_k has identity covariance. The E-step
        # multiplies [x - shift, 1] by Pa = [[P_1 .. P_K], [-b_1 .. -b_K]], b_k = (mu_k - shift) P_k.
        Pa = np.empty((D + 1, K, D))
        for k in range(K):
            inv, info = lapack.dtrtri(L[k], lower=1)
            if info != 0:
                raise np.linalg.LinAlgError("GaussianMixture: singular Cholesky factor; increase reg_covar")
            Pa[:D, k] = inv.T
        Pa[D] = -np.einsum("kd,dke->ke", means - shift, Pa[:D])
        self.weights_, self.means_, self.covars_, self._shift = weights, means, covars, shift
        self._Pa = Pa.reshape(D + 1, K * D)
        # The maps of the E-step's bound: the first c columns of each P_k use only the first c
        # coordinates (P_k is upper triangular), plus the shift row.
        c = self._bound_dims = max(1, D // 3)
        self._bound_rows = np.r_[0:c, D]
        self._Pb = np.ascontiguousarray(Pa[self._bound_rows, :, :c]).reshape(c + 1, K * c)
        half_logdet = np.log(np.diagonal(L, axis1=1, axis2=2)).sum(axis=1)
        with np.errstate(divide="ignore"):
            self._log_norm = np.log(weights) - half_logdet - 0.5 * D * _LOG_2PI  # [K]

    def _log_joint(self, Xa: np.ndarray, buf: np.ndarray | None) -> np.ndarray:
        """log pi_k N(x | mu_k, Sigma_k) [n, K] for augmented points Xa [n, D+1], every pair
        computed: one product with all K whitening maps."""
        n = Xa.shape[0]
        K, D = self.n_components, self.dim
        out = None if buf is None else buf.reshape(-1)[:n * K * D].reshape(n, K * D)
        Y = np.matmul(Xa, self._Pa, out=out).reshape(n, K, D)
        return self._log_norm - 0.5 * np.vecdot(Y, Y)

    def _log_joint_bounded(self, Xa: np.ndarray, cut: float = _UNDERFLOW) -> np.ndarray:
        """The log joint of :meth:`_log_joint`, with -inf for the pairs more than ``cut`` below
        the point's best: with the default ``_UNDERFLOW`` those whose responsibility is exactly
        0 in float64.

        Those pairs are found without computing them: the squared whitened distance over the
        first c = ``_bound_dims`` coordinates (the marginal Mahalanobis distance, as P_k is
        triangular) is at most the full one, so ``log_norm_k - ½ partial`` bounds the log joint
        from above. The pair with the highest bound is computed exactly per point, then every
        pair whose bound is within ``cut`` of it. On peg data (the points of one time
        step close together, components that own stretches of time) 2 to 3 of 8 pairs remain.

        The computed pairs are the dense product's to the bit with OpenBLAS, whose kernels give
        a row the same value in any full tile of ``_ROW_TILE`` rows: each gathered block is
        padded to whole tiles, and the last ``n % _ROW_TILE`` points, which the dense product
        computes in its edge kernel, are computed the same way, for every component.
        """
        n = Xa.shape[0]
        K, D = self.n_components, self.dim
        c = self._bound_dims
        body = n - n % _ROW_TILE
        Yb = np.matmul(Xa[:body, self._bound_rows], self._Pb).reshape(body, K, c)
        bound = self._log_norm - 0.5 * np.vecdot(Yb, Yb)
        best = np.argmax(bound, axis=1)
        rows = np.arange(body)
        log_joint = np.empty((n, K))
        if body < n:         # with a whole tile before them, so that numpy calls gemm, not gemv
            start = max(0, body - _ROW_TILE)
            log_joint[body:] = self._log_joint(Xa[start:], None)[body - start:]
        lj = log_joint[:body]
        lj.fill(-np.inf)

        def exact(idx: np.ndarray, k: int) -> None:
            m = idx.size
            padded = np.empty(-(-m // _ROW_TILE) * _ROW_TILE, dtype=idx.dtype)
            padded[:m] = idx
            padded[m:] = idx[0]
            # The first c whitened coordinates are the bound's (the same products: the terms
            # of the rows past c are exact zeros); the product gives the others.
            Y = np.empty((padded.size, D))
            Y[:, :c] = Yb[padded, k]
            np.matmul(Xa[padded], self._Pa[:, k * D + c:(k + 1) * D], out=Y[:, c:])
            Y = Y[:m]
            lj[idx, k] = self._log_norm[k] - 0.5 * np.vecdot(Y, Y)

        for k in range(K):
            idx = np.flatnonzero(best == k)
            if idx.size:
                exact(idx, k)
        best_lj = lj[rows, best]
        need = bound >= (best_lj - (cut + 1e-12 * np.abs(best_lj)))[:, None]
        need[rows, best] = False
        for k in range(K):
            idx = np.flatnonzero(need[:, k])
            if idx.size:
                exact(idx, k)
        return log_joint

    def _e_step(self, Xa: np.ndarray, buf: np.ndarray | None,
                cut: float = _UNDERFLOW) -> tuple[np.ndarray, np.ndarray]:
        """Responsibilities [n, K] and log p(x) [n] for augmented points Xa [n, D+1]; pairs more
        than ``cut`` below their point's best get responsibility 0 (see ``_EM_CUT``)."""
        if self.n_components > 1 and self._bound_dims < self.dim:
            log_joint = self._log_joint_bounded(Xa, cut)
        else:
            log_joint = self._log_joint(Xa, buf)
        # The row maxima component by component (a max is exact in any order; a reduction over
        # the K-long rows is several times slower), then the responsibilities in the log joint's
        # own array, which is this call's.
        top = log_joint[:, 0].copy()
        for k in range(1, log_joint.shape[1]):
            np.maximum(top, log_joint[:, k], out=top)
        top[~np.isfinite(top)] = 0.0
        resp = np.subtract(log_joint, top[:, None], out=log_joint)
        np.exp(resp, out=resp)
        total = resp.sum(axis=1)
        resp /= total[:, None]
        return resp, np.log(total) + top

    def _m_step(self, Xa: np.ndarray, resp: np.ndarray, w: np.ndarray, shift: np.ndarray, buf: np.ndarray) -> None:
        """Weighted M-step from responsibilities [n, K] and point weights [n].

        Uses G_k = Σ_i w_i r_ik [x_i; 1][x_i; 1]ᵀ, which holds n_k, the first and the second
        moments. Responsibilities at or below ``_SKIP`` (contributions below rounding) are
        skipped, so a component costs in proportion to the points it owns.
        """
        n, D1 = Xa.shape
        D, K = D1 - 1, resp.shape[1]
        rw = resp * w[:, None]
        active = resp > _SKIP
        if _dense_m_step(resp, active):
            W = buf.reshape(n, K, D1)
            np.multiply(rw[:, :, None], Xa[:, None, :], out=W)
            G = (Xa.T @ buf).reshape(D1, K, D1).transpose(1, 0, 2)
        else:
            G = np.empty((K, D1, D1))
            for k in range(K):
                idx = np.flatnonzero(active[:, k])
                A = Xa[idx]
                G[k] = A.T @ (A * rw[idx, k, None])
        nk = G[:, D, D] + _TINY
        mu_c = G[:, :D, D] / nk[:, None]                           # [K, D], around shift
        covars = G[:, :D, :D] / nk[:, None, None] - mu_c[:, :, None] * mu_c[:, None, :]
        covars = 0.5 * (covars + np.swapaxes(covars, 1, 2))
        covars[:, np.arange(D), np.arange(D)] += self.reg_covar
        self._set_params(nk / nk.sum(), mu_c + shift, covars, shift)

    def _kmeans(self, Xc: np.ndarray, w: np.ndarray, K: int) -> np.ndarray:
        """Weighted k-means++ seeding then Lloyd iterations; returns labels [n]."""
        rng = np.random.default_rng(self.seed)
        sq = np.einsum("nd,nd->n", Xc, Xc)

        def draw(p: np.ndarray) -> int:
            cdf = np.cumsum(p)
            return min(int(np.searchsorted(cdf, rng.random() * cdf[-1], side="right")), len(p) - 1)

        centres = np.empty((K, Xc.shape[1]))
        centres[0] = Xc[draw(w)]
        d2 = np.maximum(sq - 2.0 * Xc @ centres[0] + centres[0] @ centres[0], 0.0)
        for c in range(1, K):
            p = w * d2
            centres[c] = Xc[draw(p if p.sum() > 0 else w)]
            d2 = np.minimum(d2, np.maximum(sq - 2.0 * Xc @ centres[c] + centres[c] @ centres[c], 0.0))

        labels = None
        for _ in range(self.kmeans_iterations + 1):
            dist = sq[:, None] - 2.0 * Xc @ centres.T + np.einsum("kd,kd->k", centres, centres)
            new = np.argmin(dist, axis=1)
            if labels is not None and np.array_equal(new, labels):
                break
            labels = new
            onehot = np.zeros((len(w), K))
            onehot[np.arange(len(w)), labels] = w
            mass = onehot.sum(axis=0)
            filled = mass > 0
            centres[filled] = (onehot.T @ Xc)[filled] / mass[filled, None]
        return labels
