"""What float32 would do to PILCO's pair sums (issue 18): their gradient in S with its large
products in float32, against the float64 one :func:`gpskit.algorithms.pilco.gp.pair_sums` forms.

The exponents of the pair sums stay in float64 here (in float32 they put the sums 2.3 % off on the
peg3d GP, docs/notes/2026-12-19-pilco-speed.md); what is tried in float32 is the Jacobian's part
that only reads H = G ∘ Q: [νᵀH | r], X = νᵀHν, νᵀ diag(r) ν, νᵀ diag(c) ν and the product N Aᵀ,
with F, r, c and dF/dm kept in float64. For each GP it prints:

* the cancellation of the sums, Σ_ij |H_ab,ij| / max_ab |F_ab|;
* the largest difference of dF/dS (symmetrised) between the two, relative to its largest entry,
  over the moment-matching inputs of one propagation (the task, default peg3d: its initial
  controller from its rollouts' start, as ``bench_pilco.py``; toy: the inputs of ``test_pilco.py``);
* the whole propagation's expected cost and its gradient in (K, k) with the float32 Jacobian, as
  the relative difference from the float64 one (the task and the linear toy of the tests);
* the time per call (the task's sizes, one thread) of the Jacobian formed from H as here, in float64
  and in float32, and of :func:`pair_sums` itself without and with its Jacobian.

    python benchmarks/bench_pilco_float32.py [--task peg3d] [--rollouts 5]
"""

from __future__ import annotations

import argparse
import pathlib
import sys
import time

import numpy as np


def forward_parts(G, gp, m, S):
    """H = G ∘ Q and the (T, ν) of :func:`pair_sums`'s forward pass (the same operations)."""
    import torch

    c = gp.pair_constants
    ia, ib, la = c["ia"], c["ib"], c["la"]
    P, D = la.shape
    M = gp.Z.shape[0]
    eye = torch.eye(D, dtype=G.DT)
    nu = gp.Z - m
    L = torch.linalg.cholesky(torch.addcmul(eye, S[None], c["DD"]))
    T = torch.addcmul(c["iDD_eye"], torch.cholesky_inverse(L), c["iDD"], value=-1.0)
    logdetR = 2 * torch.log(torch.diagonal(L, dim1=1, dim2=2)).sum(-1)
    logk = c["logsf2"][:, None] - 0.5 * ((nu * nu) @ c["iL"].T).T
    Phi = nu[:, c["iu"]] * nu[:, c["ju"]]
    Tu = T[:, c["iu"], c["ju"]]
    q = Phi @ torch.cat([Tu * c["LaLa_u"], Tu * c["LbLb_u"]]).T
    Wab = T.permute(2, 1, 0) * c["LaLb_edp"]
    left = torch.empty(D + 1, M, P, dtype=G.DT)
    torch.bmm(nu.expand(D, M, D), Wab, out=left[:D])
    left[D] = logk[ia].T + 0.5 * q[:, :P] - 0.5 * logdetR
    right = torch.cat([nu, torch.ones(M, 1, dtype=G.DT)], 1)
    H = (right @ left.reshape(D + 1, M * P)).reshape(M, M, P)
    H += (logk[ib].T + 0.5 * q[:, P:])[:, None, :]
    return torch.exp_(H).mul_(c["G"]), T, nu


def jacobian_from_h(gp, H, T, nu, dtype):
    """(F, dF/dm, A, Y) from H, with the products that only read H in ``dtype``."""
    import torch

    c = gp.pair_constants
    la, lb, lam = c["la"], c["lb"], c["lam"]
    P, D = la.shape
    M = nu.shape[0]
    F, r, cc = H.sum((0, 1)), H.sum(0), H.sum(1)
    s = la * (nu.T @ r).T + lb * (nu.T @ cc).T
    A = torch.addcmul(torch.eye(D, dtype=H.dtype), T, lam[:, None, :], value=-1.0).transpose(1, 2)
    Jm = (A @ s[:, :, None])[..., 0]
    Hl, nul = H.to(dtype), nu.to(dtype)
    Hr = (nul.T @ Hl.reshape(M, M * P)).reshape(D, M, P)
    X = torch.bmm(nul.T.expand(D, D, M), Hr)                            # X[e, d, p] = (νᵀ H ν)[d, e]
    Phi2 = (nul[:, :, None] * nul[:, None, :]).reshape(M, D * D)
    Rr = (torch.cat([r, cc], 1).to(dtype).T @ Phi2).reshape(2 * P, D, D)
    N = Rr[:P] * c["LaLa"].to(dtype)
    N.addcmul_(Rr[P:], c["LbLb"].to(dtype)).addcmul_(X.permute(2, 1, 0), c["LaLb2"].to(dtype))
    Y = torch.bmm(N, A.transpose(1, 2).to(dtype)).to(H.dtype)
    Y.diagonal(dim1=1, dim2=2).sub_(F[:, None] * lam)
    return F, Jm, A, Y


