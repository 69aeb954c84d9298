"""Timing of PILCO's parts on rollouts of a task (default the 3D peg: T=100, dX=26, dU=7).

The data are ``--rollouts`` rollouts of the task's initial PD controller (the runner's, seeds
0..N-1), as the first PILCO iteration sees them. Timed, with the settings of the comparison
(cost width 0.5, 50 inducing inputs) unless told otherwise:

* **gp fit**: ``fit_model`` (evidence maximisation on 300 transitions, then the sparse posterior);
* **cost + gradient**: one evaluation of the expected cost over the T steps and its gradient in
  the policy (``propagate`` then ``backward``), which the policy optimisation repeats once per
  L-BFGS function evaluation; with ``--reference`` also the same through the plain moment
  matching (tests/plain.py's ``moment_match_std``), its value and gradient compared with the
  fast one's;
* with ``--policy``, the whole policy optimisation (``optimise_policy``): its propagations and
  its wall and CPU time;
* with ``--against TREE``, the cost + gradient of TREE's ``gp.py`` (another checkout's
  src/gpskit/algorithms/pilco/gp.py) and of this one, evaluated in turn in this one process,
  ``--repeats`` times each: their CPU times, the ratio per pair, and how far the results differ.
  Running the two in turn cancels most of the drift of a shared virtual machine's speed, which
  moves the time of one evaluation by 30 % within minutes.

One thread (gpskit.threads), as the gpskit command runs. Times are the minimum (and median) of
``--repeats`` calls; on a machine shared with other work the CPU time is the steadier number.

    python benchmarks/bench_pilco.py [--task peg3d] [--rollouts 5] [--repeats 3] [--reference] [--policy]
                                     [--against TREE]
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib.util
import sys
import time
from functools import partial
from pathlib import Path

import numpy as np


def setup(task_name: str, rollouts: int):
    """The task, its initial controller and a batch of its rollouts."""
    from gpskit.experiment.config import RunConfig
    from gpskit.experiment.runner import initial_controllers
    from gpskit.sampling import Sampler
    from gpskit.tasks.registry import make_task

    task = make_task(task_name)
    ctrl = initial_controllers(RunConfig(task=task_name, algo="pilco"), task)[0]
    sampler = Sampler(partial(make_task, task_name))
    try:
        batch = sampler.sample(ctrl, 0, range(rollouts))
    finally:
        sampler.close()
    return task, ctrl, batch


def load_gp_module(path: Path):
    """Another checkout's gp.py as a module of its own (beside this tree's, which stays imported)."""
    name = f"_gp_against_{abs(hash(str(path)))}"
    spec = importlib.util.spec_from_file_location(name, path)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[name] = mod                     # dataclasses look their module up
    spec.loader.exec_module(mod)
    return mod


def plain_moment_match():
    """The plain moment matching the tests check the fast one against (tests/plain.py)."""
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
    from plain import moment_match_std

    return moment_match_std


def timed(f, repeats: int):
    """(result of the last call, min wall, median wall, min CPU) over ``repeats`` calls, in s."""
    wall, cpu, out = [], [], None
    for _ in range(repeats):
        w, c = time.perf_counter(), time.process_time()
        out = f()
        wall.append(time.perf_counter() - w)
        cpu.append(time.process_time() - c)
    return out, min(wall), float(np.median(wall)), min(cpu)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--task", default="peg3d")
    p.add_argument("--rollouts", type=int, default=5, help="rollouts of the initial controller (5)")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--cost-width", type=float, default=0.5)
    p.add_argument("--inducing", type=int, default=50)
    p.add_argument("--hyp-iterations", type=int, default=None, help="PILCOConfig's default unless given")
    p.add_argument("--policy-iterations", type=int, default=None, help="PILCOConfig's default unless given")
    p.add_argument("--reference", action="store_true", help="also time the plain moment matching (slow)")
    p.add_argument("--policy", action="store_true", help="also time the whole policy optimisation")
    p.add_argument("--against", metavar="TREE", help="also time another checkout's gp.py, in turn with this one")
    args = p.parse_args(argv)

    from gpskit.threads import set_threads, threads_from_env

    set_threads(threads_from_env())
    import torch

    import gpskit.algorithms.pilco.gp as G
    from gpskit.algorithms.pilco import PILCOConfig

    extra = {k: v for k, v in (("hyp_iterations", args.hyp_iterations),
                               ("policy_iterations", args.policy_iterations)) if v is not None}
    cfg = PILCOConfig(cost_width=args.cost_width, inducing=args.inducing, **extra)
    task, ctrl, batch = setup(args.task, args.rollouts)
    X, U = batch.X, batch.U
    T, dX = X.shape[1], X.shape[2]
    print(f"{args.task}: T={T} dX={dX} dU={U.shape[2]}, {args.rollouts} rollouts, "
          f"inducing={cfg.inducing} cost_width={cfg.cost_width}, {torch.get_num_threads()} thread(s)")

    rows = []
    (gp, _, _), w, wm, c = timed(lambda: G.fit_model(X, U, batch.N, cfg, np.random.default_rng(0), None),
                                 args.repeats)
    rows.append(("gp fit", w, wm, c))
    sat = G.saturating_cost_for(task.cost_for(0), cfg.cost_width, cfg.action_weight, T=T)
    x0 = X[:, 0]
    S0 = torch.tensor(np.cov(x0.T, bias=True).reshape(dX, dX) + 1e-8 * np.eye(dX))
    m0, Su = torch.tensor(x0.mean(axis=0)), torch.tensor(ctrl.covar)

    def cost_and_gradient(reference: bool):
        K, k = (torch.tensor(a, requires_grad=True) for a in (ctrl.K, ctrl.k))
        total = G.propagate(gp, K, k, Su, m0, S0, sat, match=plain_moment_match() if reference else None)
        total.backward()
        return float(total.detach()), K.grad.numpy(), k.grad.numpy()

    fast, w, wm, c = timed(lambda: cost_and_gradient(False), args.repeats)
    rows.append(("cost + gradient", w, wm, c))
    if args.reference:
        plain, w, wm, c = timed(lambda: cost_and_gradient(True), args.repeats)
        rows.append(("cost + gradient, plain", w, wm, c))
        diff = max(abs(fast[0] - plain[0]) / abs(plain[0]),
                   *(float(np.abs(a - b).max() / np.abs(b).max()) for a, b in zip(fast[1:], plain[1:])))
        print(f"fast against plain: largest relative difference of the cost and its gradient {diff:.1e}")
    if args.against:
        other = load_gp_module(Path(args.against) / "src" / "gpskit" / "algorithms" / "pilco" / "gp.py")
        fields = {f.name: getattr(gp, f.name) for f in dataclasses.fields(gp)}
        gps = {"other": other.GPPosterior(**fields), "this": G.GPPosterior(**fields)}
        mods = {"other": other, "this": G}

        def evaluate(which):
            K, k = (torch.tensor(a, requires_grad=True) for a in (ctrl.K, ctrl.k))
            total = mods[which].propagate(gps[which], K, k, Su, m0, S0, sat)
            total.backward()
            return float(total.detach()), np.concatenate([K.grad.numpy().ravel(), k.grad.numpy().ravel()])

        cpu = {"other": [], "this": []}
        for which in ("other", "this"):
            evaluate(which)
        for _ in range(args.repeats):
            for which in ("other", "this"):
                c = time.process_time()
                out = evaluate(which)
                cpu[which].append(time.process_time() - c)
                if which == "other":
                    res_other = out
                else:
                    res_this = out
        ratio = np.array(cpu["this"]) / np.array(cpu["other"])
        print(f"cost + gradient in turn, CPU s: {args.against} {np.round(cpu['other'], 2).tolist()}, "
              f"this tree {np.round(cpu['this'], 2).tolist()}")
        print(f"this tree / {args.against}: median {np.median(ratio):.3f} (range {ratio.min():.3f}-{ratio.max():.3f}), "
              f"lower in {int((ratio < 1).sum())} of {len(ratio)}; results differ by "
              f"{abs(res_this[0] - res_other[0]) / abs(res_other[0]):.1e} (cost), "
              f"{np.abs(res_this[1] - res_other[1]).max() / np.abs(res_other[1]).max():.1e} (gradient)")
    if args.policy:
        calls = [0]
        inner = G.propagate

        def counting(*a, **kw):
            calls[0] += 1
            return inner(*a, **kw)

        G.propagate = counting
        try:
            (_, _, before, after), w, wm, c = timed(
                lambda: G.optimise_policy(gp, ctrl, x0.mean(axis=0), S0.numpy(), sat, cfg.policy_iterations), 1)
        finally:
            G.propagate = inner
        rows.append((f"policy optimisation ({calls[0]} propagations)", w, wm, c))
        print(f"policy optimisation: predicted cost {before:.3f} -> {after:.3f}")

    print("\n| part | wall min (s) | wall median (s) | CPU min (s) |\n|---|---|---|---|")
    for name, w, wm, c in rows:
        print(f"| {name} | {w:.2f} | {wm:.2f} | {c:.2f} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
