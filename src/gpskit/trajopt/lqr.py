"""Maximum-entropy LQR backward pass and Gaussian forward pass on linear-Gaussian dynamics.

The backward pass works in homogeneous coordinates ordered ``[u, x, 1]``: the Q-function of a
step is one symmetric matrix ``Q̄ = C̄_t + F̄_tᵀ V̄_{t+1} F̄_t`` whose blocks give Q_uu, the gains
``[K_t k_t] = −Q_uu⁻¹ Q̄_{u,[x,1]}`` and the next value ``V̄_t = Q̄_{[x,1],[x,1]} + Q̄_{[x,1],u}[K_t k_t]``.
That keeps the sequential per-step work to a handful of small matrix products.
"""

from __future__ import annotations

import numpy as np
from scipy.linalg import lapack

from gpskit.types import LinearGaussianController, LinearGaussianDynamics, QuadraticCost


_posv = lapack.dposv


class NotPositiveDefiniteError(ArithmeticError):
    """Q_uu was not positive definite at step ``t`` (smallest eigenvalue ``min_eig``)."""

    def __init__(self, t: int, min_eig: float):
        super().__init__(f"Q_uu is not positive definite at time step {t} (smallest eigenvalue {min_eig:.3g}); "
                         "the cost is not convex in u there. Add action cost or raise eta.")
        self.t = t
        self.min_eig = min_eig


def _check_pair(dynamics: LinearGaussianDynamics, cost: QuadraticCost) -> None:
    dZ = dynamics.dX + dynamics.dU
    if cost.Cm.shape[0] != dynamics.T or cost.Cm.shape[1] != dZ:
        raise ValueError(f"cost: expected Cm of shape [T={dynamics.T}, {dZ}, {dZ}] to match the dynamics, "
                         f"got {list(cost.Cm.shape)}")


def homogeneous_dynamics(Fm: np.ndarray, fv: np.ndarray) -> np.ndarray:
    """F̄_t [T-1, dX+1, dU+dX+1] mapping [u; x; 1] to [x'; 1]."""
    Tm1, dX, dZ = Fm.shape
    dU = dZ - dX
    F = np.zeros((Tm1, dX + 1, dU + dX + 1))
    F[:, :dX, :dU] = Fm[:, :, dX:]
    F[:, :dX, dU:dU + dX] = Fm[:, :, :dX]
    F[:, :dX, -1] = fv
    F[:, dX, -1] = 1.0
    return F


def homogeneous_cost(Cm: np.ndarray, cv: np.ndarray, cc: np.ndarray, dX: int) -> np.ndarray:
    """C̄ [..., T, dU+dX+1, dU+dX+1] with ½ z̄ᵀ C̄ z̄ = l(z), z̄ = [u; x; 1]."""
    dZ = Cm.shape[-1]
    dU = dZ - dX
    # Four block copies move [x, u] to [u, x]: a gather through a permutation index array costs
    # ten times as much at the peg sizes.
    C = np.empty(Cm.shape[:-2] + (dZ + 1, dZ + 1))
    C[..., :dU, :dU] = Cm[..., dX:, dX:]
    C[..., :dU, dU:dZ] = Cm[..., dX:, :dX]
    C[..., dU:dZ, :dU] = Cm[..., :dX, dX:]
    C[..., dU:dZ, dU:dZ] = Cm[..., :dX, :dX]
    C[..., :dU, dZ] = cv[..., dX:]
    C[..., dU:dZ, dZ] = cv[..., :dX]
    C[..., dZ, :dZ] = C[..., :dZ, dZ]
    C[..., dZ, dZ] = 2.0 * cc
    return C


