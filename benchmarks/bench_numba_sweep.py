"""Would a compiled loop earn its place? The max-entropy LQR backward sweep in numba against
gpskit's numpy sweep (:func:`gpskit.trajopt.lqr.backward_sweep`), at the 3D peg sizes.

numba is not a gpskit dependency; this script measures what it would buy, so that the choice
is made on a measurement. Install it beside the project's environment, e.g.::

    python -m pip install --target /tmp/nbpkgs numba && rm -rf /tmp/nbpkgs/numpy*
    PYTHONPATH=/tmp/nbpkgs python benchmarks/bench_numba_sweep.py [--repeats 300]

The numba sweep does the same arithmetic per step (one F̄ᵀV̄F̄ through BLAS, a Cholesky factor of
Q_uu and two triangular solves for [Q_uu⁻¹ | Q_uu⁻¹ Q̄_u,z], the value update); its rounding is
not numpy's, so the script reports the largest relative difference of the gains and covariances
next to the times (median and min of interleaved calls, one BLAS thread).
"""

from __future__ import annotations

import argparse
import time

import numpy as np


def numba_sweep():
    import numba

    @numba.njit(cache=False)
    def sweep(halfFT, F, C, dU):
        T = C.shape[0]
        dZh = C.shape[1]
        dXh = dZh - dU
        gains = np.empty((T, dU, dXh))
        covar = np.empty((T, dU, dU))
        Vs = np.zeros((dXh, dXh))
        Q = np.empty((dZh, dZh))
        L = np.empty((dU, dU))
        R = np.empty((dU, dZh))
        for t in range(T - 1, -1, -1):
            if t < T - 1:
                FTV = np.dot(halfFT[t], Vs)
                Q[:, :] = np.dot(FTV, F[t])
                Q += C[t]
            else:
                Q[:, :] = C[t]
            # Cholesky of Q_uu (lower), in place in L.
            for j in range(dU):
                s = Q[j, j]
                for k in range(j):
                    s -= L[j, k] * L[j, k]
                if s <= 0.0:
                    return gains, covar, Vs, t
                L[j, j] = np.sqrt(s)
                for i in range(j + 1, dU):
                    s = Q[i, j]
                    for k in range(j):
                        s -= L[i, k] * L[j, k]
                    L[i, j] = s / L[j, j]
            # R = Q_uu⁻¹ [I | Q_u,z] by L y = b, Lᵀ x = y, column by column.
            for c in range(dZh):
                for i in range(dU):
                    s = (1.0 if i == c else 0.0) if c < dU else Q[i, c]
                    for k in range(i):
                        s -= L[i, k] * R[k, c]
                    R[i, c] = s / L[i, i]
                for i in range(dU - 1, -1, -1):
                    s = R[i, c]
                    for k in range(i + 1, dU):
                        s -= L[k, i] * R[k, c]
                    R[i, c] = s / L[i, i]
            Xz = np.ascontiguousarray(R[:, dU:])
            Qzu = np.ascontiguousarray(Q[dU:, :dU])
            W = Q[dU:, dU:] - np.dot(Qzu, Xz)
            Vs = W + W.T
            for i in range(dU):
                for j in range(dU):
                    covar[t, i, j] = 0.5 * (R[i, j] + R[j, i])
                for j in range(dXh):
                    gains[t, i, j] = -Xz[i, j]
        return gains, covar, Vs, -1

    return sweep


def peg3d_problem(seed: int = 0, T: int = 100, dX: int = 26, dU: int = 7):
    """A random stable time-varying linear system and a positive-definite quadratic cost of the
    3D peg's sizes, in homogeneous form."""
    from gpskit.trajopt.lqr import homogeneous_cost, homogeneous_dynamics

    rng = np.random.default_rng(seed)
    dZ = dX + dU
    Fm = np.concatenate([np.eye(dX) + 0.05 * rng.standard_normal((T - 1, dX, dX)),
                         0.1 * rng.standard_normal((T - 1, dX, dU))], axis=2)
    fv = 0.01 * rng.standard_normal((T - 1, dX))
    A = rng.standard_normal((T, dZ, dZ))
    Cm = A @ np.swapaxes(A, 1, 2) / dZ + np.eye(dZ)
    cv = rng.standard_normal((T, dZ))
    return homogeneous_dynamics(Fm, fv), homogeneous_cost(Cm, cv, np.zeros(T), dX), dU


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--repeats", type=int, default=300)
    args = p.parse_args(argv)
    from gpskit.threads import set_threads

    set_threads(1)
    from gpskit.trajopt.lqr import backward_sweep

    F, C, dU = peg3d_problem()

    def ours():
        return backward_sweep(F, C, dU)

    fns = {"numpy (gpskit)": ours}
    head = f"T = {C.shape[0]}, dX = {F.shape[1] - 1}, dU = {dU}"
    try:
        sweep = numba_sweep()
    except ImportError:
        print(f"{head}; numba is not installed, so only gpskit's sweep is timed (see this script's docstring)")
    else:
        def compiled():
            h = np.ascontiguousarray(np.swapaxes(F, 1, 2)) * 0.5
            return sweep(h, F, C, dU)

        t0 = time.perf_counter()
        compiled()
        compile_s = time.perf_counter() - t0
        K, k, cov, _, fail = ours()
        G, cov2, _, fail2 = compiled()
        if fail != -1 or fail2 != -1:
            raise SystemExit(f"the test problem's Q_uu is not positive definite (steps {fail}, {fail2})")
        gains = np.concatenate([K, k[..., None]], axis=-1)
        dg = np.max(np.abs(G - gains)) / np.max(np.abs(gains))
        dc = np.max(np.abs(cov2 - cov)) / np.max(np.abs(cov))
        print(f"{head}; numba compile {compile_s:.1f} s; largest relative difference: gains {dg:.1e}, "
              f"covariances {dc:.1e}")
        fns["numba"] = compiled
    times = {name: [] for name in fns}
    for _ in range(args.repeats):
        for name, fn in fns.items():
            t = time.perf_counter()
            fn()
            times[name].append(time.perf_counter() - t)
    for name, ts in times.items():
        ms = 1e3 * np.array(ts)
        print(f"{name:16s} median {np.median(ms):.3f} ms  min {ms.min():.3f} ms")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
