"""Timing of one whole LQR-FLM iteration without sampling, and its split into parts.

The iteration is ``gpskit.algorithms.lqr_flm.iteration`` on one condition with the default
config (GMM prior), timed from a checkpointed state so that every call starts from the same
state (the prior is updated in place). The split wraps the functions the iteration calls:

* mixture: ``GMMPrior.update`` (buffer the batch, refit the mixture by warm-started EM);
* dynamics fit: ``fit_dynamics`` (the prior's per-step moments included);
* cost: the cost's values and its quadratic expansion (``evaluate``, ``quadratic_expansion``);
* eta search: ``trajectory_step`` (the KL-constrained update: backward and forward passes);
* bookkeeping: the rest (the step adaptation's forward passes, the batch judgement, metrics).

Data (``--data``):

* ``peg3d`` (default): LQR-FLM trained for ``--warmup`` iterations on the 3D peg task (T=100,
  dX=26, dU=7) with N samples per iteration, then the next batch sampled from its controller;
* ``synthetic``: rollouts of a random stable linear system at any (T, dX, dU) with the peg cost
  on two 3-d points of the state (as benchmarks/bench_trajopt.py builds), the prior and the
  previous step from ``--warmup`` earlier batches.

The step's fallback is judged off (``fallback=False``) so that every timed call takes the step.
One BLAS thread (gpskit.threads), as the gpskit command runs.

    python benchmarks/bench_iteration.py [--N 5 20] [--repeats 20]      whole iteration and split
    python benchmarks/bench_iteration.py --parts [--N 20]                 backward pass, EM iteration
    python benchmarks/bench_iteration.py --scaling [--repeats 5]          over T, dX and N (synthetic)
    python benchmarks/bench_iteration.py --baseline OLD/src ...           OLD/src's gpskit beside this
                                                                          one, interleaved call by call

The baseline starts from this tree's state through a checkpoint round trip (``state_arrays``,
then its own ``load_state``), so it must read this tree's checkpoint format.
"""

from __future__ import annotations

import argparse
import contextlib
import copy
import os
import pickle
import sys
import tempfile
import time
import types
from dataclasses import replace
from pathlib import Path

import numpy as np

sys.path.insert(0, os.path.dirname(__file__))

PARTS = ("mixture", "dynamics fit", "cost", "eta search", "bookkeeping")


# --------------------------------------------------------------------------- two gpskits


def _gpskit_modules() -> dict:
    return {k: v for k, v in sys.modules.items() if k == "gpskit" or k.startswith("gpskit.")}


def _import_all(names) -> dict:
    """Import ``names`` and every other module of the gpskit package found first on sys.path (those
    whose optional dependencies are missing aside), so that nothing of it is imported later."""
    import importlib
    import pkgutil

    mods = {n.split(".")[-1]: importlib.import_module(n) for n in names}
    for info in pkgutil.walk_packages(sys.modules["gpskit"].__path__, "gpskit."):
        try:
            importlib.import_module(info.name)
        except ImportError:
            pass
    return mods


def load_gpskit(src: str | None) -> types.SimpleNamespace:
    """The modules this benchmark drives, from the gpskit on sys.path (``src`` None) or from the
    source tree ``src``, loaded under its own module objects so both can run in one process.
    ``modules``: all of that gpskit's modules, which :func:`active` puts in sys.modules while its
    code runs (a checkpoint's loader resolves its classes there, by module name)."""
    names = ("gpskit.algorithms.lqr_flm", "gpskit.dynamics", "gpskit.dynamics.prior", "gpskit.trajopt",
             "gpskit.trajopt.lqr", "gpskit.trajopt.step", "gpskit.costs", "gpskit.types", "gpskit.sampling")
    if src is None:
        mods = _import_all(names)
        return types.SimpleNamespace(**mods, label="this tree", modules=_gpskit_modules())
    ours = _gpskit_modules()
    for k in ours:
        del sys.modules[k]
    sys.path.insert(0, src)
    try:
        mods = _import_all(names)
        theirs = _gpskit_modules()
    finally:
        sys.path.remove(src)
        for k in _gpskit_modules():
            del sys.modules[k]
        sys.modules.update(ours)
    return types.SimpleNamespace(**mods, label=src, modules=theirs)


@contextlib.contextmanager
def active(gp):
    """``gp``'s modules in sys.modules, for code of that gpskit that looks itself up there."""
    saved = _gpskit_modules()
    for k in saved:
        del sys.modules[k]
    sys.modules.update(gp.modules)
    try:
        yield
    finally:
        for k in _gpskit_modules():
            del sys.modules[k]
        sys.modules.update(saved)


# --------------------------------------------------------------------------- problems


