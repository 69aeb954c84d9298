"""Evaluate a learned policy, on observations only, on the run's conditions and on held-out hole
positions (``gpskit eval RUN [--holes K] [--policy FILE]``), and rank runs by it (``gpskit select``)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from gpskit._checks import check_integer
from gpskit.algorithms.policy_algorithm import PolicyAlgorithm
from gpskit.experiment.runner import Run, sample_seeds
from gpskit.sampling import Sampler

#: The final distance below which a policy's rollout counts as inserted (the peg and hole tasks'
#: success test, ``PegTask.inserted_distance``), and eval's success level for tasks without a test.
INSERTED = 0.1
POLICY_FILE = "policy.safetensors"


def run_policy(run, policy_path: Path | None = None):
    """The policy to evaluate: from ``policy_path`` (checked against the task), or the run's own."""
    from gpskit.policies import GaussianPolicy, check_layout

    if policy_path is not None:
        policy = GaussianPolicy.load(policy_path)
        try:
            check_layout(policy.spec, run.task.observation_names, run.task.name)
        except ValueError as err:
            raise ValueError(f"{policy_path}: {err}") from None
        if policy.dU != run.task.dU:
            raise ValueError(f"{policy_path}: the policy has {policy.dU} actions, task {run.task.name!r} {run.task.dU}")
        return policy
    if not isinstance(run.algo, PolicyAlgorithm):
        raise ValueError(f"{run.path}: algorithm {run.cfg.algo!r} learns no policy (train with --algo gps or "
                         f"mdgps; `gpskit eval {run.path} --policy FILE` evaluates a policy file on the run's task)")
    return run.algo.policy(run.state)


def _mean_rollouts(task, policy, sampler: Sampler | None = None):
    """Per condition one noiseless rollout of the policy's mean (observations only): states
    [n_conditions, T, dX] and final distances [n_conditions]."""
    sampler = sampler or Sampler(lambda: task)
    batches = [sampler.sample(policy, c, [0], noisy=False, observe=True) for c in range(task.n_conditions)]
    return np.array([b.X[0] for b in batches]), np.array([float(b.distance[0]) for b in batches])


def _rollouts(task, policy, samples: int, seed: int):
    """Per condition one noiseless rollout and ``samples`` noisy ones (observations only)."""
    sampler = Sampler(lambda: task)
    mean_X, mean_d = _mean_rollouts(task, policy, sampler)
    noisy_X, noisy_d = [], []
    for c in range(task.n_conditions):
        n = sampler.sample(policy, c, sample_seeds(seed, 2 * 10**6, c, samples), observe=True)
        noisy_X.append(n.X), noisy_d.append([float(d) for d in n.distance])
    return mean_X, mean_d, noisy_X, np.array(noisy_d)


@dataclass
class HeldOutRollouts:
    """The policy's rollouts on held-out holes [K, n_hole]: the noiseless ones' states [K, T, dX] and
    final distances [K], and per hole the noisy ones' states [n, T, dX]."""

    positions: np.ndarray
    mean_X: np.ndarray
    noisy_X: list[np.ndarray]
    distances: np.ndarray


def selection_key(success_rate: float, mean_distance: float) -> tuple:
    """Sort key of the rule that chooses among runs without held-out holes (smaller is better):
    the most training conditions inserted by the policy's mean, then its lowest mean distance."""
    return (-success_rate, mean_distance)


def _summary(mean_d, noisy_d) -> dict:
    return {"success_rate": float((mean_d < INSERTED).mean()), "mean_distance": float(mean_d.mean()),
            "success_rate_noisy": float((noisy_d < INSERTED).mean()), "mean_distance_noisy": float(noisy_d.mean()),
            "distances": [float(d) for d in mean_d], "distances_noisy": noisy_d.tolist()}


def evaluate_policy(run, samples: int = 10, seed: int = 12345, holes: int | None = None,
                    policy_path: Path | None = None) -> tuple[dict, HeldOutRollouts | None]:
    """eval.json's ``policy`` section (the run's conditions) and, with ``holes``, its ``holes`` section
    (``holes`` positions drawn with ``default_rng(seed)``), with the held-out rollouts (or None). The
    run's own policy is also written to ``policy.safetensors``."""
    policy = run_policy(run, policy_path)
    path = Path(run.path)
    out: dict = {"policy_source": str(policy_path) if policy_path else str(path / POLICY_FILE)}
    mean_X, mean_d, _, noisy_d = _rollouts(run.task, policy, samples, seed)
    out["policy"] = _summary(mean_d, noisy_d)
    rollouts = None
    if holes is not None:
        task = run.task
        if task.holes is None:
            raise ValueError(f"--holes: task {task.name!r} has no hole region to draw from (use hole2d or hole3d)")
        holes = check_integer("--holes", holes, 1)
        positions = task.sample_holes(holes, np.random.default_rng(seed))
        held_out = task.with_holes(positions)
        try:
            hX, hd, hnX, hnd = _rollouts(held_out, policy, samples, seed)
        finally:
            held_out.close()
        out["holes"] = {"positions": positions.tolist(), "K": holes, **_summary(hd, hnd)}
        rollouts = HeldOutRollouts(positions, hX, hnX, hd)
    if policy_path is None:
        policy.save(path / POLICY_FILE)
    return out, rollouts


def select_run(paths) -> dict:
    """Rank runs of one task by one noiseless rollout of their policy per training condition (no
    held-out holes; :func:`selection_key`); returns the ranking, best first, with the rule and the
    training and selection samples spent (docs/gps.md, "Choosing among seeds")."""
    paths = [Path(p) for p in paths]
    if not paths:
        raise ValueError("select: expected at least one run directory")
    if twice := [p for i, p in enumerate(paths) if p.resolve() in {q.resolve() for q in paths[:i]}]:
        raise ValueError(f"{twice[0]}: given twice; select counts each run once")
    rows, task_name, n_conditions = [], None, None
    for path in paths:
        run = Run.load(path)
        try:
            if run.iteration < 1:
                raise ValueError(f"{path}: the run has not finished an iteration yet (gpskit resume {path})")
            if task_name is None:
                task_name, n_conditions = run.task.name, run.task.n_conditions
            elif (run.task.name, run.task.n_conditions) != (task_name, n_conditions):
                raise ValueError(f"{path}: task {run.task.name!r} with {run.task.n_conditions} conditions; "
                                 f"the runs before it are {task_name!r} with {n_conditions}: select compares "
                                 "runs of one task")
            _, d = _mean_rollouts(run.task, run_policy(run))
            rows.append({"run": str(path), "inserted": int((d < INSERTED).sum()), "conditions": len(d),
                         "mean_distance": float(d.mean()), "distances": d.tolist(), "samples": int(run.state.samples)})
        finally:
            run.task.close()
    rows.sort(key=lambda r: selection_key(r["inserted"] / r["conditions"], r["mean_distance"]))
    return {"task": task_name, "chosen": rows[0]["run"],
            "rule": f"most training conditions with the policy mean's final distance < {INSERTED}, "
                    "then the lowest mean final distance",
            "training_samples": sum(r["samples"] for r in rows),
            "selection_samples": sum(r["conditions"] for r in rows), "runs": rows}
