"""Supervised training of a :class:`GaussianPolicy` on linear-Gaussian teachers: minimising
``Σ_i w_i KL(pi(u | o_i) ‖ N(m_i, C_i))`` is precision-weighted least squares for the mean (Adam on
minibatches from a seeded generator) and ``Sigma = (Σ_i w_i C_i⁻¹ / Σ_i w_i)⁻¹`` in closed form
(docs/gps.md, "The policy step")."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from gpskit._checks import as_array, check_float, check_integer
from gpskit.policies.gaussian import DTYPE, GaussianPolicy, PolicyError


@dataclass(frozen=True)
class FitResult:
    """loss_before / loss_after: mean weighted Mahalanobis term ``w (mu − m)ᵀ P (mu − m)`` over
    the points (weights normalised to mean 1) before and after training; steps: Adam steps."""

    loss_before: float
    loss_after: float
    steps: int


def _check(policy: GaussianPolicy, O, U, P, w):
    O = np.asarray(O, dtype=np.float64).reshape(-1, policy.dO)
    M = O.shape[0]
    U = np.asarray(U, dtype=np.float64).reshape(-1, policy.dU)
    P = np.asarray(P, dtype=np.float64).reshape(-1, policy.dU, policy.dU)
    if U.shape[0] != M or P.shape[0] != M:
        raise PolicyError(f"fit: expected as many target actions and precisions as observations ({M}), "
                          f"got {U.shape[0]} and {P.shape[0]}")
    w = np.ones(M) if w is None else np.asarray(w, dtype=np.float64).reshape(-1)
    if w.shape != (M,) or np.any(w < 0) or not w.sum() > 0:
        raise PolicyError(f"fit: expected {M} non-negative weights with a positive sum")
    for name, a in (("observations", O), ("targets", U), ("precisions", P), ("weights", w)):
        if not np.all(np.isfinite(a)):
            raise PolicyError(f"fit: {name} contain NaN or inf")
    return O, U, P, w / w.mean()


def weighted_loss(policy: GaussianPolicy, O, U, P, w=None) -> float:
    """Mean of ``w_i (mu(o_i) − m_i)ᵀ P_i (mu(o_i) − m_i)`` (weights normalised to mean 1)."""
    O, U, P, w = _check(policy, O, U, P, w)
    d = policy.mean(O) - U
    return float(np.mean(w * np.einsum("mi,mij,mj->m", d, P, d)))


def fit_policy(policy: GaussianPolicy, O, U, P, w=None, *, epochs: int = 100, batch_size: int = 256,
               lr: float = 1e-3, weight_decay: float = 0.0, seed: int = 0) -> FitResult:
    """Train ``policy`` in place on observations O [M, dO], teacher means U [M, dU], precisions
    P [M, dU, dU] and weights w [M] (default 1), first setting its normalisation from the data.
    Adam starts afresh on every call, so checkpoints need no optimiser state."""
    O, U, P, w = _check(policy, O, U, P, w)
    for name, v, lo in (("epochs", epochs, 0), ("batch_size", batch_size, 1)):
        check_integer(name, v, lo)
    policy.set_normalization(O, U)
    M = O.shape[0]
    # Scale the loss to O(1) by the mean precision so that Adam's step size means the same thing
    # whatever the teachers' noise level (this does not change the minimiser).
    scale = float(np.mean(w * np.trace(P, axis1=1, axis2=2)) / policy.dU)
    tO, tU, tP, tw = (torch.from_numpy(a) for a in (O, U, P / scale, w))
    before = weighted_loss(policy, O, U, P, w)
    gen = torch.Generator().manual_seed(int(seed) % (2**63))
    opt = _Adam(list(policy.net.parameters()), lr=lr, weight_decay=weight_decay)
    steps = 0
    policy.train()
    for _ in range(int(epochs)):
        order = torch.randperm(M, generator=gen)
        for start in range(0, M, batch_size):
            idx = order[start:start + batch_size]
            d = policy(tO[idx]) - tU[idx]
            loss = (tw[idx] * torch.einsum("mi,mij,mj->m", d, tP[idx], d)).mean()
            opt.step(torch.autograd.grad(loss, opt.params))
            steps += 1
    policy.eval()
    policy.set_covariance(np.linalg.inv(np.einsum("m,mij->ij", w, P) / w.sum()))
    return FitResult(before, weighted_loss(policy, O, U, P, w), steps)


class _Adam:
    """Adam (Kingma & Ba 2015) with L2 weight decay added to the gradient, on a list of tensors
    (``torch.optim.Adam`` imports torch's compiler stack on first use: seconds per process)."""

    def __init__(self, params, lr: float, weight_decay: float = 0.0, betas=(0.9, 0.999), eps: float = 1e-8):
        self.params, self.lr, self.wd, self.betas, self.eps = params, float(lr), float(weight_decay), betas, eps
        self.m = [torch.zeros_like(p) for p in params]
        self.v = [torch.zeros_like(p) for p in params]
        self.t = 0

    @torch.no_grad()
    def step(self, grads) -> None:
        b1, b2 = self.betas
        self.t += 1
        c1, c2 = 1 - b1 ** self.t, 1 - b2 ** self.t
        for p, g, m, v in zip(self.params, grads, self.m, self.v):
            if self.wd:
                g = g + self.wd * p
            m.mul_(b1).add_(g, alpha=1 - b1)
            v.mul_(b2).addcmul_(g, g, value=1 - b2)
            p.addcdiv_(m, (v / c2).sqrt_().add_(self.eps), value=-self.lr / c1)


def perturbed_states(X, index, copies: int, scale: float, rng: np.random.Generator) -> np.ndarray:
    """X [N, T, dX] followed by ``copies`` perturbed copies of it, [(1 + copies) N, T, dX]: only the
    entries ``index`` move (the observed ones: those the policy cannot see must not move the teacher's
    label), each by ``scale`` times its spread over the rollouts at that step (docs/gps.md, ``augment``)."""
    X = as_array("X", X, 3)
    check_integer("copies", copies, 0)
    check_float("scale", scale, 0.0, strict=True)
    mask = np.zeros(X.shape[-1])
    mask[np.asarray(index, dtype=int)] = 1.0
    spread = X.std(axis=0) * mask * scale                      # [T, dX]
    noise = rng.standard_normal((int(copies),) + X.shape) * spread
    return np.concatenate([X[None], X[None] + noise]).reshape(-1, *X.shape[1:])


def teacher_targets(K, k, covar, X):
    """Teacher means and precisions at states X [N, T, dX] of a controller K [T, dU, dX], k [T, dU],
    covar [T, dU, dU]: returns means [N, T, dU] and precisions [N, T, dU, dU] (broadcast)."""
    X = np.asarray(X, dtype=np.float64)
    m = np.einsum("tux,ntx->ntu", K, X) + k
    inv = np.linalg.inv(covar)
    inv = 0.5 * (inv + np.swapaxes(inv, 1, 2))
    return m, np.broadcast_to(inv, X.shape[:1] + inv.shape)


__all__ = ["FitResult", "fit_policy", "weighted_loss", "teacher_targets", "perturbed_states", "DTYPE"]