def synthetic_problem(N: int, T: int, dX: int, dU: int, warmup: int):
    """(cost, earlier batches, timed batch) on a random stable linear system; the state's first
    6 dimensions play the peg's two 3-d points."""
    from bench_dynamics import synthetic_batch

    from gpskit.costs import ActionCost, StateTargetCost, time_ramp
    from gpskit.sampling import SampleBatch

    cost = ActionCost(np.full(dU, 1e-3)) + StateTargetCost(
        [np.arange(0, 3), np.arange(3, 6)], [np.zeros(3), np.array([0, 0, 0.2])],
        w_l2=10.0, w_log=1.0, alpha=1e-5, ramp=time_ramp("constant", T, 10.0), dX=dX)

    def batch(seed):
        X, U = synthetic_batch(N, T, dX, dU, seed=seed)
        return SampleBatch(X=X, U=U, O=X, distance=np.linalg.norm(X[:, -1, :3], axis=1), condition=0,
                           seeds=np.arange(N))

    return cost, [batch(10 + i) for i in range(warmup)], batch(100)


def initial_controller(batch, dU: int):
    """A least-squares linear fit of U on X per step with 0.1 action variance."""
    from gpskit import LinearGaussianController

    X, U = batch.X, batch.U
    N, T, _ = X.shape
    Xa = np.concatenate([X, np.ones((N, T, 1))], axis=2)
    G = np.stack([np.linalg.lstsq(Xa[:, t], U[:, t], rcond=None)[0].T for t in range(T)])
    return LinearGaussianController(G[:, :, :-1], G[:, :, -1], np.tile(0.1 * np.eye(dU), (T, 1, 1)))


def peg3d_problem(N: int, warmup: int):
    """(task, state arrays, timed batch): LQR-FLM trained ``warmup`` iterations on peg3d with N
    samples each, then the next batch from its controller."""
    from gpskit.experiment.config import RunConfig
    from gpskit.experiment.runner import Run, make_sampler, sample_seeds

    with tempfile.TemporaryDirectory() as tmp:
        run = Run.create(Path(tmp) / "run", RunConfig(task="peg3d", algo="lqr-flm", samples=N, iterations=warmup))
        run.train(progress=False)
        sampler = make_sampler(run.cfg)
        try:
            batch = sampler.sample(run.algo.actors(run.state)[0], 0, sample_seeds(run.cfg.seed, warmup, 0, N))
        finally:
            sampler.close()
        return run.task, run.algo.state_arrays(run.state), batch


class Problem:
    """One timed iteration: ``fresh()`` a state, ``call(state)`` the iteration on it."""

    def __init__(self, gp, cost, arrays, batch, limits):
        # The cost and the batch as objects of gp's own classes (a pickle round trip resolves
        # them in sys.modules), so that a baseline runs its own cost code.
        data = pickle.dumps((cost, batch))
        with active(gp):
            cost, batch = pickle.loads(data)
        self.gp, self.cost, self.arrays, self.batch, self.limits = gp, cost, arrays, batch, limits
        self.config = replace(gp.lqr_flm.LQRFLMConfig(), fallback=False)
        self.algo = gp.lqr_flm.LQRFLM(self.config, None)

    def fresh(self):
        return self.algo.load_state(self.arrays)

    def call(self, state):
        return self.gp.lqr_flm.iteration(self.config, state, [self.batch], [self.cost], self.limits)


def make_problem(gp, args, N: int, T: int = 100, dX: int = 26, dU: int = 7, cache: dict | None = None) -> Problem:
    """The problem for N samples on ``gp``; the data (and the state, via a checkpoint round trip)
    is built once with this tree's gpskit and shared by every ``gp``."""
    key = (args.data, N, T, dX, dU, args.warmup)
    if cache is not None and key in cache:
        cost, arrays, batch, limits = cache[key]
        return Problem(gp, cost, arrays, batch, limits)
    me = load_gpskit(None)
    if args.data == "peg3d":
        task, arrays, batch = peg3d_problem(N, args.warmup)
        cost, limits = task.cost_for(0), (task.action_low, task.action_high)
    else:
        cost, earlier, batch = synthetic_problem(N, T, dX, dU, args.warmup)
        config = replace(me.lqr_flm.LQRFLMConfig(), fallback=False)
        state = me.lqr_flm.init_state(config, [initial_controller(earlier[0], dU)])
        for b in earlier:
            state, _ = me.lqr_flm.iteration(config, state, [b], [cost])
        arrays = me.lqr_flm.LQRFLM(config, None).state_arrays(state)
        limits = None
    if cache is not None:
        cache[key] = (cost, arrays, batch, limits)
    return Problem(gp, cost, arrays, batch, limits)


