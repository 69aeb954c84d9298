"""PILCO's numerics in PyTorch (float64): GP evidence, the sparse posterior, moment matching,
the expected saturating cost and the policy optimisation. See :mod:`gpskit.algorithms.pilco`."""

from __future__ import annotations

import contextlib
from dataclasses import dataclass
from functools import cached_property, lru_cache

import numpy as np
import torch

from gpskit.algorithms.pilco.algorithm import GPHyper, PILCOConfig, transitions
from gpskit.costs import CostSum, StateQuadraticCost, StateTargetCost
from gpskit.types import LinearGaussianController

DT = torch.float64


# ============================================================================ GP
@dataclass(frozen=True, eq=False)
class Standardizer:
    """Input and output means and standard deviations (numpy)."""

    in_mean: np.ndarray
    in_std: np.ndarray
    out_mean: np.ndarray
    out_std: np.ndarray

    @classmethod
    def fit(cls, Zin: np.ndarray, Y: np.ndarray, floor: float = 1e-3) -> "Standardizer":
        si, so = Zin.std(axis=0), Y.std(axis=0)
        return cls(Zin.mean(axis=0), np.maximum(si, floor * max(si.max(), 1e-12)),
                   Y.mean(axis=0), np.maximum(so, floor * max(so.max(), 1e-12)))


NOISE_FLOOR = 1e-3   # standardised units


def _sq_dist(A: torch.Tensor, B: torch.Tensor, inv_ell: torch.Tensor) -> torch.Tensor:
    """Scaled squared distances [E, n, m] between A [n, D] and B [m, D] with inv_ell [E, D]."""
    As = A[None] * inv_ell[:, None, :]
    Bs = B[None] * inv_ell[:, None, :]
    d = (As * As).sum(-1)[:, :, None] + (Bs * Bs).sum(-1)[:, None, :] - 2 * As @ Bs.transpose(1, 2)
    return d.clamp_min(0.0)


def se_kernel(A, B, log_ell, log_sf) -> torch.Tensor:
    """k_a(A, B) = sf_a² exp(−½ |(A − B)/ell_a|²), batched over outputs: [E, n, m]."""
    return torch.exp(2 * log_sf)[:, None, None] * torch.exp(-0.5 * _sq_dist(A, B, torch.exp(-log_ell)))


def _noise_std(log_sn: torch.Tensor) -> torch.Tensor:
    return torch.exp(log_sn) + NOISE_FLOOR


def log_evidence(Zn: torch.Tensor, Yn: torch.Tensor, log_ell, log_sf, log_sn) -> torch.Tensor:
    """Σ_a log p(y_a | Z) of E exact GPs on standardised data Zn [n, D], Yn [n, E]; differentiable
    in the hyperparameters through :class:`_LogEvidence` (the closed-form gradient)."""
    if torch.is_grad_enabled() and any(t.requires_grad for t in (log_ell, log_sf, log_sn)):
        return _LogEvidence.apply(log_ell, log_sf, log_sn, Zn, Yn)
    return _log_evidence(Zn, Yn, log_ell, log_sf, log_sn, gradient=False)[0]


def _log_evidence(Zn, Yn, log_ell, log_sf, log_sn, gradient: bool):
    """The log evidence and, with ``gradient``, its gradient in (log_ell, log_sf, log_sn):
    with α = K⁻¹y and W = ½(ααᵀ − K⁻¹) = d log p / dK, dK/d log sf = 2 K_f,
    dK/d log sn = 2 sn (sn − floor) I and dK_ij/d log ell_d = K_f,ij (z_id − z_jd)² / ell_d², so with
    V = W ∘ K_f the length-scale gradient is (2 Σ_i z_id² (V1)_i − 2 z_dᵀ V z_d) / ell_d²."""
    n = Zn.shape[0]
    Kf = se_kernel(Zn, Zn, log_ell, log_sf)
    sn = _noise_std(log_sn)
    K = Kf + (sn ** 2)[:, None, None] * torch.eye(n, dtype=DT)
    L = torch.linalg.cholesky(K)
    y = Yn.T[:, :, None]
    alpha = torch.cholesky_solve(y, L)
    fit = -0.5 * (y * alpha).sum((1, 2))
    logdet = torch.log(torch.diagonal(L, dim1=1, dim2=2)).sum(-1)
    value = (fit - logdet - 0.5 * n * np.log(2 * np.pi)).sum()
    if not gradient:
        return value, None
    W = 0.5 * (alpha @ alpha.transpose(1, 2) - torch.cholesky_inverse(L))
    V = W * Kf
    g_sf = 2 * V.sum((1, 2))
    g_sn = 2 * sn * (sn - NOISE_FLOOR) * torch.diagonal(W, dim1=1, dim2=2).sum(-1)
    g_ell = 2 * (Zn ** 2 * V.sum(2)[:, :, None]).sum(1) - 2 * (Zn * (V @ Zn)).sum(1)
    g_ell = g_ell * torch.exp(-2 * log_ell)
    return value, (g_ell, g_sf, g_sn)


