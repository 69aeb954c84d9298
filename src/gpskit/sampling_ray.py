"""Sampling on Ray (the optional ``gpskit[ray]`` extra), for when one machine is not enough.

``RaySampler`` has the interface and the results of :class:`gpskit.sampling.Sampler`: rollouts
are split into ``workers`` chunks, each a Ray task that builds the task from the (picklable)
factory and runs its seeds. The caller starts Ray (``ray.init(...)``) or lets the first sample
start a local instance. Each task runs its math on the thread count
:func:`gpskit.threads.set_threads` chose in the calling process (Ray's worker defaults if it was
never called).
"""

from __future__ import annotations

from gpskit.sampling import Sampler, _rollouts_worker
from gpskit.threads import apply_threads, chosen_threads


def _require_ray():
    try:
        import ray
    except ImportError:
        raise ValueError("sampler: 'ray' needs the optional dependency; install gpskit[ray] "
                         "(pip install ray)") from None
    return ray


def _ray_rollouts_worker(threads, args):
    apply_threads(threads)
    return _rollouts_worker(args)


class RaySampler(Sampler):
    """Sampler whose chunks of rollouts run as Ray tasks."""

    def __init__(self, task_factory, workers: int = 2, max_failures: int = 5):
        super().__init__(task_factory, workers=workers, max_failures=max_failures)
        ray = _require_ray()
        self._remote = ray.remote(_ray_rollouts_worker)

    def _run(self, actor, condition, seeds, noisy, observe):
        import numpy as np
        import ray

        if not ray.is_initialized():
            ray.init(num_cpus=self.workers, include_dashboard=False, log_to_driver=False)
        chunks = [c for c in np.array_split(np.asarray(seeds), min(self.workers, len(seeds))) if len(c)]
        threads = chosen_threads()
        refs = [self._remote.remote(threads, (self.task_factory, actor, condition, [int(s) for s in c], noisy,
                                              observe))
                for c in chunks]
        return [r for part in ray.get(refs) for r in part]