def box_qp(H: np.ndarray, g: np.ndarray, lo: np.ndarray, hi: np.ndarray, max_iter: int = 50):
    """Minimise ½ uᵀHu + gᵀu over lo <= u <= hi (H positive definite, small) by an active set.

    Returns ``(u, clamped)`` with ``clamped`` a boolean mask of the dimensions held at a bound.
    Each pass solves the free dimensions with the clamped ones fixed; a free dimension that
    leaves the box is clamped, else the clamped dimension whose gradient points furthest into
    the box is released; it ends when the Karush-Kuhn-Tucker conditions hold.
    """
    u = np.clip(np.linalg.solve(H, -g), lo, hi)
    clamped = (u <= lo) | (u >= hi)
    for _ in range(max_iter):
        free = ~clamped
        x = u.copy()
        if free.any():
            x[free] = np.linalg.solve(H[np.ix_(free, free)], -(g[free] + H[np.ix_(free, clamped)] @ u[clamped]))
        out = free & ((x < lo) | (x > hi))
        if out.any():
            u = np.clip(x, lo, hi)
            clamped = clamped | out
            continue
        u = x
        grad = H @ u + g
        release = clamped & (((u <= lo) & (grad < 0)) | ((u >= hi) & (grad > 0)))
        if not release.any():
            break
        clamped = clamped.copy()
        clamped[int(np.argmax(np.where(release, np.abs(grad), -1.0)))] = False
    return u, clamped


def backward_sweep(F: np.ndarray, C: np.ndarray, dU: int, limits=None):
    """Max-entropy LQR sweep in homogeneous coordinates.

    F: [T-1, dX+1, dZ+1] homogeneous dynamics, C: [T, dZ+1, dZ+1] homogeneous cost.
    Returns (K [T,dU,dX], k [T,dU], covar [T,dU,dU], V̄_0 [dX+1,dX+1], fail) where ``fail`` is
    the time step at which Q_uu was not positive definite (the sweep stops there and the other
    outputs are None), or -1.

    Per step: one product F̄ᵀV̄F̄ and one LAPACK Cholesky solve for [Q_uu⁻¹ | Q_uu⁻¹ Q̄_{u,[x,1]}]
    together.

    ``limits = (low [dU], high [dU], x_nominal [T, dX])`` makes the step control-limited (as in
    Tassa, Mansard and Todorov 2014; docs/algorithms.md, "The control-limited step"): where the
    mean action at the nominal state leaves the box, the dimensions :func:`box_qp` holds at a
    bound get a constant action and no feedback gain, and the value function is that of the
    resulting controller. Steps whose mean action is inside the box are computed exactly as
    without limits.
    """
    T = C.shape[0]
    dXh = C.shape[-1] - dU
    if limits is not None:
        lo, hi, x_nom = limits
        z_nom = np.concatenate([x_nom, np.ones((T, 1))], axis=1)
    # The loop is sequential and its matrices small (34 x 34 at the peg sizes), so its time goes
    # to the per-call overhead of numpy and LAPACK; each step makes 8 calls, all into buffers
    # allocated here, with the arithmetic of the plain expressions
    #     Q̄ = C̄ + (F̄ᵀV̄)F̄,  X = Q_uu⁻¹[I | Q̄_u,z],  G = −X_z,  W = Q̄_zz + Q̄_zu G,  V̄ = ½(W + Wᵀ)
    # to the bit: one dposv (Cholesky and solve) writes X into sol[t] in place; Q̄_zu G is
    # −(Q̄_zu X_z), so W = Q̄_zz − Q̄_zu X_z and the gains are negated once after the loop; and the
    # sweep keeps Vs = W + Wᵀ (= 2V̄) with ½F̄ᵀ precomputed, as scaling by ½ is exact.
    dZh = C.shape[-1]
    halfFT = np.ascontiguousarray(np.swapaxes(F, 1, 2)) * 0.5
    sol = np.empty((T, dZh, dU))           # sol[t].T: the Fortran-ordered [dU, dZh] right side
    sol[:, :dU] = np.eye(dU)
    FTV = np.empty((dZh, dXh))
    Qbuf = np.empty((dZh, dZh))
    W = np.empty((dXh, dXh))
    Vs = np.empty((dXh, dXh))
    Wt = W.T
    # The views of the loop, made once (each view costs as much as a small product's call).
    Quu, Quz, Qzu, Qzz = Qbuf[:dU, :dU], Qbuf[:dU, dU:], Qbuf[dU:, :dU], Qbuf[dU:, dU:]
    solT = np.swapaxes(sol, 1, 2)
    np.copyto(Qbuf, C[T - 1])
    for t in range(T - 1, -1, -1):
        if t < T - 1:
            np.matmul(halfFT[t], Vs, out=FTV)
            np.matmul(FTV, F[t], out=Qbuf)
            np.add(C[t], Qbuf, out=Qbuf)
        X = solT[t]
        Xz = X[:, dU:]
        np.copyto(Xz, Quz)
        _, _, info = _posv(Quu, X, 1, 0, 1)      # lower, overwrite_a, overwrite_b: positional, 0.5 us less
        if info != 0:
            return None, None, None, None, t
        if limits is not None:
            G = -Xz
            u_nom = G @ z_nom[t]
            if np.any(u_nom < lo) or np.any(u_nom > hi):
                # The value of u = G z for a G that is not the unconstrained minimiser.
                try:
                    G = _clamped_gains(Qbuf, dU, z_nom[t], lo, hi)
                except np.linalg.LinAlgError:
                    # A Q_uu the Cholesky test passes but the box QP cannot solve with (its
                    # eigenvalues span 1e17 and more): not positive definite in practice.
                    return None, None, None, None, t
                Xz[...] = -G
                QzuG = Qzu @ G
                Wc = Qzz + QzuG + QzuG.T + G.T @ Quu @ G
                np.add(Wc, Wc.T, out=Vs)
                continue
        np.matmul(Qzu, Xz, out=W)
        np.subtract(Qzz, W, out=W)
        np.add(W, Wt, out=Vs)
    covar = sol[:, :dU]                     # Q_uu⁻¹ transposed; symmetrised below
    covar = covar + np.swapaxes(covar, 1, 2)
    covar *= 0.5
    gains = np.negative(np.swapaxes(sol[:, dU:], 1, 2), out=np.empty((T, dU, dXh)))
    V = Vs * 0.5
    return gains[..., :-1], gains[..., -1], covar, V, -1


