"""Plain versions of gpskit's optimised routines: the same mathematics written directly, one
expression per formula, as the tests' reference for the fast code (tests/test_fast_paths.py,
tests/test_pilco.py; benchmarks/bench_pilco.py --reference)."""

from __future__ import annotations

import numpy as np
from scipy.linalg import lapack


def homogeneous_cost(Cm, cv, cc, dX):
    """C̄ with ½ z̄ᵀ C̄ z̄ = ½ zᵀ Cm z + cvᵀ z + cc for z̄ = [u; x; 1], z = [x; u], built as
    Pᵀ [[Cm, cv], [cvᵀ, 2 cc]] P with P the permutation matrix taking z̄ to [z; 1]."""
    dZ = Cm.shape[-1]
    full = np.zeros(Cm.shape[:-2] + (dZ + 1, dZ + 1))
    full[..., :dZ, :dZ] = Cm
    full[..., :dZ, dZ] = cv
    full[..., dZ, :dZ] = cv
    full[..., dZ, dZ] = 2.0 * cc
    order = np.r_[dX:dZ, 0:dX, dZ]
    P = np.eye(dZ + 1)[:, order]
    return P.T @ full @ P


def backward_sweep(F, C, dU):
    """Max-entropy LQR sweep without limits: (K, k, covar, V̄_0, fail), as
    gpskit.trajopt.lqr.backward_sweep."""
    T = C.shape[0]
    dXh = C.shape[-1] - dU
    gains = np.empty((T, dU, dXh))
    covar = np.empty((T, dU, dU))
    rhs = np.zeros((dU, dU + dXh), order="F")
    V = None
    for t in range(T - 1, -1, -1):
        Q = C[t] if V is None else C[t] + F[t].T @ V @ F[t]
        chol, info = lapack.dpotrf(Q[:dU, :dU], lower=1, clean=0)
        if info != 0:
            return None, None, None, None, t
        rhs[:, :dU] = np.eye(dU)
        rhs[:, dU:] = Q[:dU, dU:]
        sol, info = lapack.dpotrs(chol, rhs, lower=1)
        covar[t] = sol[:, :dU]
        G = -sol[:, dU:]
        gains[t] = G
        V = Q[dU:, dU:] + Q[dU:, :dU] @ G
        V = 0.5 * (V + V.T)
    covar = 0.5 * (covar + np.swapaxes(covar, 1, 2))
    return gains[..., :-1], gains[..., -1], covar, V, -1


def state_marginals(K, k, covar, Fm, fv, dyn_covar, x0_mean, x0_covar):
    """State marginals (mu_x [T, dX], sig_x [T, dX, dX]), as gpskit.trajopt.lqr.state_marginals."""
    T, dU, dX = K.shape
    mu_x = np.empty((T, dX))
    sig_x = np.empty((T, dX, dX))
    mu_x[0], sig_x[0] = x0_mean, x0_covar
    for t in range(T - 1):
        Fx, Fu = Fm[t, :, :dX], Fm[t, :, dX:]
        A = Fx + Fu @ K[t]
        mu_x[t + 1] = A @ mu_x[t] + Fu @ k[t] + fv[t]
        sig_x[t + 1] = A @ sig_x[t] @ A.T + Fu @ covar[t] @ Fu.T + dyn_covar[t]
    return mu_x, 0.5 * (sig_x + np.swapaxes(sig_x, 1, 2))


def log_joint(weights, means, covars, X):
    """log pi_k N(x | mu_k, Sigma_k) [n, K] for points X [n, D], every pair from its Cholesky."""
    L = np.linalg.cholesky(covars)
    out = np.empty((X.shape[0], len(weights)))
    for k in range(len(weights)):
        z = np.linalg.solve(L[k], (X - means[k]).T)
        out[:, k] = (np.log(weights[k]) - np.log(np.diag(L[k])).sum() - 0.5 * X.shape[1] * np.log(2 * np.pi)
                     - 0.5 * (z * z).sum(axis=0))
    return out


