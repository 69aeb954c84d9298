"""What holds MDGPS back on the peg tasks: two measurements on finished runs.

    python benchmarks/diagnose_mdgps.py gains RUN [RUN ...]
    python benchmarks/diagnose_mdgps.py distill RUN --epochs 100 --last 1 [--augment 0]

``gains``: for each MDGPS run and condition, at its last iteration, the norm of the feedback
gains |K_t| (Frobenius, observed columns) at t = 10, 30, 60, 90 of the local controller that drew
the last batch and of the policy's own Jacobian there (chained through the observation), and
what the last C-step promised: the expected cost of the linearised policy it started from and of
the controller it produced, both under the fitted models, with its KL bound in nats.

``distill``: fit a fresh policy (MDGPSConfig's defaults, ``--epochs``, ``--augment``) once to the
final local controllers of a finished run (e.g. LQR-FLM on peg3d-starts, whose controllers
insert), on the states of its last ``--last`` iterations, then roll the policy's mean and each
controller's mean out on every condition and print the final distances. With ``--augment`` the
perturbations' spread is taken over all the ``--last`` iterations' rollouts of a condition
together (MDGPS takes it per iteration; the same for ``--last 1``).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

STEPS = (10, 30, 60, 90)


def _last_states(run, iterations: int) -> list[np.ndarray]:
    """Per condition the states X [N, T, dX] of the run's last ``iterations`` iterations."""
    from gpskit.experiment.storage import load_npz

    n = len(run.rows)
    arrays = [load_npz(run.path / "samples" / f"iter_{it:04d}.npz")[0] for it in range(max(0, n - iterations), n)]
    return [np.concatenate([a[f"cond{c}"]["X"] for a in arrays]) for c in range(run.task.n_conditions)]


def _norms(K: np.ndarray, cols: np.ndarray) -> str:
    return " ".join(f"{np.linalg.norm(K[t][:, cols]):.0f}" for t in STEPS if t < len(K))


def gains(paths: list[Path]) -> None:
    from gpskit.experiment.runner import Run
    from gpskit.policies import linearize_policy
    from gpskit.trajopt import expected_cost

    print("| run | condition | controller \\|K_t\\| | policy Jacobian \\|K_t\\| | C-step: policy lin. → controller "
          "(expected cost) | KL bound |")
    print("|---|---|---|---|---|---|")
    for p in paths:
        run = Run.load(p)
        obs = run.algo.obs_index
        T = run.task.T
        for c, (cs, X) in enumerate(zip(run.state.conditions, _last_states(run, 1))):
            jac = linearize_policy(run.state.policy, X, X[..., obs], obs)
            before = expected_cost(cs.prev_policy_lin, cs.prev_dynamics, cs.prev_cost)
            after = expected_cost(cs.controller, cs.prev_dynamics, cs.prev_cost)
            bound = run.algo.config.step.bound(T, cs.step_mult)
            print(f"| {p.parent.name}/{p.name} | {c} | {_norms(cs.prev_controller.K, obs)} | {_norms(jac.K, obs)} | "
                  f"{before:.0f} → {after:.0f} | {bound:.2f} |")


def distill(path: Path, epochs: int, last: int, augment: int) -> None:
    from gpskit.algorithms.policy_algorithm import PolicyFitConfig, _States, train_policy
    from gpskit.algorithms.mdgps import MDGPS, MDGPSConfig
    from gpskit.experiment.runner import Run
    from gpskit.sampling import rollout

    run = Run.load(path)
    task = run.task
    algo = MDGPS(MDGPSConfig(policy=PolicyFitConfig(epochs=epochs), augment=augment), task)
    policy = algo.new_policy(0)
    controllers = [cs.controller for cs in run.state.conditions]
    rng = np.random.default_rng(0)

    points = [_States(X, X[..., algo.obs_index]) for X in _last_states(run, last)]
    if augment:
        points = [algo._augment(p, rng) for p in points]      # as MDGPS's S-step does
    fit = train_policy(algo.config.policy, policy, points, controllers, None, 0, algo.limits())
    print(f"{path.name}: fitted on the last {last} iteration(s), {epochs} epochs, augment {augment}: "
          f"loss {fit.loss_before:.3g} → {fit.loss_after:.3g}")
    for c, ctrl in enumerate(controllers):
        d_pol = rollout(task, policy, c, None, observe=True).distance
        d_ctrl = rollout(task, ctrl, c, None).distance
        print(f"  condition {c}: policy {d_pol:.3f}, controller {d_ctrl:.3f}")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    g = sub.add_parser("gains")
    g.add_argument("runs", nargs="+", type=Path)
    d = sub.add_parser("distill")
    d.add_argument("run", type=Path)
    d.add_argument("--epochs", type=int, default=100)
    d.add_argument("--last", type=int, default=1)
    d.add_argument("--augment", type=int, default=0)
    args = ap.parse_args(argv)
    # One thread per process, as the gpskit command runs (GPSKIT_THREADS chooses another count).
    from gpskit.threads import set_threads, threads_from_env

    set_threads(threads_from_env())
    if args.cmd == "gains":
        gains(args.runs)
    else:
        distill(args.run, args.epochs, args.last, args.augment)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
