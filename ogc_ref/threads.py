"""One thread per BLAS/OpenMP runtime in this process, and worker pools whose processes do the same.

Measured on the 2-core machine: the network's many small and very tall matmuls do not
parallelise (a lite-network step costs 0.66 s CPU with one OpenBLAS thread, 1.48 s with two), and
with two jobs at once unlimited threads busy-wait: a 3-epoch training took 48.9 s instead of 16.

threadpool_limits only reaches the runtimes already loaded, so every library that brings one
(numpy's and scipy's OpenBLAS, scikit-learn's OpenMP) is imported first.
"""

from __future__ import annotations

import contextlib
import os

__all__ = ["limit_threads", "worker_pool", "ordered_map"]


def limit_threads(n=None):
    """Limit every BLAS/OpenMP runtime to n threads (default: env OGC_REF_BLAS_THREADS, else 1).

    Returns the threadpoolctl limiter; use it as a context manager, or call it once for the whole
    process (a worker's initializer)."""
    import numpy  # noqa: F401
    import scipy.linalg  # noqa: F401
    import scipy.spatial  # noqa: F401
    import sklearn.cluster  # noqa: F401
    from threadpoolctl import threadpool_limits

    n = int(os.environ.get("OGC_REF_BLAS_THREADS", "1")) if n is None else int(n)
    if n < 1:
        raise ValueError(f"threads must be >= 1, got {n}")
    return threadpool_limits(n)


def worker_pool(n, initializer=None, initargs=()):
    """A pool of n spawned worker processes, each limited to one BLAS/OpenMP thread (the workers
    already fill the cores). Spawned, not forked: a fork would copy this process's thread pools.
    initializer(*initargs), if given, then runs once in each worker (e.g. to keep data that every
    task needs, so that the tasks need not carry it)."""
    import functools
    import multiprocessing

    return multiprocessing.get_context("spawn").Pool(
        n, initializer=functools.partial(_init_worker, initializer, initargs)
    )


def _init_worker(initializer, initargs):
    limit_threads()
    if initializer is not None:
        initializer(*initargs)


@contextlib.contextmanager
def ordered_map(fn, tasks, jobs, n_tasks):
    """`with ordered_map(fn, tasks, jobs, n_tasks) as results:` fn over tasks, results in task order.

    With jobs > 1 and more than one task, in min(jobs, n_tasks) worker processes (`worker_pool`,
    terminated on leaving the block, also on an error); otherwise here, one task after another.
    fn must be picklable (module level) and its results must not depend on the process."""
    if jobs > 1 and n_tasks > 1:
        with worker_pool(min(jobs, n_tasks)) as pool:  # Pool.__exit__ terminates the workers
            yield pool.imap(fn, tasks)
    else:
        yield map(fn, tasks)