def dF_dS(A, Y):
    Z = A @ Y
    return 0.5 * (Z + Z.transpose(1, 2))


def per_call(G, gp, inputs, label):
    """Cancellation and the float32 dF/dS's largest relative difference over ``inputs``."""
    import torch

    worst, cancel = 0.0, 0.0
    for m, S in inputs:
        H, T, nu = forward_parts(G, gp, m, S)
        ref = G.pair_sums(gp, m, S, jacobian=True)
        f64 = jacobian_from_h(gp, H, T, nu, torch.float64)
        assert torch.allclose(dF_dS(f64[2], f64[3]), dF_dS(ref[2], ref[3]), rtol=0,
                              atol=1e-8 * float(dF_dS(ref[2], ref[3]).abs().max()))
        f32 = jacobian_from_h(gp, H, T, nu, torch.float32)
        g64, g32 = dF_dS(f64[2], f64[3]), dF_dS(f32[2], f32[3])
        worst = max(worst, float((g32 - g64).abs().max() / g64.abs().max()))
        cancel = max(cancel, float(H.abs().sum((0, 1)).max() / ref[0].abs().max()))
    print(f"{label}: cancellation Σ|H|/max|F| up to {cancel:.1e}; float32 dF/dS off by up to "
          f"{worst:.1e} of its largest entry ({len(inputs)} inputs)")


