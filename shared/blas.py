"""How many threads NumPy's BLAS (OpenBLAS) may use in a process of ours: one, unless told.

OpenBLAS splits a large enough product (fusion's 3x3 by 3xN cloud transform at 100,000 points)
over one thread per core, and its worker threads then spin, waiting for the next job, for about
0.1 s before they sleep. A service that calls it ten times a second keeps them spinning for ever:
measured on a 2-core machine, fusing 100,000 points x 20 boxes at 10 Hz took 106 % of a core with
OpenBLAS's two threads and 6-10 % with one, the fusion itself as fast (median 5.7 against 5.7-6.5
ms), and in the simulated stack fusion's spinning worker alone took 57 % of a core from everything
else. Nothing of ours gains from more: the products are small or a single call.

The service runner applies ``blas_threads`` (default 1) with :func:`limit_threads`, through
threadpoolctl, to the BLAS that NumPy has loaded. torch and ONNX Runtime keep their own pools (the
detector's ``threads`` setting).
"""
from __future__ import annotations

import logging
import os

log = logging.getLogger("cabbage.blas")

ENV = "CABBAGE_BLAS_THREADS"


class BlasThreadsError(ValueError):
    """``CABBAGE_BLAS_THREADS`` (or a count given) is no whole number of threads >= 0."""


def limit_threads(n: int) -> list[dict]:
    """Let NumPy's BLAS use ``n`` threads in this process from now on (0: leave its own count).

    Loads NumPy if it is not yet. Returns what threadpoolctl found of the BLAS libraries loaded
    (after the change). The environment is left alone: a process started from this one (``cabbage
    up``'s services) applies its own setting.
    """
    if n < 0:
        raise BlasThreadsError(f"BLAS threads: want 0 (the library's default) or more, got {n}")
    if n == 0:
        return []
    import numpy  # noqa: F401  (its BLAS is the one to cap; loaded already in every service)
    from threadpoolctl import threadpool_info, threadpool_limits

    before = {i["filepath"]: i["num_threads"] for i in threadpool_info() if i["user_api"] == "blas"}
    threadpool_limits(limits=n, user_api="blas")
    after = [i for i in threadpool_info() if i["user_api"] == "blas"]
    for i in after:
        log.debug("BLAS %s (%s): %d thread(s), was %s", i["internal_api"], i["prefix"], i["num_threads"],
                  before.get(i["filepath"], "?"))
        if i.get("threading_layer") == "openmp":
            # an OpenMP build takes the count per calling thread: the workers started later (the
            # subscribers, where fusion runs) keep OMP_NUM_THREADS's; pip's wheels are pthreads builds
            log.warning("BLAS %s is an OpenMP build: the cap to %d thread(s) holds for this thread only; "
                        "set OMP_NUM_THREADS=%d in the service's environment", i["filepath"], n, n)
    return after


def threads_from_env(default: int = 1) -> int:
    """``CABBAGE_BLAS_THREADS`` as a count: the services' ``blas_threads`` for a command of ours
    that runs as one (the virtual Mid-40)."""
    raw = os.environ.get(ENV, "").strip()
    if not raw:
        return default
    try:
        n = int(raw)
    except ValueError:
        raise BlasThreadsError(f"{ENV}={raw!r}: want a whole number of threads (0: the library's default)") from None
    if n < 0:
        raise BlasThreadsError(f"{ENV}={raw!r}: want 0 (the library's default) or more")
    return n