def moment_match_std(gp, m, S):
    """gpskit.algorithms.pilco.gp._moment_match_std written directly, every term through
    autograd: the reference the fast version is tested and benchmarked against (much slower and
    far more memory under autograd at the peg3d sizes)."""
    import torch

    from gpskit.algorithms.pilco.gp import DT, _noise_std, _pairs

    E, M = gp.beta.shape
    D = m.shape[0]
    eye = torch.eye(D, dtype=DT)
    ell2 = torch.exp(2 * gp.log_ell)                                   # [E, D]
    iL = 1.0 / ell2
    sf2 = torch.exp(2 * gp.log_sf)
    nu = gp.Z - m                                                       # [M, D]
    # Mean: q_ai = sf² |S Λ⁻¹ + I|^(-1/2) exp(−½ ν_iᵀ (S + Λ)⁻¹ ν_i)
    B = S[None] + torch.diag_embed(ell2)                                # [E, D, D]
    LB = torch.linalg.cholesky(B)
    t = torch.cholesky_solve(nu.T.expand(E, D, M), LB)                  # (S+Λ)⁻¹ ν  [E, D, M]
    logdetB = 2 * torch.log(torch.diagonal(LB, dim1=1, dim2=2)).sum(-1)
    logc = torch.log(sf2) - 0.5 * (logdetB - torch.log(ell2).sum(-1))   # [E]
    q = torch.exp(logc[:, None] - 0.5 * (nu.T[None] * t).sum(1))       # [E, M]
    bq = gp.beta * q
    Mn = bq.sum(-1)
    V = S @ (t @ bq[:, :, None])[..., 0].T                              # cov(z, Δ) [D, E]
    # Covariance: Q_ab,ij = k_a(z_i, m) k_b(z_j, m) |R|^(-1/2) exp(½ ζᵀ R⁻¹ S ζ), ζ = Λa⁻¹ν_i + Λb⁻¹ν_j.
    # With W_xy = Λx⁻¹ (R⁻¹S) Λy⁻¹ the exponent is ½ν_iᵀW_aa ν_i + ½ν_jᵀW_bb ν_j + ν_iᵀW_ab ν_j; each
    # product with ν is one large matrix product over all pairs (a few batched small ones are slower).
    ia, ib = _pairs(E)
    P = ia.shape[0]
    logk = torch.log(sf2)[:, None] - 0.5 * ((nu * nu) @ iL.T).T           # [E, M]
    R = S[None] * (iL[ia] + iL[ib])[:, None, :] + eye                   # S diag(iLa + iLb) + I  [P, D, D]
    Tm = torch.linalg.solve(R, S.expand(P, D, D))                       # R⁻¹ S
    Tm = 0.5 * (Tm + Tm.transpose(1, 2))
    logdetR = torch.linalg.slogdet(R)[1]
    la, lb = iL[ia][:, :, None], iL[ib][:, None, :]
    W = torch.cat([la * Tm * lb, la * Tm * la.transpose(1, 2), lb.transpose(1, 2) * Tm * lb])  # [3P, D, D]
    nuW = (nu @ W.permute(1, 0, 2).reshape(D, 3 * P * D)).reshape(M, 3 * P, D).permute(1, 0, 2)  # [3P, M, D]
    cross = (nuW[:P].reshape(P * M, D) @ nu.T).reshape(P, M, M)
    qa = (nuW[P:2 * P] * nu).sum(-1)                                     # [P, M]
    qb = (nuW[2 * P:] * nu).sum(-1)
    logQ = (logk[ia][:, :, None] + logk[ib][:, None, :] + 0.5 * (qa[:, :, None] + qb[:, None, :])
            + cross - 0.5 * logdetR[:, None, None])
    Q = torch.exp(logQ)
    Eff = ((gp.beta[ia][:, :, None] * gp.beta[ib][:, None, :]) * Q).sum((1, 2))
    C = torch.zeros(E, E, dtype=DT)
    C = C.index_put((ia, ib), Eff).index_put((ib, ia), Eff)
    C = C - Mn[:, None] * Mn[None, :]
    diag = ia == ib
    trace = (gp.iK[ia[diag]] * Q[diag].transpose(1, 2)).sum((1, 2))
    C = C + torch.diag(sf2 - trace + _noise_std(gp.log_sn) ** 2)
    C = 0.5 * (C + C.T)
    return Mn, C, V


def log_evidence(Zn, Yn, log_ell, log_sf, log_sn):
    """gpskit.algorithms.pilco.gp.log_evidence written directly (Σ_a log N(y_a; 0, K_a + σ_a² I)
    through a Cholesky factor), for autograd to differentiate: the baseline of its closed-form
    gradient and of its value."""
    import torch

    from gpskit.algorithms.pilco.gp import DT, _noise_std, se_kernel

    n = Zn.shape[0]
    K = se_kernel(Zn, Zn, log_ell, log_sf) + (_noise_std(log_sn) ** 2)[:, None, None] * torch.eye(n, dtype=DT)
    L = torch.linalg.cholesky(K)
    y = Yn.T[:, :, None]
    fit = -0.5 * (y * torch.cholesky_solve(y, L)).sum((1, 2))
    logdet = torch.log(torch.diagonal(L, dim1=1, dim2=2)).sum(-1)
    return (fit - logdet - 0.5 * n * np.log(2 * np.pi)).sum()


def quadratic_expansion(d, X, U):
    """The expansion of derivatives ``d`` around samples X [N, T, dX], U [N, T, dU]: the whole H
    assembled, then symmetrised as a whole (gpskit.costs.base.quadratic_expansion)."""
    dX = X.shape[-1]
    Z = np.concatenate([X, U], axis=-1)
    N, T, dZ = Z.shape
    H = np.empty((N, T, dZ, dZ))
    H[..., :dX, :dX] = d.lxx
    H[..., dX:, dX:] = d.luu
    H[..., dX:, :dX] = d.lux
    H[..., :dX, dX:] = np.swapaxes(d.lux, -1, -2)
    H = 0.5 * (H + np.swapaxes(H, -1, -2))
    g = np.concatenate([d.lx, d.lu], axis=-1)
    Hz = np.einsum("ntij,ntj->nti", H, Z)
    cv = g - Hz
    cc = d.l - np.einsum("nti,nti->nt", g, Z) + 0.5 * np.einsum("nti,nti->nt", Z, Hz)
    return H.mean(axis=0), cv.mean(axis=0), cc.mean(axis=0)