def propagation(G, gp, K0, k0, Su, m0, S0, sat, label):
    """The whole propagation's cost and gradient with the float32 Jacobian against float64."""
    import torch

    plain = G.pair_sums

    def low(gp_, m, S, jacobian=False):
        if not jacobian:
            return plain(gp_, m, S)
        H, T, nu = forward_parts(G, gp_, m, S)
        return jacobian_from_h(gp_, H, T, nu, torch.float32)

    out = []
    for f in (plain, low):
        G.pair_sums = f
        try:
            K, k = (torch.tensor(a, requires_grad=True) for a in (K0, k0))
            total = G.propagate(gp, K, k, Su, m0, S0, sat)
            total.backward()
            out.append((float(total.detach()), np.concatenate([K.grad.numpy().ravel(), k.grad.numpy().ravel()])))
        finally:
            G.pair_sums = plain
    (c64, g64), (c32, g32) = out
    print(f"{label}: whole propagation with the float32 Jacobian: cost off by {abs(c32 - c64) / abs(c64):.1e}, "
          f"gradient in (K, k) off by {np.abs(g32 - g64).max() / np.abs(g64).max():.1e} of its largest entry")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--task", default="peg3d")
    p.add_argument("--rollouts", type=int, default=5, help="rollouts of the initial controller (5)")
    args = p.parse_args(argv)

    from gpskit.threads import set_threads

    set_threads(1)
    import torch

    import gpskit.algorithms.pilco.gp as G
    from gpskit.algorithms.pilco import PILCOConfig

    sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
    sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1] / "tests"))
    from bench_pilco import setup

    # the task's GP of the first iteration, the inputs of one propagation
    cfg = PILCOConfig(cost_width=0.5, inducing=50)
    task, ctrl, batch = setup(args.task, args.rollouts)
    X, U = batch.X, batch.U
    gp, _, _ = G.fit_model(X, U, batch.N, cfg, np.random.default_rng(0), None)
    sat = G.saturating_cost_for(task.cost_for(0), cfg.cost_width, cfg.action_weight, T=X.shape[1])
    dX = X.shape[2]
    m0 = torch.tensor(X[:, 0].mean(axis=0))
    S0 = torch.tensor(np.cov(X[:, 0].T, bias=True).reshape(dX, dX) + 1e-8 * np.eye(dX))
    Su = torch.tensor(ctrl.covar)
    inputs, plain_mm = [], G.moment_match

    def record(gp_, m, S, match=None):
        s = gp_.std
        in_std = torch.as_tensor(s.in_std)
        inputs.append(((m - torch.as_tensor(s.in_mean)) / in_std, S / (in_std[:, None] * in_std[None, :])))
        return plain_mm(gp_, m, S, match)

    G.moment_match = record
    try:
        with torch.no_grad():
            G.propagate(gp, torch.tensor(ctrl.K), torch.tensor(ctrl.k), Su, m0, S0, sat)
    finally:
        G.moment_match = plain_mm
    inputs = [(m.detach(), S.detach()) for m, S in inputs]
    per_call(G, gp, inputs[::10], f"{args.task} GP")
    propagation(G, gp, ctrl.K, ctrl.k, Su, m0, S0, sat, args.task)

    # timing of the Jacobian's products at the task's sizes
    m, S = inputs[len(inputs) // 2]
    H, T, nu = forward_parts(G, gp, m, S)
    for dtype in (torch.float64, torch.float32):
        ts = []
        for _ in range(20):
            t = time.perf_counter()
            jacobian_from_h(gp, H, T, nu, dtype)
            ts.append(time.perf_counter() - t)
        print(f"Jacobian from H, products in {dtype}: {1e3 * min(ts):.2f} ms per call (min of 20)")
    for jac in (False, True):
        ts = []
        for _ in range(20):
            t = time.perf_counter()
            G.pair_sums(gp, m, S, jacobian=jac)
            ts.append(time.perf_counter() - t)
        print(f"pair_sums (float64) {'with' if jac else 'without'} its Jacobian: {1e3 * min(ts):.2f} ms per call")

    # the toy GPs of tests/test_pilco.py (fitted to noise 0.01) and the linear toy's propagation
    rng = np.random.default_rng(0)
    Z = rng.uniform(-2, 2, (200, 3))
    Y = np.stack([np.sin(Z[:, 0]) + 0.5 * Z[:, 1] * Z[:, 2], np.cos(Z[:, 1]) * Z[:, 0]], axis=1)
    Y = Y + 0.01 * rng.standard_normal((200, 2))
    std = G.Standardizer.fit(Z, Y)
    Zn, Yn = (Z - std.in_mean) / std.in_std, (Y - std.out_mean) / std.out_std
    hyp, _ = G.fit_hyperparameters(Zn, Yn, None, iterations=60)
    for inducing in (1000, 50):
        tgp = G.posterior(Zn, Yn, hyp, std, inducing, np.random.default_rng(2))
        r = np.random.default_rng(4)
        A = r.standard_normal((3, 3))
        toy_inputs = [(torch.tensor(tgp.Z.numpy().mean(0) + 0.3 * r.standard_normal(3)), torch.tensor(Sx))
                      for Sx in (0.1 * A @ A.T / 3 + 0.01 * np.eye(3), 1e-8 * np.eye(3) + 1e-3 * np.outer(A[0], A[0]))]
        per_call(G, tgp, toy_inputs, f"toy GP ({'full' if inducing > 200 else 'sparse, 50'})")

    from lq_toy import LinearToy

    from gpskit.sampling import Sampler

    toy = LinearToy()
    tctrl = toy.initial_controller(var=0.2)
    tb = Sampler(LinearToy).sample(tctrl, 0, range(10))
    tgp, _, _ = G.fit_model(tb.X, tb.U, 10, PILCOConfig(hyp_points=190, hyp_iterations=40),
                            np.random.default_rng(0), None)
    propagation(G, tgp, tctrl.K, tctrl.k, torch.tensor(tctrl.covar), torch.tensor(toy.start),
                1e-8 * torch.eye(4, dtype=torch.float64), G.saturating_cost_for(toy.cost, 0.5, T=toy.T), "linear toy")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
