"""Rollouts and sample batches, serial or in a process pool: each rollout draws its noise from
``default_rng(seed)`` before it starts, so a seed gives the same trajectory on every sampler."""

from __future__ import annotations

import logging
from concurrent.futures import ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass
from typing import Callable, Sequence

import numpy as np

from gpskit._checks import check_integer
from gpskit.tasks.base import SimulationError, Task
from gpskit.threads import apply_threads, chosen_threads

log = logging.getLogger(__name__)


@dataclass(frozen=True, eq=False)
class Trajectory:
    """One rollout: X [T, dX], U [T, dU], O [T, dO], its metric and seed, whether it succeeded
    (:meth:`Task.success`; else ``None``) and the env's return (:meth:`Task.episode_return`; else NaN)."""

    X: np.ndarray
    U: np.ndarray
    O: np.ndarray
    distance: float
    condition: int
    seed: int
    success: bool | None = None
    ret: float = float("nan")


@dataclass(frozen=True, eq=False)
class SampleBatch:
    """N rollouts of one condition: X [N, T, dX], U [N, T, dU], O [N, T, dO], distance [N], and
    success [N] and the env's returns [N] where the task has them (else ``None``)."""

    X: np.ndarray
    U: np.ndarray
    O: np.ndarray
    distance: np.ndarray
    condition: int
    seeds: np.ndarray
    failed_seeds: tuple[int, ...] = ()
    success: np.ndarray | None = None
    returns: np.ndarray | None = None

    @property
    def N(self) -> int:
        return self.X.shape[0]

    @property
    def solved(self) -> bool:
        """Every rollout succeeded by the task's success test (never for a task without one)."""
        return self.success is not None and bool(np.all(self.success))

    @property
    def success_share(self) -> float | None:
        """The share of the rollouts that succeeded by the task's success test (None without one)."""
        return None if self.success is None else float(np.mean(self.success))

    @classmethod
    def stack(cls, trajs: Sequence[Trajectory], failed_seeds: Sequence[int] = ()) -> "SampleBatch":
        if not trajs:
            raise ValueError("trajs: need at least one trajectory")
        returns = np.array([t.ret for t in trajs])
        if np.all(np.isnan(returns)):
            returns = None
        return cls(
            X=np.stack([t.X for t in trajs]), U=np.stack([t.U for t in trajs]),
            O=np.stack([t.O for t in trajs]), distance=np.array([t.distance for t in trajs]),
            condition=trajs[0].condition, seeds=np.array([t.seed for t in trajs]),
            failed_seeds=tuple(failed_seeds), returns=returns,
            success=(None if any(t.success is None for t in trajs)
                     else np.array([t.success for t in trajs], dtype=bool)),
        )


def rollout(task: Task, actor, condition: int, seed: int | None, noisy: bool = True,
            observe: bool = False) -> Trajectory:
    """One episode of ``task`` from ``condition`` under ``actor`` (``actor.act(t, x, noise)``; with
    ``observe`` given the observation instead of the state). ``seed`` fixes the noise (``noisy=False``
    or ``seed=None``: the mean); :class:`SimulationError` when the simulation goes unstable."""
    condition = task.check_condition(condition)
    T, dU = task.T, task.dU
    noise = np.random.default_rng(seed).standard_normal((T, dU)) if (noisy and seed is not None) else None
    x, o = task.reset(condition)
    X = np.empty((T, task.dX))
    U = np.empty((T, dU))
    O = np.empty((T, task.dO))
    for t in range(T):
        X[t], O[t] = x, o
        u = actor.act(t, o if observe else x, None if noise is None else noise[t])
        if not np.all(np.isfinite(u)):
            raise SimulationError(f"non-finite action at step {t} (condition {condition}, seed {seed})")
        U[t] = u
        if t < T - 1:
            x, o = task.step(u)
    ok = task.success(X)
    ret = task.episode_return()
    return Trajectory(X, U, O, float(task.distance(X)), condition, -1 if seed is None else int(seed),
                      None if ok is None else bool(ok), float("nan") if ret is None else float(ret))


#: Deaths of sampling workers one sampler survives (each replaced, its rollouts redrawn with the
#: same seeds) before it stops the run.
MAX_WORKER_FAILURES = 3


class WorkersLostError(RuntimeError):
    """Sampling workers died more often than a run survives; the run stops at its last checkpoint."""


def split_seeds(seeds: Sequence[int], workers: int) -> list[list[int]]:
    """The chunks of ``seeds`` (in order, as even as they go) that ``workers`` workers run."""
    return [[int(s) for s in c] for c in np.array_split(np.asarray(seeds), min(workers, len(seeds))) if len(c)]