def _clamped_gains(Q: np.ndarray, dU: int, z: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Gains [dU, dX+1] of the control-limited step at the nominal ``z = [x; 1]``: the clamped
    dimensions a constant at their bound, the free ones -Q_ff⁻¹ (Q_f,[x,1] z-part + Q_fc u_c)."""
    Quu, Quz = Q[:dU, :dU], Q[:dU, dU:]
    u, clamped = box_qp(Quu, Quz @ z, lo, hi)
    G = np.zeros((dU, Quz.shape[1]))
    G[clamped, -1] = u[clamped]
    free = ~clamped
    if free.any():
        Qff = Quu[np.ix_(free, free)]
        G[free] = -np.linalg.solve(Qff, Quz[free])
        G[free, -1] -= np.linalg.solve(Qff, Quu[np.ix_(free, clamped)] @ u[clamped])
    return G


def lqr_backward(dynamics: LinearGaussianDynamics, cost: QuadraticCost) -> LinearGaussianController:
    """Maximum-entropy LQR on ``dynamics`` and ``cost``.

    Returns the controller ``u_t ~ N(K_t x_t + k_t, Q_uu,t⁻¹)`` that minimises the expected
    cost minus the policy entropy. Raises :class:`NotPositiveDefiniteError` when Q_uu is not
    positive definite at some step.
    """
    _check_pair(dynamics, cost)
    K, k, covar, _, fail = _lqr(dynamics, cost)
    if fail >= 0:
        raise NotPositiveDefiniteError(fail, _quu_min_eig(dynamics, cost, fail))
    return LinearGaussianController._unchecked(K, k, covar)


def cost_to_go(dynamics: LinearGaussianDynamics, cost: QuadraticCost) -> np.ndarray:
    """Homogeneous value matrix V̄_0 [dX+1, dX+1] of the LQR solution: V(x) = ½ [x;1]ᵀ V̄_0 [x;1]
    (without the constant contributions of dynamics noise and policy entropy)."""
    _check_pair(dynamics, cost)
    _, _, _, V, fail = _lqr(dynamics, cost)
    if fail >= 0:
        raise NotPositiveDefiniteError(fail, _quu_min_eig(dynamics, cost, fail))
    return V


def _lqr(dynamics, cost):
    F = homogeneous_dynamics(dynamics.Fm, dynamics.fv)
    C = homogeneous_cost(cost.Cm, cost.cv, cost.cc, dynamics.dX)
    return backward_sweep(F, C, dynamics.dU)


def _quu_min_eig(dynamics, cost, t_fail):
    """Recompute Q_uu at the failing step, for the error message."""
    F = homogeneous_dynamics(dynamics.Fm, dynamics.fv)
    C = homogeneous_cost(cost.Cm, cost.cv, cost.cc, dynamics.dX)
    dU = dynamics.dU
    Q = C[t_fail]
    if t_fail < dynamics.T - 1:
        _, _, _, V, _ = backward_sweep(F[t_fail + 1:], C[t_fail + 1:], dU)
        Q = Q + F[t_fail].T @ V @ F[t_fail]
    return float(np.linalg.eigvalsh(Q[:dU, :dU])[0])


def state_marginals(K, k, covar, Fm, fv, dyn_covar, x0_mean, x0_covar):
    """State marginals x_t ~ N(mu_x [T,dX], sig_x [T,dX,dX]) of one controller on one model.

    The closed-loop matrices A_t = Fx_t + Fu_t K_t, the injected noise Fu_t S_t Fu_tᵀ + W_t and
    the offsets are formed for all steps at once; the sequential part is the two products of
    Σ_{t+1} = A_t Σ_t A_tᵀ + N_t and one matrix-vector product per step.
    """
    T, dU, dX = K.shape
    Fx, Fu = Fm[:, :, :dX], Fm[:, :, dX:]
    A = Fx + Fu @ K[:-1]
    At = np.ascontiguousarray(np.swapaxes(A, 1, 2))
    noise = Fu @ covar[:-1] @ np.swapaxes(Fu, 1, 2) + dyn_covar
    offset = np.einsum("tij,tj->ti", Fu, k[:-1]) + fv
    mu_x = np.empty((T, dX))
    sig_x = np.empty((T, dX, dX))
    mu_x[0] = x0_mean
    sig_x[0] = x0_covar
    # Every product writes into its place (the per-call overhead is most of a step's time); the
    # arithmetic is that of mu_x[t+1] = A_t mu_x[t] + offset_t, sig_x[t+1] = (A_t sig_x[t]) A_tᵀ + N_t.
    AS = np.empty((dX, dX))
    for t in range(T - 1):
        np.add(np.matmul(A[t], mu_x[t]), offset[t], out=mu_x[t + 1])
        np.matmul(A[t], sig_x[t], out=AS)
        np.add(np.matmul(AS, At[t], out=sig_x[t + 1]), noise[t], out=sig_x[t + 1])
    sig_x += np.swapaxes(sig_x, 1, 2)
    sig_x *= 0.5
    return mu_x, sig_x


def forward_sweep(K, k, covar, Fm, fv, dyn_covar, x0_mean, x0_covar):
    """State-action marginals: mu [T, dX+dU], sigma [T, dX+dU, dX+dU]."""
    T, dU, dX = K.shape
    mu_x, sig_x = state_marginals(K, k, covar, Fm, fv, dyn_covar, x0_mean, x0_covar)
    SxKt = sig_x @ np.swapaxes(K, 1, 2)
    mu = np.concatenate([mu_x, np.einsum("tux,tx->tu", K, mu_x) + k], axis=-1)
    sigma = np.empty((T, dX + dU, dX + dU))
    sigma[:, :dX, :dX] = sig_x
    sigma[:, :dX, dX:] = SxKt
    sigma[:, dX:, :dX] = np.swapaxes(SxKt, 1, 2)
    sigma[:, dX:, dX:] = K @ SxKt + covar
    return mu, sigma


def forward_pass(controller: LinearGaussianController, dynamics: LinearGaussianDynamics):
    """Gaussian marginals of z_t = [x_t; u_t] under ``controller`` on ``dynamics``.

    Returns mu [T, dX+dU] and sigma [T, dX+dU, dX+dU].
    """
    if (controller.T, controller.dX, controller.dU) != (dynamics.T, dynamics.dX, dynamics.dU):
        raise ValueError(f"controller: shape (T, dX, dU) = {(controller.T, controller.dX, controller.dU)} does not "
                         f"match dynamics {(dynamics.T, dynamics.dX, dynamics.dU)}")
    return forward_sweep(controller.K, controller.k, controller.covar, dynamics.Fm, dynamics.fv,
                         dynamics.covar, dynamics.x0_mean, dynamics.x0_covar)