# --------------------------------------------------------------------------- timing


class Split:
    """Wall time per part: wraps the functions the iteration calls; a call inside another
    wrapped call counts to the outer one."""

    def __init__(self, gp):
        self.gp = gp
        self.times = dict.fromkeys(PARTS, 0.0)
        self.depth = 0

    def _wrap(self, part, fn):
        def timed(*a, **kw):
            if self.depth:
                return fn(*a, **kw)
            self.depth += 1
            t0 = time.perf_counter()
            try:
                return fn(*a, **kw)
            finally:
                self.times[part] += time.perf_counter() - t0
                self.depth -= 1
        return timed

    @contextlib.contextmanager
    def installed(self, cost):
        m = self.gp.lqr_flm
        # The iteration calls the expansion directly in older trees, through the step's
        # ``expand`` (trajopt.step) in newer ones.
        expansion = m if hasattr(m, "quadratic_expansion") else self.gp.step
        targets = [(m, "fit_dynamics", "dynamics fit"), (expansion, "quadratic_expansion", "cost"),
                   (m, "trajectory_step", "eta search")]
        saved_mod = [(mod, n, getattr(mod, n)) for mod, n, _ in targets]
        saved_update = m.GMMPrior.update
        saved_eval = cost.evaluate
        for (mod, n, part), (_, _, f) in zip(targets, saved_mod):
            setattr(mod, n, self._wrap(part, f))
        m.GMMPrior.update = self._wrap("mixture", saved_update)
        cost.evaluate = self._wrap("cost", saved_eval)
        try:
            yield self
        finally:
            for mod, n, f in saved_mod:
                setattr(mod, n, f)
            m.GMMPrior.update = saved_update
            del cost.evaluate


def time_iterations(problems: list[Problem], repeats: int) -> list[dict]:
    """Per problem: median total and median of each part in ms, interleaved call by call."""
    for p in problems:                                  # warm-up, and the step must be taken
        with active(p.gp):
            _, row = p.call(p.fresh())
        if row["fallbacks"] or row["update_failed"]:
            raise RuntimeError(f"{p.gp.label}: the timed iteration did not take a step ({row})")
    samples = [[] for _ in problems]
    for _ in range(repeats):
        for i, p in enumerate(problems):
            with active(p.gp):
                state = p.fresh()
                split = Split(p.gp)
                with split.installed(p.cost):
                    t0 = time.perf_counter()
                    p.call(state)
                    total = time.perf_counter() - t0
            parts = dict(split.times)
            parts["bookkeeping"] = total - sum(v for k, v in parts.items() if k != "bookkeeping")
            samples[i].append({"total": total, **parts})
    out = []
    for rows in samples:
        med = {k: 1e3 * float(np.median([r[k] for r in rows])) for k in rows[0]}
        med["min"] = 1e3 * float(np.min([r["total"] for r in rows]))
        out.append(med)
    return out


def em_count(p: Problem) -> tuple[int, int]:
    """(EM iterations of the timed call's mixture refit, mixture components)."""
    with active(p.gp):
        state = p.fresh()
        p.call(state)
    gmm = state.priors[0].gmm
    return gmm.n_iter_, gmm.n_components


# --------------------------------------------------------------------------- modes


def whole(args, gps) -> None:
    cache: dict = {}
    print(f"data {args.data}, {args.repeats} repeats, median ms (min of the total)")
    print(f"| N | gpskit | total | {' | '.join(PARTS)} | EM iterations (K) | mixture per EM iteration |")
    print("|---|---|---|" + "---|" * len(PARTS) + "---|---|")
    for N in args.N:
        problems = [make_problem(gp, args, N, cache=cache) for gp in gps]
        results = time_iterations(problems, args.repeats)
        for p, r in zip(problems, results):
            em, K = em_count(p)
            print(f"| {N} | {p.gp.label} | {r['total']:.1f} ({r['min']:.1f}) | "
                  + " | ".join(f"{r[k]:.1f}" for k in PARTS) + f" | {em} ({K}) | {r['mixture'] / em:.2f} |",
                  flush=True)


def interleaved(fns, repeats: int) -> list[tuple[float, float]]:
    """(median, min) ms of each function, called in turn ``repeats`` times after a warm-up."""
    for fn in fns:
        fn()
    ts = [[] for _ in fns]
    for _ in range(repeats):
        for i, fn in enumerate(fns):
            t0 = time.perf_counter()
            fn()
            ts[i].append(time.perf_counter() - t0)
    return [(1e3 * float(np.median(t)), 1e3 * float(np.min(t))) for t in ts]


