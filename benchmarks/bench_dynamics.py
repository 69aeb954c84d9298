"""Timing of the dynamics layer: fit_dynamics with a GMM prior, and EM iterations of the mixture.

Synthetic data: a random stable time-varying linear system driven by a noisy linear controller
(T=100, dX=26, dU=7 by default, the sizes of a 7-DoF arm task). Targets: fit_dynamics with the
prior <= 10 ms, one EM iteration on the 20*99 points (D=59, K=8) <= 3 ms.

    python benchmarks/bench_dynamics.py [--repeats 50] [--T 100] [--dX 26] [--dU 7]   (GPSKIT_THREADS: BLAS threads, 1)
"""

from __future__ import annotations

import argparse
import time
from typing import Callable

import numpy as np

from gpskit.dynamics import GMMPrior, fit_dynamics, gmm as gmm_module


def synthetic_batch(n: int, T: int, dX: int, dU: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Rollouts of a fixed random stable system (seed 0) with exploration noise from ``seed``."""
    sys_rng = np.random.default_rng(0)
    A = 0.95 * np.eye(dX) + 0.1 * sys_rng.normal(size=(T, dX, dX)) / np.sqrt(dX)
    B = 0.3 * sys_rng.normal(size=(T, dX, dU)) / np.sqrt(dU)
    K = -0.2 * sys_rng.normal(size=(T, dU, dX)) / np.sqrt(dX)
    k = 0.5 * sys_rng.normal(size=(T, dU))
    rng = np.random.default_rng(seed)
    X = np.empty((n, T, dX))
    U = np.empty((n, T, dU))
    X[:, 0] = 0.1 * rng.normal(size=(n, dX))
    for t in range(T):
        U[:, t] = X[:, t] @ K[t].T + k[t] + 0.3 * rng.normal(size=(n, dU))
        if t < T - 1:
            X[:, t + 1] = X[:, t] @ A[t].T + U[:, t] @ B[t].T + 0.01 * rng.normal(size=(n, dX))
    return X, U


def timeit(fn: Callable[[], object], repeats: int) -> tuple[float, float]:
    """(median, min) wall time in ms over ``repeats`` calls, after one warm-up call."""
    fn()
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return 1e3 * float(np.median(times)), 1e3 * float(np.min(times))


def run(repeats: int = 50, T: int = 100, dX: int = 26, dU: int = 7,
        Ns: tuple[int, ...] = (5, 10, 20)) -> dict[str, tuple[float, float]]:
    """Run every measurement; returns {name: (median ms, min ms)}."""
    results: dict[str, tuple[float, float]] = {}
    Xp, Up = synthetic_batch(20, T, dX, dU, seed=1)
    prior = GMMPrior()
    cold = lambda: GMMPrior().update(Xp, Up)
    results["GMMPrior.update (20 traj, cold)"] = timeit(cold, max(3, repeats // 10))
    prior.update(Xp, Up)
    X, U = synthetic_batch(max(Ns), T, dX, dU, seed=2)
    for N in Ns:
        with_prior = lambda: fit_dynamics(X[:N], U[:N], prior=prior)
        results[f"fit_dynamics N={N}, prior"] = timeit(with_prior, repeats)
        results[f"fit_dynamics N={N}, no prior"] = timeit(lambda: fit_dynamics(X[:N], U[:N]), repeats)

    gmm = prior.gmm
    points = prior._buffer.reshape(-1, prior._buffer.shape[2])
    K = gmm.n_components
    one = lambda: gmm.fit(points, n_components=K, max_iter=1, tol=0.0)
    many = lambda: gmm.fit(points, n_components=K, max_iter=21, tol=0.0)
    label = f"EM on {points.shape[0]} pts, D={points.shape[1]}, K={K}"
    results[f"{label}: fit(max_iter=1)"] = timeit(one, repeats)
    t1, t21 = timeit(one, repeats), timeit(many, max(5, repeats // 5))
    results[f"{label}: per iteration"] = ((t21[0] - t1[0]) / 20, (t21[1] - t1[1]) / 20)
    active = float((gmm.responsibilities(points) > gmm_module._SKIP).mean())
    saved = gmm_module._SKIP
    try:
        gmm_module._SKIP = -1.0                   # every responsibility counts: dense M-step
        t1, t21 = timeit(one, repeats), timeit(many, max(5, repeats // 5))
    finally:
        gmm_module._SKIP = saved
    results[f"{label}: per iteration, dense M-step"] = ((t21[0] - t1[0]) / 20, (t21[1] - t1[1]) / 20)
    results["(fraction of responsibilities > 1e-15)"] = (active, active)
    return results


def main(argv=None) -> dict[str, tuple[float, float]]:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=50)
    parser.add_argument("--T", type=int, default=100)
    parser.add_argument("--dX", type=int, default=26)
    parser.add_argument("--dU", type=int, default=7)
    args = parser.parse_args(argv)
    results = run(args.repeats, args.T, args.dX, args.dU)
    width = max(map(len, results))
    print(f"{'measurement':<{width}}  {'median ms':>10}  {'min ms':>8}")
    for name, (med, lo) in results.items():
        print(f"{name:<{width}}  {med:10.3f}  {lo:8.3f}")
    return results


if __name__ == "__main__":
    from gpskit.threads import set_threads, threads_from_env

    set_threads(threads_from_env())     # one BLAS thread unless GPSKIT_THREADS says otherwise
    main()