class _LogEvidence(torch.autograd.Function):
    """:func:`log_evidence` with its closed-form gradient, formed in the forward pass: autograd
    through the Cholesky factor of E [n, n] kernels costs several times the forward pass."""

    @staticmethod
    def forward(ctx, log_ell, log_sf, log_sn, Zn, Yn):
        value, grads = _log_evidence(Zn, Yn, log_ell, log_sf, log_sn, gradient=True)
        ctx.save_for_backward(*grads)
        return value

    @staticmethod
    def backward(ctx, g):
        g_ell, g_sf, g_sn = ctx.saved_tensors
        return g * g_ell, g * g_sf, g * g_sn, None, None


def hyper_penalty(log_ell, log_sf, log_sn, ell_bound: float = 100.0, snr_bound: float = 500.0, p: int = 30):
    """The original's curb on the hyperparameters: (log(ell)/log(ell_bound))^p and
    (log(sf/sn)/log(snr_bound))^p (inputs are standardised, so ell is in units of the data std)."""
    return (((log_ell / np.log(ell_bound)) ** p).sum()
            + (((log_sf - torch.log(_noise_std(log_sn))) / np.log(snr_bound)) ** p).sum())


def fit_hyperparameters(Zn: np.ndarray, Yn: np.ndarray, init: GPHyper | None = None,
                        iterations: int = 100) -> tuple[GPHyper, float]:
    """Maximise the log evidence (minus :func:`hyper_penalty`) of E GPs on standardised data;
    returns the hyperparameters and the final negative log evidence per data point."""
    n, D = Zn.shape
    E = Yn.shape[1]
    if init is None:
        init = GPHyper(np.zeros((E, D)) + 0.5 * np.log(D), np.zeros(E), np.full(E, np.log(0.1)))
    params = [torch.tensor(a, dtype=DT, requires_grad=True) for a in (init.log_ell, init.log_sf, init.log_sn)]
    Zt, Yt = torch.as_tensor(Zn, dtype=DT), torch.as_tensor(Yn, dtype=DT)
    opt = torch.optim.LBFGS(params, lr=1.0, max_iter=iterations, line_search_fn="strong_wolfe",
                            tolerance_grad=1e-6, tolerance_change=1e-9)

    def closure():
        opt.zero_grad()
        loss = -log_evidence(Zt, Yt, *params) / n + hyper_penalty(*params)
        loss.backward()
        return loss

    with contextlib.suppress(torch.linalg.LinAlgError):  # keep the last parameters the line search accepted
        opt.step(closure)
    with torch.no_grad():
        try:
            nle = float(-log_evidence(Zt, Yt, *params) / n)
            hyp = GPHyper(*(p.detach().numpy().copy() for p in params))
        except torch.linalg.LinAlgError:
            hyp, nle = init, float("nan")
    if not all(np.all(np.isfinite(a)) for a in (hyp.log_ell, hyp.log_sf, hyp.log_sn)):
        hyp = init
    return hyp, nle


