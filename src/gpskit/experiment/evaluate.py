"""Evaluate a run's final controllers on fresh rollouts."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from gpskit.algorithms.policy_algorithm import PolicyAlgorithm
from gpskit.experiment.policy_eval import INSERTED, HeldOutRollouts, evaluate_policy
from gpskit.experiment.runner import Run, sample_seeds
from gpskit.experiment.storage import check_writable, write_json
from gpskit.sampling import Sampler
from gpskit.tasks.base import Task


def _evaluate(sampler, actors, samples, seed):
    """Rollouts of each actor; success is the task's own test (:meth:`Task.success`) where it
    defines one, else a final distance below ``INSERTED``."""
    per_condition = []
    for c, actor in enumerate(actors):
        mean = sampler.sample(actor, c, [0], noisy=False)
        noisy = sampler.sample(actor, c, sample_seeds(seed, 10**6, c, samples))
        entry = {"condition": c, "distance_noiseless": float(mean.distance[0]),
                 "distances": [float(d) for d in noisy.distance]}
        if mean.success is not None and noisy.success is not None:
            entry["success_noiseless"] = bool(mean.success[0])
            entry["successes"] = [bool(s) for s in noisy.success]
        if mean.returns is not None and noisy.returns is not None:
            entry.update(return_noiseless=float(mean.returns[0]), returns=[float(r) for r in noisy.returns])
        per_condition.append(entry)
    noiseless = np.array([p["distance_noiseless"] for p in per_condition])
    noisy = np.concatenate([p["distances"] for p in per_condition])
    if all("successes" in p for p in per_condition):
        ok_noisy = np.concatenate([p["successes"] for p in per_condition])
        ok_noiseless = np.array([p["success_noiseless"] for p in per_condition])
    else:
        ok_noisy, ok_noiseless = noisy < INSERTED, noiseless < INSERTED
    out = {"mean_distance": float(noisy.mean()), "mean_distance_noiseless": float(noiseless.mean()),
           "success_rate": float(ok_noisy.mean()), "success_rate_noiseless": float(ok_noiseless.mean()),
           "conditions": per_condition}
    if all("returns" in p for p in per_condition):   # tasks with an env reward (gym:ENV_ID)
        ret_noiseless = np.array([p["return_noiseless"] for p in per_condition])
        ret = np.concatenate([p["returns"] for p in per_condition])
        out.update(mean_return=float(ret.mean()), median_return=float(np.median(ret)),
                   mean_return_noiseless=float(ret_noiseless.mean()),
                   median_return_noiseless=float(np.median(ret_noiseless)))
    return out


@dataclass
class Evaluation:
    """What :func:`evaluate` measured: ``result`` (eval.json's content), the run's ``task`` and the
    policy's rollouts on held-out holes (``held_out``, for :func:`gpskit.plots.draw_evaluation`)."""

    result: dict
    task: Task
    held_out: HeldOutRollouts | None = None


def evaluate(path: Path, samples: int = 10, seed: int = 12345, holes: int | None = None,
             policy: Path | None = None) -> Evaluation:
    """Roll out each condition's final controller (after the last update, which no training rollout
    has tried) once without noise and ``samples`` times with it; ``last_sampled`` holds the same for
    the controllers that drew the last samples, where the algorithm keeps them. Env returns where the
    task has them, and the policy's numbers for a run with a policy or a ``policy`` file."""
    run = Run.load(path)
    if run.iteration == 0:
        raise ValueError(f"{path}: the run has no finished iteration to evaluate")
    check_writable(Path(path) / "eval.json")     # before the rollouts, not after them
    sampler = Sampler(lambda: run.task)
    result = {"run": str(path), "iterations": run.iteration, "training_samples": run.rows[-1]["samples"], "seed": seed}
    result.update(_evaluate(sampler, run.algo.actors(run.state), samples, seed))
    if all("successes" in c for c in result["conditions"]):
        result["success_test"] = "task"             # the task's own test (Task.success)
        result["success_label"] = run.task.success_label
    else:
        result["inserted_threshold"] = INSERTED     # success is a final distance below it
        result["success_label"] = f"final distance < {INSERTED}"
    previous = run.algo.previous_actors(run.state)
    if previous is not None:
        result["last_sampled"] = _evaluate(sampler, previous, samples, seed)
    held_out = None
    if policy is not None or holes is not None or isinstance(run.algo, PolicyAlgorithm):
        section, held_out = evaluate_policy(run, samples, seed, holes=holes, policy_path=policy)
        result.update(section)
    return Evaluation(result, run.task, held_out)


def evaluate_run(path: Path, samples: int = 10, seed: int = 12345, holes: int | None = None,
                 policy: Path | None = None) -> dict:
    """:func:`evaluate`, then writes its numbers to ``eval.json`` and returns them; draws no
    figure (``gpskit eval`` also draws the held-out holes' figure)."""
    ev = evaluate(path, samples, seed, holes, policy)
    write_json(Path(path) / "eval.json", ev.result)
    return ev.result