#: The task of a pool worker process, built once by :func:`_init_pool_worker`.
_POOL_TASK: Task | None = None


def _init_pool_worker(threads, task_factory) -> None:
    global _POOL_TASK
    apply_threads(threads)
    _POOL_TASK = task_factory()


def _pool_rollouts(args):
    actor, condition, seeds, noisy, observe = args
    return [_safe_rollout(_POOL_TASK, actor, condition, s, noisy, observe) for s in seeds]


def _safe_rollout(task, actor, condition, seed, noisy, observe):
    try:
        return rollout(task, actor, condition, seed, noisy, observe)
    except SimulationError as err:
        return err


class Sampler:
    """Draws N rollouts per condition, serially or in a process pool whose processes build the task
    once and use this process's thread count. A dead pool is replaced and the batch drawn again with
    the same seeds, up to ``max_worker_failures`` times in the sampler's life (then
    :class:`WorkersLostError`); unstable rollouts are logged, listed in ``failed_seeds`` and
    replaced by fresh seeds, up to ``max_failures`` per batch (then :class:`SimulationError`)."""

    def __init__(self, task_factory: Callable[[], Task], workers: int = 1, max_failures: int = 5,
                 max_worker_failures: int = MAX_WORKER_FAILURES):
        self.task_factory = task_factory
        self.workers = check_integer("workers", workers, 1)
        self.max_failures = max_failures
        self.max_worker_failures = check_integer("max_worker_failures", max_worker_failures, 0)
        #: Workers that died during this sampler's life (each replaced, its rollouts redrawn).
        self.worker_failures = 0
        self._task: Task | None = None
        self._pool: ProcessPoolExecutor | None = None

    @property
    def task(self) -> Task:
        if self._task is None:
            self._task = self.task_factory()
        return self._task

    def _run(self, actor, condition, seeds, noisy, observe):
        if self.workers == 1 or len(seeds) == 1:
            return [_safe_rollout(self.task, actor, condition, s, noisy, observe) for s in seeds]
        jobs = [(actor, condition, chunk, noisy, observe) for chunk in split_seeds(seeds, self.workers)]
        while True:
            if self._pool is None:
                self._pool = ProcessPoolExecutor(self.workers, initializer=_init_pool_worker,
                                                 initargs=(chosen_threads(), self.task_factory))
            try:
                return [r for part in self._pool.map(_pool_rollouts, jobs) for r in part]
            except BrokenProcessPool as err:
                self._pool.shutdown(wait=False, cancel_futures=True)
                self._pool = None
                self.worker_lost(err, seeds)

    def trial(self, actor, condition: int) -> Trajectory | None:
        """One noiseless rollout (a line search's trial); None, logged, if it went unstable."""
        r = self._run(actor, condition, [0], False, False)[0]
        if isinstance(r, Trajectory):
            return r
        log.warning("a trial rollout of condition %d went unstable (%s); scored as infinite cost", condition, r)
        return None

    def worker_lost(self, err: BaseException, seeds) -> None:
        """Count a worker that died while running ``seeds``; stop the run past the limit."""
        self.worker_failures += 1
        why = " ".join(str(err).split())[:160]
        if self.worker_failures > self.max_worker_failures:
            raise WorkersLostError(f"sampler: {self.worker_failures} sampling workers died (more than the "
                                   f"{self.max_worker_failures} a run survives; last: {type(err).__name__}: {why})")
        log.warning("sampler: a sampling worker died (%s: %s); starting another, which redraws seeds %s",
                    type(err).__name__, why, [int(s) for s in seeds])

    def sample(self, actor, condition: int, seeds: Sequence[int], noisy: bool = True,
               observe: bool = False) -> SampleBatch:
        """Rollouts for each seed; unstable ones are replaced by seeds counting up from max(seeds)+1."""
        seeds = [int(s) for s in seeds]
        good: list[Trajectory] = []
        failed: list[int] = []
        pending, next_seed = seeds, max(seeds) + 1
        while pending:
            for s, r in zip(pending, self._run(actor, condition, pending, noisy, observe)):
                if isinstance(r, Trajectory):
                    good.append(r)
                    continue
                failed.append(s)
                log.warning("rollout seed %d of condition %d went unstable (%s)", s, condition, r)
                if len(failed) > self.max_failures:
                    raise SimulationError(f"{len(failed)} rollouts of condition {condition} went unstable "
                                          f"(last: {r}); stopping")
            need = len(seeds) - len(good)
            pending = list(range(next_seed, next_seed + need))
            next_seed += need
        return SampleBatch.stack(good, failed)

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown()
            self._pool = None
        if self._task is not None:
            self._task.close()
            self._task = None