@dataclass(eq=False)
class GPPosterior:
    """What moment matching needs, as torch tensors in standardised coordinates: inducing (or
    training) inputs Z [M, D], weights beta [E, M], iK [E, M, M] (so that the predictive variance
    is sf² − k*ᵀ iK k* + noise), the hyperparameters and the standardiser."""

    Z: torch.Tensor
    beta: torch.Tensor
    iK: torch.Tensor
    log_ell: torch.Tensor
    log_sf: torch.Tensor
    log_sn: torch.Tensor
    std: Standardizer

    @cached_property
    def pair_constants(self) -> dict:
        """What the moment matching's pair sums need of the GP alone (:func:`_pair_constants`),
        computed once: a posterior's tensors never change after :func:`posterior` builds it."""
        return _pair_constants(self)

    def predict(self, Zin: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Predictive mean and variance of f (no noise), [n, E] each, at inputs [n, D] in original units."""
        s = self.std
        Zn = torch.as_tensor((Zin - s.in_mean) / s.in_std, dtype=DT)
        with torch.no_grad():
            k = se_kernel(Zn, self.Z, self.log_ell, self.log_sf)           # [E, n, M]
            mean = (k @ self.beta[:, :, None])[..., 0].T
            var = torch.exp(2 * self.log_sf)[None] - torch.einsum("enm,emk,enk->ne", k, self.iK, k)
        return (mean.numpy() * s.out_std + s.out_mean, var.clamp_min(0).numpy() * s.out_std ** 2)


def posterior(Zn: np.ndarray, Yn: np.ndarray, hyp: GPHyper, std: Standardizer, inducing: int,
              rng: np.random.Generator) -> GPPosterior:
    """Full GP when the data are at most ``inducing`` points, else the DTC sparse GP on
    ``inducing`` inputs drawn from the data without replacement."""
    n = Zn.shape[0]
    le, lf, ln = (torch.as_tensor(a, dtype=DT) for a in (hyp.log_ell, hyp.log_sf, hyp.log_sn))
    Zt, Yt = torch.as_tensor(Zn, dtype=DT), torch.as_tensor(Yn, dtype=DT)
    sn2 = _noise_std(ln) ** 2
    if n <= inducing:
        K = se_kernel(Zt, Zt, le, lf) + sn2[:, None, None] * torch.eye(n, dtype=DT)
        L = torch.linalg.cholesky(K)
        iK = torch.cholesky_inverse(L)
        beta = (iK @ Yt.T[:, :, None])[..., 0]
        return GPPosterior(Zt, beta, iK, le, lf, ln, std)
    idx = np.sort(rng.choice(n, size=inducing, replace=False))
    Zu = Zt[idx]
    jitter = 1e-6 * torch.exp(2 * lf)[:, None, None] * torch.eye(inducing, dtype=DT)
    Kzz = se_kernel(Zu, Zu, le, lf) + jitter
    Kzx = se_kernel(Zu, Zt, le, lf)                                        # [E, M, n]
    A = Kzz + (Kzx @ Kzx.transpose(1, 2)) / sn2[:, None, None]
    LA = torch.linalg.cholesky(A)
    Lz = torch.linalg.cholesky(Kzz)
    Sigma = torch.cholesky_inverse(LA)
    beta = (torch.cholesky_solve(Kzx @ Yt.T[:, :, None], LA))[..., 0] / sn2[:, None]
    iK = torch.cholesky_inverse(Lz) - Sigma
    iK = 0.5 * (iK + iK.transpose(1, 2))
    return GPPosterior(Zu, beta, iK, le, lf, ln, std)


# ============================================================================ moment matching
def moment_match(gp: GPPosterior, m: torch.Tensor, S: torch.Tensor, match=None):
    """Mean [E], covariance [E, E] and input-output covariance cov(z, Δ) [D, E] of the GP's
    prediction Δ at a Gaussian input z ~ N(m, S) (original units). ``match(gp, m, S)``: the
    moment matching in standardised units (default :func:`_moment_match_std`; the tests and
    benchmarks/bench_pilco.py pass the plain one of tests/plain.py)."""
    s = gp.std
    in_std = torch.as_tensor(s.in_std, dtype=DT)
    out_std = torch.as_tensor(s.out_std, dtype=DT)
    mn = (m - torch.as_tensor(s.in_mean, dtype=DT)) / in_std
    Sn = S / (in_std[:, None] * in_std[None, :])
    Mn, Cn, Vn = (match or _moment_match_std)(gp, mn, Sn)
    Mo = torch.as_tensor(s.out_mean, dtype=DT) + out_std * Mn
    So = Cn * (out_std[:, None] * out_std[None, :])
    Co = Vn * (in_std[:, None] * out_std[None, :])
    return Mo, So, Co


@lru_cache(maxsize=None)
def _pairs(E: int) -> tuple[torch.Tensor, torch.Tensor]:
    ia, ib = np.triu_indices(E)
    return torch.as_tensor(ia), torch.as_tensor(ib)


def _moment_match_std(gp: GPPosterior, m: torch.Tensor, S: torch.Tensor):
    """Mean [E], covariance [E, E] and cov(z, Δ) [D, E] at z ~ N(m, S), standardised units.

    The formulas of tests/plain.py's ``moment_match_std``; the covariance's sums over pairs of
    inducing inputs, which dominate at the peg3d sizes (351 output pairs x 50 x 50 terms), are
    one :class:`_PairSums` whose gradient is formed in the forward pass from the same
    intermediates, so that autograd keeps no [pairs, M, M] tensors."""
    E, M = gp.beta.shape
    c = gp.pair_constants
    ell2, sf2 = c["ell2"], c["sf2"]
    D = m.shape[0]
    nu = gp.Z - m                                                       # [M, D]
    B = S[None] + torch.diag_embed(ell2)                                # [E, D, D]
    LB = torch.linalg.cholesky(B)
    t = torch.cholesky_solve(nu.T.expand(E, D, M), LB)                  # (S+Λ)⁻¹ ν  [E, D, M]
    logdetB = 2 * torch.log(torch.diagonal(LB, dim1=1, dim2=2)).sum(-1)
    logc = torch.log(sf2) - 0.5 * (logdetB - c["logdet_ell2"])          # [E]
    q = torch.exp(logc[:, None] - 0.5 * (nu.T[None] * t).sum(1))       # [E, M]
    bq = gp.beta * q
    Mn = bq.sum(-1)
    V = S @ (t @ bq[:, :, None])[..., 0].T                              # cov(z, Δ) [D, E]
    ia, ib = c["ia"], c["ib"]
    F = _PairSums.apply(m, S, gp)                                       # [P]
    C = torch.zeros(E, E, dtype=DT)
    C = C.index_put((ia, ib), F).index_put((ib, ia), F)
    C = C - Mn[:, None] * Mn[None, :]
    C = C + torch.diag(sf2 + _noise_std(gp.log_sn) ** 2)
    C = 0.5 * (C + C.T)
    return Mn, C, V


def _pair_constants(gp: GPPosterior) -> dict:
    """What the pair sums need of the GP alone (read through ``gp.pair_constants``, which keeps
    it): the pairs a ≤ b, products of their inverse squared length-scales, and the weights
    G_ab = β_a β_bᵀ (− iK_aᵀ when a = b), each laid out as :func:`pair_sums` uses it."""
    with torch.no_grad():
        E, M = gp.beta.shape
        D = gp.Z.shape[1]
        ia, ib = _pairs(E)
        ell2 = torch.exp(2 * gp.log_ell)
        iL = 1.0 / ell2
        G = gp.beta[ia][:, :, None] * gp.beta[ib][:, None, :]          # [P, M(i), M(j)]
        diag = torch.nonzero(ia == ib)[:, 0]
        G[diag] -= gp.iK[ia[diag]].transpose(1, 2)
        la, lb = iL[ia], iL[ib]
        lam = la + lb
        dl = torch.sqrt(lam)
        iu, ju = (torch.as_tensor(x) for x in np.triu_indices(D))
        sym_w = torch.where(iu == ju, 1.0, 2.0).to(DT)                   # weights of an upper triangle's entries

        def outer(x, y):                                                # [P, D, D]
            return x[:, :, None] * y[:, None, :]

        return {"ia": ia, "ib": ib, "ell2": ell2, "sf2": torch.exp(2 * gp.log_sf),
                "logdet_ell2": torch.log(ell2).sum(-1), "logsf2": 2 * gp.log_sf, "iL": iL,
                "la": la, "lb": lb, "lam": lam, "G": G.permute(2, 1, 0).contiguous(),   # [M(j), M(i), P]
                "DD": outer(dl, dl), "iDD": outer(1 / dl, 1 / dl),
                "iDD_eye": torch.diag_embed(1 / lam), "LaLb_edp": outer(la, lb).permute(2, 1, 0).contiguous(),
                "iu": iu, "ju": ju, "LaLa_u": outer(la, la)[:, iu, ju] * sym_w,
                "LbLb_u": outer(lb, lb)[:, iu, ju] * sym_w,
                "LaLa": outer(la, la), "LbLb": outer(lb, lb), "LaLb2": 2 * outer(la, lb)}


def pair_sums(gp: GPPosterior, m: torch.Tensor, S: torch.Tensor, jacobian: bool = False):
    """F_ab = Σ_ij G_ab,ij Q_ab,ij for every output pair a ≤ b at z ~ N(m, S) (standardised), with
    Q_ab,ij = k_a(z_i, m) k_b(z_j, m) |R|^(-1/2) exp(½ ζᵀ R⁻¹S ζ), ζ = Λa⁻¹ν_i + Λb⁻¹ν_j,
    R = S (Λa⁻¹ + Λb⁻¹) + I; with ``jacobian`` also dF/dm [P, D] and A, Y [P, D, D] whose
    products A_p Y_p have the symmetric part of 2 dF_p/dS. Not differentiable itself (it works
    in place): :class:`_PairSums` is its autograd node.

    Numerics: with Λ = Λa⁻¹ + Λb⁻¹ and B = Λ^½ S Λ^½ + I (symmetric positive definite),
    R = Λ^-½ B Λ^½, so one Cholesky factor of B gives log|R| = log|B| and
    T = R⁻¹S = Λ^-½ (I − B⁻¹) Λ^-½. The exponent ½ζᵀTζ splits into
    ½ν_iᵀ W_aa ν_i + ½ν_jᵀ W_bb ν_j + ν_iᵀ W_ab ν_j with W_xy = Λx⁻¹ T Λy⁻¹: the quadratic terms
    are one matrix product of the ν_i ν_iᵀ (upper triangles) with all pairs' W, the cross terms
    two (ν W_ab for all pairs, then with ν), the terms in i riding in the second as an extra
    column. Every large product is laid out with a short left and a long right factor, which
    MKL runs several times faster than the transposed shape at these sizes.

    Gradient: with H = G ∘ Q (so F = ΣH), r = H1, c = Hᵀ1, A = I − Λ T (= R⁻ᵀ) and
    s = Λa⁻¹νᵀr + Λb⁻¹νᵀc (= Σ_ij H_ij ζ_ij):
    dF/dm = A s and dF/dS = ½ A N Aᵀ − ½ F (Λ − Λ T Λ) with N = Σ_ij H_ij ζ_ij ζ_ijᵀ
    (from d log k_a(z_i, m) = Λa⁻¹ν_i·dm, dζ = −Λ dm, dT = R⁻¹ dS R⁻ᵀ, d log|R| = tr(R⁻¹ dS Λ))."""
    c = gp.pair_constants
    ia, ib, la, lb, lam = c["ia"], c["ib"], c["la"], c["lb"], c["lam"]
    P, D = la.shape
    M = gp.Z.shape[0]
    eye = torch.eye(D, dtype=DT)
    nu = gp.Z - m                                                       # [M, D]
    L, info = torch.linalg.cholesky_ex(torch.addcmul(eye, S[None], c["DD"]))
    if bool(info.any()):
        raise torch.linalg.LinAlgError("pilco: Λ^½ S Λ^½ + I is not positive definite (S is not a covariance)")
    T = torch.addcmul(c["iDD_eye"], torch.cholesky_inverse(L), c["iDD"], value=-1.0)   # R⁻¹ S  [P, D, D]
    logdetR = 2 * torch.log(torch.diagonal(L, dim1=1, dim2=2)).sum(-1)
    logk = c["logsf2"][:, None] - 0.5 * ((nu * nu) @ c["iL"].T).T       # [E, M]
    iu, ju = c["iu"], c["ju"]
    Phi = nu[:, iu] * nu[:, ju]                                         # upper triangles of ν_i ν_iᵀ  [M, U]
    Tu = T[:, iu, ju]
    Wq = torch.empty(2 * P, Tu.shape[1], dtype=DT)
    torch.mul(Tu, c["LaLa_u"], out=Wq[:P])
    torch.mul(Tu, c["LbLb_u"], out=Wq[P:])
    q = Phi @ Wq.T                                                      # ν_iᵀ W_aa ν_i | ν_jᵀ W_bb ν_j  [M, 2P]
    # W_ab[p, d, e] at [e, d, p]: T moved to [e, d, p] by one transposing copy (T is symmetric, so
    # T[p, e, d] there is T[p, d, e]), contiguous for the batched product below; a product read
    # from the permuted T takes T's strides, and the batched product then copies each matrix.
    Wab = T.view(P, D * D).T.contiguous().view(D, D, P).mul_(c["LaLb_edp"])
    left = torch.empty(D + 1, M, P, dtype=DT)
    torch.bmm(nu.expand(D, M, D), Wab, out=left[:D])                   # ν_iᵀ W_ab at [e, i, p]
    left[D] = logk[ia].T + 0.5 * q[:, :P] - 0.5 * logdetR
    right = torch.cat([nu, torch.ones(M, 1, dtype=DT)], 1)              # [M, D + 1]
    H = (right @ left.reshape(D + 1, M * P)).reshape(M, M, P)           # log Q less its terms in j  [M(j), M(i), P]
    H += (logk[ib].T + 0.5 * q[:, P:])[:, None, :]
    H = torch.exp_(H).mul_(c["G"])
    if not jacobian:
        return H.sum((0, 1))
    Hr = (right.T @ H.reshape(M, M * P)).reshape(D + 1, M, P)          # [νᵀH | r]  [D + 1, M(i), P]
    # Xa[e, d, p] = Σ_ij right_id H_ij right_je: νᵀHν, νᵀr, νᵀc and F in one product
    Xa = torch.bmm(right.T.expand(D + 1, D + 1, M), Hr)                # Xa[e, d, p]
    F = Xa[D, D].clone()
    s = la * Xa[D, :D].T + lb * Xa[:D, D].T                              # Λa⁻¹νᵀr + Λb⁻¹νᵀc  [P, D]
    # A = I − Λ T, formed transposed (I − T Λ, T symmetric): the product with N below and the
    # backward pass's read it contiguous; A itself is the transposed view.
    A = torch.addcmul(eye, T, lam[:, None, :], value=-1.0).transpose(1, 2)
    Jm = (s[:, None, :] @ A.transpose(1, 2))[:, 0]                     # A s as sᵀAᵀ: 4x faster here than one column
    # N = Λa⁻¹ (νᵀ diag(r) ν) Λa⁻¹ + Λb⁻¹ (νᵀ diag(c) ν) Λb⁻¹ + X + Xᵀ with
    # X = Λa⁻¹ νᵀ H ν Λb⁻¹; 2X in place of X + Xᵀ (dF/dS is only ever used symmetrised), laid out
    # [p, d, e] for the batched product below (from another layout it would copy N first).
    Phi2 = (nu[:, :, None] * nu[:, None, :]).reshape(M, D * D)          # [M, D²]
    Rr = (torch.cat([Hr[D], H.sum(1)], 1).T @ Phi2).reshape(2 * P, D, D)   # νᵀ diag(r) ν | νᵀ diag(c) ν
    N = Rr[:P] * c["LaLa"]
    N.addcmul_(Rr[P:], c["LbLb"]).addcmul_(Xa[:D, :D].permute(2, 1, 0), c["LaLb2"])
    # 2 dF/dS = A N Aᵀ − F (Λ − Λ T Λ) = A Y with Y = N Aᵀ − F Λ (A Λ = Λ − Λ T Λ): Y here, the
    # product with A summed over the pairs in the backward pass, as one matrix product.
    Y = torch.bmm(N, A.transpose(1, 2))
    Y.diagonal(dim1=1, dim2=2).sub_(F[:, None] * lam)
    return F, Jm, A, Y


class _PairSums(torch.autograd.Function):
    """:func:`pair_sums` as an autograd node: the Jacobians are formed in the forward pass (when
    a gradient will be wanted) and the backward pass only contracts them with dL/dF."""

    @staticmethod
    def forward(ctx, m, S, gp):
        if ctx.needs_input_grad[0] or ctx.needs_input_grad[1]:
            F, Jm, A, Y = pair_sums(gp, m, S, jacobian=True)
            ctx.save_for_backward(Jm, A, Y)
        else:
            F = pair_sums(gp, m, S)
        return F

    @staticmethod
    def backward(ctx, gF):
        Jm, A, Y = ctx.saved_tensors
        P, D, _ = A.shape
        # (Σ_p g_p A_p Y_p)ᵀ = Σ_p g_p Y_pᵀ A_pᵀ: one product over (p, row), Aᵀ read as stored
        gS = Y.reshape(P * D, D).T @ (A.transpose(1, 2) * gF[:, None, None]).reshape(P * D, D)
        return gF @ Jm, 0.25 * (gS + gS.T), None


# ============================================================================ propagation and cost
@dataclass(frozen=True, eq=False)
class SaturatingCost:
    """``ramp_t Σ_j (1 − exp(−½ d_jᵀ W_j d_j)) + action_weight · ½|u|²`` with ``d_j = x[idx_j] − target_j``.

    From a :class:`~gpskit.costs.StateTargetCost` each point gives ``W = I / w²`` (the original's
    saturating cost of width w); from a :class:`~gpskit.costs.StateQuadraticCost`,
    ``W = Q / w²``."""

    index: list[np.ndarray]
    targets: list[np.ndarray]
    W: list[np.ndarray]
    ramp: np.ndarray
    action_weight: float = 0.0

    def value(self, X: np.ndarray, U: np.ndarray) -> np.ndarray:
        """Per-step cost of trajectories X [..., T, dX], U [..., T, dU]; [..., T]."""
        c = 0.0
        for idx, tgt, W in zip(self.index, self.targets, self.W):
            d = X[..., idx] - tgt
            c = c + 1.0 - np.exp(-0.5 * np.einsum("...i,ij,...j->...", d, W, d))
        return c * self.ramp + 0.5 * self.action_weight * (U ** 2).sum(-1)

    def expected(self, t: int, m: torch.Tensor, S: torch.Tensor) -> torch.Tensor:
        """E[saturating cost at step t] under x ~ N(m, S) (without the action term):
        ``1 − |I + S W|^(-1/2) exp(−½ dᵀ (I + W S)⁻¹ W d)`` per term."""
        total = torch.zeros((), dtype=DT)
        for idx, tgt, W in zip(self.index, self.targets, self.W):
            ii = torch.as_tensor(idx)
            Sp = S[ii][:, ii]
            d = m[ii] - torch.tensor(tgt, dtype=DT)
            Wt = torch.tensor(W, dtype=DT)
            A = torch.eye(len(idx), dtype=DT) + Wt @ Sp
            sol = torch.linalg.solve(A, Wt)
            logdet = torch.linalg.slogdet(A)[1]
            total = total + 1.0 - torch.exp(-0.5 * logdet - 0.5 * d @ sol @ d)
        return total * float(self.ramp[t])


def saturating_cost_for(cost, width: float, action_weight: float = 0.0, T: int | None = None) -> SaturatingCost:
    """The saturating cost on the targets of a task's cost: every point of every StateTargetCost
    and every StateQuadraticCost in it, with the ramp of (the last of) those costs."""
    terms = cost.costs if isinstance(cost, CostSum) else [cost]
    index, targets, Ws, ramp = [], [], [], None
    w2 = float(width) ** 2
    for c in terms:
        if isinstance(c, StateTargetCost):
            points = [(np.asarray(idx), tgt, np.eye(len(idx)) / w2) for idx, tgt in zip(c.points, c.targets)]
        elif isinstance(c, StateQuadraticCost):
            points = [(np.arange(c.dX), c.target, c.Q / w2)]
        else:
            continue
        for idx, tgt, W in points:
            if np.asarray(tgt).ndim != 1:
                raise ValueError("pilco: time-varying targets are not supported by the saturating cost")
            index.append(idx)
            targets.append(np.asarray(tgt, dtype=float))
            Ws.append(W)
        if c.ramp is not None:
            ramp = c.ramp
    if not index:
        raise ValueError("pilco: the task's cost has no StateTargetCost or StateQuadraticCost to build a "
                         "saturating cost from")
    if ramp is None:
        ramp = np.ones(T if T is not None else 1)
    return SaturatingCost(index, targets, Ws, np.asarray(ramp, dtype=float), float(action_weight))


def propagate(gp: GPPosterior, K: torch.Tensor, k: torch.Tensor, Su: torch.Tensor, m0: torch.Tensor,
              S0: torch.Tensor, cost: SaturatingCost, return_path: bool = False, match=None):
    """Expected cost Σ_t E[c_t] of the linear policy (K [T, dU, dX], k [T, dU], noise Su [T, dU, dU])
    under the GP model from x_0 ~ N(m0, S0); with ``return_path`` also the state means and
    covariances [T, dX], [T, dX, dX]; ``match``: as for :func:`moment_match`."""
    T, dU, dX = K.shape
    m, S = m0, S0
    total = torch.zeros((), dtype=DT)
    means, covs = [], []
    for t in range(T):
        total = total + cost.expected(t, m, S)
        mu_u = K[t] @ m + k[t]
        SKt = S @ K[t].T
        Suu = K[t] @ SKt + Su[t]
        if cost.action_weight:
            total = total + 0.5 * cost.action_weight * ((mu_u ** 2).sum() + torch.trace(Suu))
        if return_path:
            means.append(m)
            covs.append(S)
        if t == T - 1:
            break
        mz = torch.cat([m, mu_u])
        Sz = torch.cat([torch.cat([S, SKt], 1), torch.cat([SKt.T, Suu], 1)], 0)
        Md, Sd, Cd = moment_match(gp, mz, Sz, match)
        Cx = Cd[:dX]
        m = m + Md
        S = S + Sd + Cx + Cx.T
        S = 0.5 * (S + S.T)
    return (total, torch.stack(means), torch.stack(covs)) if return_path else total


def optimise_policy(gp: GPPosterior, controller: LinearGaussianController, x0_mean: np.ndarray,
                    x0_covar: np.ndarray, cost: SaturatingCost, iterations: int):
    """L-BFGS on (K, k) of the expected cost; returns (K, k, cost before, cost after).

    The cost before is L-BFGS's first evaluation (at the starting (K, k)), not a propagation of
    its own; only where that evaluation fails is it propagated again without the gradient."""
    K = torch.tensor(controller.K, dtype=DT, requires_grad=True)
    k = torch.tensor(controller.k, dtype=DT, requires_grad=True)
    Su = torch.tensor(controller.covar, dtype=DT)
    m0 = torch.tensor(x0_mean, dtype=DT)
    S0 = torch.tensor(x0_covar, dtype=DT)
    first: list[float] = []                                             # the cost before
    best = [np.inf, controller.K.copy(), controller.k.copy()]
    opt = torch.optim.LBFGS([K, k], lr=1.0, max_iter=iterations, line_search_fn="strong_wolfe",
                            tolerance_grad=1e-7, tolerance_change=1e-10, history_size=20)

    def closure():
        opt.zero_grad()
        loss = propagate(gp, K, k, Su, m0, S0, cost)
        v = float(loss.detach())
        if not first:
            first.append(v)
            best[0] = v
        if not torch.isfinite(loss):
            raise FloatingPointError("non-finite expected cost")
        loss.backward()
        if v < best[0]:
            best[:] = [v, K.detach().numpy().copy(), k.detach().numpy().copy()]
        return loss

    # Keep the best parameters evaluated so far.
    with contextlib.suppress(FloatingPointError, torch.linalg.LinAlgError, RuntimeError):
        opt.step(closure)
    if not first:                                                       # the first propagation raised
        with torch.no_grad():
            first.append(float(propagate(gp, K, k, Su, m0, S0, cost)))
        best[0] = first[0]
    return best[1], best[2], first[0], best[0]


def fit_model(X: np.ndarray, U: np.ndarray, newest: int, config: PILCOConfig, rng: np.random.Generator,
              init: GPHyper | None) -> tuple[GPPosterior, GPHyper, float]:
    """Fit the GP dynamics to all rollouts of a condition (the last ``newest`` are this batch)."""
    Zin, Y = transitions(X, U)
    std = Standardizer.fit(Zin, Y)
    Zn = (Zin - std.in_mean) / std.in_std
    Yn = (Y - std.out_mean) / std.out_std
    n = Zn.shape[0]
    n_new = newest * (X.shape[1] - 1)
    sub = rng.choice(n, size=min(config.hyp_points, n), replace=False)
    hyp, nle = fit_hyperparameters(Zn[sub], Yn[sub], init, config.hyp_iterations) \
        if config.hyp_iterations > 0 or init is None else (init, float("nan"))
    if n > config.max_data:
        old = n - n_new
        keep_new = np.arange(old, n)[-config.max_data:]
        k_old = max(0, config.max_data - len(keep_new))
        keep = np.sort(np.concatenate([rng.choice(old, size=min(k_old, old), replace=False), keep_new]))
        Zn, Yn = Zn[keep], Yn[keep]
    return posterior(Zn, Yn, hyp, std, config.inducing, rng), hyp, nle


