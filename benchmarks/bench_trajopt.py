"""Timing of the trajectory optimiser at the paper's 3D peg sizes (T=100, dX=26, dU=7).

Problems are realistic rather than random: dynamics fitted (with the GMM prior) to rollouts of
a stable synthetic system, the peg task's cost (l2 + log on two 3-d points, action cost, x10 at
the last step) expanded around those rollouts, and the sampling controller as the previous
controller. Reported: one max-entropy backward pass, one forward pass, and a full
KL-constrained update (the eta search included, started from eta=1 and from a warm eta).
Targets (issue 2): backward <= 1.5 ms, full update <= 20 ms.

    python benchmarks/bench_trajopt.py [--repeats 30] [--N 5 10 20]     (GPSKIT_THREADS: BLAS threads, 1)
"""

from __future__ import annotations

import argparse
import os
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(__file__))
from bench_dynamics import synthetic_batch, timeit  # noqa: E402

from gpskit import LinearGaussianController
from gpskit.costs import ActionCost, StateTargetCost, quadratic_expansion, time_ramp
from gpskit.dynamics import GMMPrior, fit_dynamics
from gpskit.trajopt import forward_pass, kl_augmented_cost, kl_constrained_update, lqr_backward


def problem(N: int, T: int = 100, dX: int = 26, dU: int = 7):
    X, U = synthetic_batch(N, T, dX, dU, seed=3)
    prior = GMMPrior()
    prior.update(*synthetic_batch(20, T, dX, dU, seed=4))
    dyn = fit_dynamics(X, U, prior=prior)
    cost = ActionCost(1e-3) + StateTargetCost(
        [np.arange(14, 17), np.arange(17, 20)], [np.zeros(3), np.array([0, 0, 0.2])],
        w_l2=10.0, w_log=1.0, alpha=1e-5, ramp=time_ramp("constant", T, 10.0))
    qc = quadratic_expansion(cost, X, U)
    # The sampling controller: a least-squares linear fit of U on X per step, with 0.1 variance.
    Xa = np.concatenate([X, np.ones(X.shape[:2] + (1,))], axis=2)
    G = np.stack([np.linalg.lstsq(Xa[:, t], U[:, t], rcond=None)[0].T for t in range(T)])
    prev = LinearGaussianController(G[:, :, :-1], G[:, :, -1], np.tile(0.1 * np.eye(dU), (T, 1, 1)))
    return dyn, qc, prev


def run(repeats: int, Ns) -> list[tuple[str, float, float, str]]:
    rows = []
    for N in Ns:
        dyn, qc, prev = problem(N)
        T = dyn.T
        first = kl_constrained_update(dyn, qc, prev, 0.2 * T)
        aug = kl_augmented_cost(qc, prev, first.eta)
        ctrl = lqr_backward(dyn, aug)
        med, lo = timeit(lambda: lqr_backward(dyn, aug), repeats)
        rows.append((f"lqr_backward (N={N})", med, lo, ""))
        med, lo = timeit(lambda: forward_pass(ctrl, dyn), repeats)
        rows.append((f"forward_pass (N={N})", med, lo, ""))
        med, lo = timeit(lambda: kl_constrained_update(dyn, qc, prev, 0.2 * T), repeats)
        rows.append((f"kl_constrained_update, eta0=1 (N={N})", med, lo,
                     f"{first.evaluations} evaluations, eta {first.eta:.3g}, KL {first.kl:.3g}/{0.2 * T:.3g}"))
        warm = kl_constrained_update(dyn, qc, prev, 0.2 * T, eta0=first.eta * 1.5)
        med, lo = timeit(lambda: kl_constrained_update(dyn, qc, prev, 0.2 * T, eta0=first.eta * 1.5), repeats)
        rows.append((f"kl_constrained_update, warm eta0 (N={N})", med, lo, f"{warm.evaluations} evaluations"))
    return rows


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=30)
    ap.add_argument("--N", type=int, nargs="+", default=[5, 10, 20])
    args = ap.parse_args(argv)
    print(f"{'measurement':48s} {'median ms':>10s} {'min ms':>8s}  notes")
    for name, med, lo, note in run(args.repeats, args.N):
        print(f"{name:48s} {med:10.2f} {lo:8.2f}  {note}")


if __name__ == "__main__":
    from gpskit.threads import set_threads, threads_from_env

    set_threads(threads_from_env())     # one BLAS thread unless GPSKIT_THREADS says otherwise
    main()