def parts(args, gps) -> None:
    """One backward pass (at the eta the step chose) and one warm EM iteration of the mixture
    (fit with 11 iterations less fit with 1, over 10), each gpskit interleaved with the others."""
    cache: dict = {}
    print(f"data {args.data}, median (min) ms")
    for N in args.N:
        backward, em1, em11, labels, sizes = [], [], [], [], ""
        for gp in gps:
            p = make_problem(gp, args, N, cache=cache)
            with active(gp):
                state = p.fresh()
                new, _ = p.call(state)
                prior, cs = state.priors[0], state.conditions[0]
                dyn = gp.dynamics.fit_dynamics(p.batch.X, p.batch.U, prior=prior)
                qc = gp.costs.quadratic_expansion(p.cost, p.batch.X, p.batch.U)
                aug = gp.trajopt.kl_augmented_cost(qc, cs.controller, new.conditions[0].eta)
            backward.append(lambda gp=gp, dyn=dyn, aug=aug: gp.trajopt.lqr_backward(dyn, aug))
            pts = prior._buffer.reshape(-1, prior._buffer.shape[2])
            K = prior.gmm.n_components
            g1, g11 = copy.deepcopy(prior.gmm), copy.deepcopy(prior.gmm)
            em1.append(lambda g=g1, pts=pts, K=K: g.fit(pts, n_components=K, max_iter=1, tol=0.0))
            em11.append(lambda g=g11, pts=pts, K=K: g.fit(pts, n_components=K, max_iter=11, tol=0.0))
            labels.append(gp.label)
            sizes = f"{pts.shape[0]} points, D={pts.shape[1]}, K={K}"
        tb = interleaved(backward, 10 * args.repeats)
        t1 = interleaved(em1, 5 * args.repeats)
        t11 = interleaved(em11, args.repeats)
        for label, b, a1, a11 in zip(labels, tb, t1, t11):
            print(f"N={N} {label}: lqr_backward {b[0]:.3f} ({b[1]:.3f}); one EM iteration ({sizes}) "
                  f"{(a11[0] - a1[0]) / 10:.3f} ({(a11[1] - a1[1]) / 10:.3f})", flush=True)


def scaling(args, gps) -> None:
    """Whole-iteration time over T, dX and N around the peg3d sizes (synthetic data)."""
    args = argparse.Namespace(**{**vars(args), "data": "synthetic"})
    grid = ([("T", T, 26, 5) for T in (50, 100, 200, 400)]
            + [("dX", 100, dX, 5) for dX in (14, 26, 52, 104)]
            + [("N", 100, 26, N) for N in (5, 10, 20, 40)])
    print(f"synthetic data, dU=7, {args.repeats} repeats, median ms")
    print(f"| varied | T | dX | N | gpskit | total | {' | '.join(PARTS)} | EM iterations (K) | mixture per EM iteration |")
    print("|---|---|---|---|---|---|" + "---|" * len(PARTS) + "---|---|")
    for what, T, dX, N in grid:
        problems = [make_problem(gp, args, N, T, dX, 7) for gp in gps]
        for p, r in zip(problems, time_iterations(problems, args.repeats)):
            em, K = em_count(p)
            print(f"| {what} | {T} | {dX} | {N} | {p.gp.label} | {r['total']:.1f} | "
                  + " | ".join(f"{r[k]:.1f}" for k in PARTS) + f" | {em} ({K}) | {r['mixture'] / em:.2f} |",
                  flush=True)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--N", type=int, nargs="+", default=[5, 20])
    ap.add_argument("--repeats", type=int, default=20)
    ap.add_argument("--data", choices=("peg3d", "synthetic"), default="peg3d")
    ap.add_argument("--warmup", type=int, default=4, help="iterations before the timed one")
    ap.add_argument("--baseline", metavar="SRC", help="also time the gpskit in this source tree, interleaved")
    mode = ap.add_mutually_exclusive_group()
    mode.add_argument("--parts", action="store_true", help="one backward pass and one EM iteration")
    mode.add_argument("--scaling", action="store_true", help="the table over T, dX and N")
    args = ap.parse_args(argv)
    if args.repeats < 1 or args.warmup < 1 or min(args.N) < 2:
        ap.error("--repeats and --warmup must be >= 1 and every --N >= 2")

    gps = [load_gpskit(None)]
    if args.baseline:
        gps.insert(0, load_gpskit(args.baseline))
    (scaling if args.scaling else parts if args.parts else whole)(args, gps)
    return 0


if __name__ == "__main__":
    from gpskit.threads import set_threads, threads_from_env

    set_threads(threads_from_env())     # one BLAS thread unless GPSKIT_THREADS says otherwise
    sys.exit(main())
