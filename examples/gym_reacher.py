"""LQR-FLM on gymnasium's Reacher-v5 through gpskit's gymnasium adapter.

    python examples/gym_reacher.py                 # quadratic cost, no dynamics prior
    python examples/gym_reacher.py --prior gmm --samples 5
    python examples/gym_reacher.py --torch-cost    # the same cost written as a torch function

The cost is on the fingertip-to-target vector (observation entries 8 and 9) plus a small action
cost; each condition is a reset seed (a different target and start). LQR-FLM starts from a
zero-mean controller with action variance 0.1 (Reacher's observation holds cos/sin of the joint
angles, not the angles, so the PD initialisation, which needs joint positions, does not apply).
Prints the mean trajectory cost and fingertip distance of each iteration's samples.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from gpskit.algorithms.lqr_flm import LQRFLMConfig, init_state, iteration
from gpskit.costs import QuadraticObsCost
from gpskit.dynamics import DynamicsConfig
from gpskit.experiment.runner import sample_seeds
from gpskit.sampling import Sampler
from gpskit.tasks.gym_task import GymTask
from gpskit.types import LinearGaussianController

DIST_WEIGHT = 100.0  # on |fingertip - target|^2 / 2
ACTION_WEIGHT = 0.01  # on |u|^2 / 2


def quadratic_cost() -> QuadraticObsCost:
    Q = np.zeros(10)
    Q[8:10] = DIST_WEIGHT
    return QuadraticObsCost(Q, target=np.zeros(10), R=ACTION_WEIGHT)


def torch_cost(x, u):
    """The same cost as a differentiable torch function of batches x [B, 10], u [B, 2]."""
    return 0.5 * DIST_WEIGHT * (x[:, 8:10] ** 2).sum(-1) + 0.5 * ACTION_WEIGHT * (u ** 2).sum(-1)


def fingertip_distance(o: np.ndarray) -> float:
    return float(np.linalg.norm(o[8:10]))


class ReacherFactory:
    """Builds the task (a picklable factory, so ``Sampler(workers > 1)`` can use it too)."""

    def __init__(self, seeds, use_torch: bool):
        self.seeds, self.use_torch = tuple(seeds), use_torch

    def __call__(self) -> GymTask:
        cost = torch_cost if self.use_torch else quadratic_cost()
        return GymTask("Reacher-v5", cost, seeds=self.seeds, metric=fingertip_distance)


def main(argv=None) -> list[dict]:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--iterations", type=int, default=10)
    p.add_argument("--samples", type=int, default=10, help="rollouts per condition and iteration")
    p.add_argument("--prior", choices=["none", "gmm"], default="none")
    p.add_argument("--reset-seeds", type=int, nargs="+", default=[0, 1], help="one per condition")
    p.add_argument("--seed", type=int, default=0, help="seed of the exploration noise")
    p.add_argument("--init-var", type=float, default=0.1)
    p.add_argument("--torch-cost", action="store_true", help="give the cost as a torch function")
    args = p.parse_args(argv)

    factory = ReacherFactory(args.reset_seeds, args.torch_cost)
    task = factory()
    T, dU, dX = task.T, task.dU, task.dX
    init = LinearGaussianController(np.zeros((T, dU, dX)), np.zeros((T, dU)),
                                    np.tile(args.init_var * np.eye(dU), (T, 1, 1)))
    cfg = LQRFLMConfig(dynamics=DynamicsConfig(prior=args.prior))
    state = init_state(cfg, [init] * task.n_conditions, args.seed)
    sampler = Sampler(factory)
    print(f"{task.name}: T={T}, dX=dO={dX}, dU={dU}, conditions = reset seeds {list(task.seeds)}, "
          f"prior={args.prior}, {args.samples} samples per condition")
    print(f"{'iter':>4} {'samples':>7} {'cost':>9} {'distance':>9} {'kl':>7} {'time':>6}")
    rows, t0 = [], time.perf_counter()
    for it in range(args.iterations):
        batches = [sampler.sample(cs.controller, c, sample_seeds(args.seed, it, c, args.samples))
                   for c, cs in enumerate(state.conditions)]
        state, row = iteration(cfg, state, batches, [task.cost_for(c) for c in range(task.n_conditions)])
        rows.append(row)
        print(f"{row['iteration']:>4} {row['samples']:>7} {row['cost']:>9.2f} {row['distance']:>9.4f} "
              f"{row['kl']:>7.2f} {time.perf_counter() - t0:>5.1f}s")
    for c, cs in enumerate(state.conditions):
        mean = sampler.sample(cs.controller, c, [0], noisy=False)
        cost = float(task.cost.evaluate(mean.X[0], mean.U[0]).sum())
        print(f"final controller, noiseless, condition {c}: cost {cost:.2f}, "
              f"fingertip distance {mean.distance[0]:.4f}")
    sampler.close()
    task.close()
    return rows


if __name__ == "__main__":
    main()
