"""Sampling on Ray (the optional ``gpskit[ray]`` extra; docs/ray.md): :class:`RaySampler` gives the
process pool's batches bit for bit on long-lived Ray actors, each of which builds the task once;
a dead actor is replaced and its chunk redrawn with the same seeds. Ray is the caller's where it
started one (``ray.init``, :func:`ray_session`), else a local one the sampler starts and stops."""

from __future__ import annotations

import contextlib
import logging
import os
import socket

from gpskit.sampling import MAX_WORKER_FAILURES, Sampler, _safe_rollout, split_seeds
from gpskit.threads import apply_threads, chosen_threads

log = logging.getLogger(__name__)

#: How to get Ray, in the one line the Ray options print when it is missing.
INSTALL_HINT = "install the optional extra: pip install 'gpskit[ray]' (or pip install ray)"


def require_ray(what: str = "sampler: 'ray'"):
    """The ``ray`` module, or a one-line ValueError naming ``what`` and how to install Ray."""
    try:
        import ray
    except ImportError:
        raise ValueError(f"{what} needs Ray, which is not installed; {INSTALL_HINT}") from None
    return ray


def lost_worker_errors(ray) -> tuple[type[BaseException], ...]:
    """Ray's exceptions for a worker, actor or node that died (not for an error raised by our code)."""
    names = ("RayActorError", "ActorUnavailableError", "WorkerCrashedError", "NodeDiedError",
             "ObjectLostError", "OwnerDiedError", "LocalRayletDiedError")
    return tuple(getattr(ray.exceptions, n) for n in names if hasattr(ray.exceptions, n))


@contextlib.contextmanager
def ray_session(address: str | None = None, num_cpus: int | None = None, what: str = "--ray-address"):
    """Ray for the duration of a command: connect to ``address`` (``ray://head:10001``, ``auto``), or
    start a local Ray of ``num_cpus`` CPUs, and shut it down after; a Ray already started is left running."""
    ray = require_ray(what)
    if ray.is_initialized():
        yield ray
        return
    if address:
        _check_reachable(address, what)
    where = dict(address=address) if address else dict(num_cpus=num_cpus, include_dashboard=False)
    try:
        ray.init(**where, log_to_driver=False, logging_level=logging.WARNING)
    except (ConnectionError, RuntimeError, ValueError) as err:
        msg = " ".join(str(err).split())[:200]
        raise ValueError(f"{what}: could not {'connect to Ray at ' + repr(address) if address else 'start a local Ray'} "
                         f"({msg})") from None
    try:
        yield ray
    finally:
        ray.shutdown()


def _check_reachable(address: str, what: str, timeout: float = 5.0) -> None:
    """Refuse at once a HOST:PORT (or ray://HOST:PORT) where nothing listens, which Ray itself
    would retry for minutes; other addresses (``auto``, ``local``) are left to Ray."""
    hostport = address[len("ray://"):] if address.startswith("ray://") else address
    host, sep, port = hostport.rpartition(":")
    if not sep or not port.isdigit():
        return
    try:
        socket.create_connection((host.strip("[]") or "localhost", int(port)), timeout=timeout).close()
    except OSError as err:
        raise ValueError(f"{what}: nothing answers at {address!r} ({err.strerror or err}); start the cluster's head "
                         "with `ray start --head` and give the address it prints") from None


class _RolloutWorker:
    """The body of a sampling actor: one task, built once, for every chunk it is sent."""

    def __init__(self, task_factory, threads):
        apply_threads(threads)
        self.task = task_factory()

    def run(self, actor, condition, seeds, noisy, observe):
        return [_safe_rollout(self.task, actor, condition, s, noisy, observe) for s in seeds]

    def pid(self) -> int:
        return os.getpid()


class RaySampler(Sampler):
    """Sampler whose chunks of rollouts run on ``workers`` long-lived Ray actors (1 CPU each)."""

    def __init__(self, task_factory, workers: int = 2, max_failures: int = 5,
                 max_worker_failures: int = MAX_WORKER_FAILURES):
        super().__init__(task_factory, workers=workers, max_failures=max_failures,
                         max_worker_failures=max_worker_failures)
        self._ray = require_ray()
        self._actor_class = self._ray.remote(num_cpus=1)(_RolloutWorker)
        self._actors: list = []
        self._started_ray = False

    def _new_actor(self):
        return self._actor_class.remote(self.task_factory, chosen_threads())

    def _start(self) -> None:
        ray = self._ray
        if not ray.is_initialized():
            ray.init(num_cpus=self.workers, include_dashboard=False, log_to_driver=False, logging_level=logging.WARNING)
            self._started_ray = True
        cpus = ray.cluster_resources().get("CPU", 0)
        if cpus < self.workers:
            log.warning("sampler: %d Ray workers need %d CPUs but the Ray cluster has %g; sampling waits until "
                        "it has them (an autoscaling cluster adds nodes; a fixed one needs fewer --workers)",
                        self.workers, self.workers, cpus)
        self._actors = [self._new_actor() for _ in range(self.workers)]

    def _replace(self, i: int, err: BaseException, seeds) -> None:
        if getattr(err, "actor_init_failed", False):
            # Not a lost worker: building the task failed, and would fail again.
            lines = [ln.strip() for ln in str(err).strip().splitlines() if ln.strip()]
            why = lines[-1][:300] if lines else type(err).__name__
            raise ValueError(f"sampler: a Ray worker could not build the task ({why})") from None
        self.worker_lost(err, seeds)
        with contextlib.suppress(Exception):
            self._ray.kill(self._actors[i], no_restart=True)
        self._actors[i] = self._new_actor()

    def _run(self, actor, condition, seeds, noisy, observe):
        ray = self._ray
        if not self._actors:
            self._start()
        lost = lost_worker_errors(ray)
        actor_ref = ray.put(actor)      # one copy in the object store for every worker
        pending = dict(enumerate(split_seeds(seeds, self.workers)))
        done: dict[int, list] = {}
        while pending:
            refs = {i: self._actors[i].run.remote(actor_ref, condition, chunk, noisy, observe)
                    for i, chunk in pending.items()}
            for i, ref in refs.items():
                try:
                    done[i] = ray.get(ref)
                except lost as err:
                    self._replace(i, err, pending[i])
            pending = {i: c for i, c in pending.items() if i not in done}
        return [r for i in sorted(done) for r in done[i]]

    def worker_pids(self) -> list[int]:
        """The process ids of the sampling actors (starting them if they are not running)."""
        if not self._actors:
            self._start()
        return self._ray.get([a.pid.remote() for a in self._actors])

    def close(self) -> None:
        for a in self._actors:
            with contextlib.suppress(Exception):
                self._ray.kill(a, no_restart=True)
        self._actors = []
        if self._started_ray:
            self._ray.shutdown()
            self._started_ray = False
        super().close()

