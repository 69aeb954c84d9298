"""Thread counts of the math libraries (BLAS/LAPACK under numpy and scipy, OpenMP, torch): the
matrices are small, so threads gain little and slow processes that share the cores. The command
sets them (``--threads``, else ``GPSKIT_THREADS``, else 1); importing gpskit sets nothing
(docs/architecture.md, "Threads")."""

from __future__ import annotations

import contextlib
import os
import sys

from gpskit._checks import check_integer

#: The environment variable the command reads when ``--threads`` is not given.
ENV = "GPSKIT_THREADS"
#: The command's count when neither ``--threads`` nor ``GPSKIT_THREADS`` is given.
DEFAULT = 1
#: What the libraries read when they are loaded: libraries loaded later in this process (torch
#: imported after the call, scipy's own OpenBLAS) and child processes start with the count.
ENV_VARS = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "BLIS_NUM_THREADS",
            "VECLIB_MAXIMUM_THREADS", "NUMEXPR_NUM_THREADS")

_chosen: int | None = None


def threads_from_env(default: int = DEFAULT) -> int:
    """The count ``GPSKIT_THREADS`` asks for, ``default`` when it is unset or empty."""
    text = os.environ.get(ENV, "").strip()
    if not text:
        return default
    try:
        n = int(text)
    except ValueError:
        raise ValueError(f"{ENV}: expected an integer >= 1, got {text!r}") from None
    return check_integer(ENV, n, 1)


def set_threads(n: int) -> None:
    """Run the math libraries of this process, and of the processes it starts, on ``n`` threads:
    those loaded (threadpoolctl, torch's pools; torch's inter-op count only before its first use)
    and, through the environment, those loaded later and child processes."""
    global _chosen
    n = check_integer("threads", n, 1)
    for var in ENV_VARS:
        os.environ[var] = str(n)
    from threadpoolctl import threadpool_limits

    threadpool_limits(limits=n)
    torch = sys.modules.get("torch")
    if torch is not None:
        torch.set_num_threads(n)
        if torch.get_num_interop_threads() != n:
            with contextlib.suppress(RuntimeError):
                torch.set_num_interop_threads(n)
    _chosen = n


def chosen_threads() -> int | None:
    """The count of the last :func:`set_threads` in this process, None if it was never called."""
    return _chosen


def apply_threads(n: int | None) -> None:
    """:func:`set_threads` in a worker process, unless ``n`` is None or already set here."""
    if n is not None and n != _chosen:
        set_threads(n)
