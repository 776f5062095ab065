"""One thread per BLAS/OpenMP runtime in this process, and worker pools whose processes do the same.

Measured on the 2-core machine: the network's many small and very tall matmuls do not
parallelise (a lite-network step costs 0.66 s CPU with one OpenBLAS thread, 1.48 s with two), and
with two jobs at once unlimited threads busy-wait: a 3-epoch training took 48.9 s instead of 16.

threadpool_limits only reaches the runtimes already loaded, so every library that brings one
(numpy's and scipy's OpenBLAS, scikit-learn's OpenMP) is imported first.

The thread count can change the last bits: seen with NumPy 2.4.6 (OpenBLAS 0.3.31), a matmul on two
threads rounds differently from one on one thread, and training amplifies that. So a run in
worker processes (one thread each, or OGC_REF_BLAS_THREADS) equals a run here only when this
process has the same limit, which `ogc_ref.cli.main` sets for every command.

A worker process can die without a word (the kernel's out-of-memory killer sends SIGKILL):
multiprocessing.Pool then starts another one and waits forever for the lost result. The pools
here are concurrent.futures process pools, which notice the death and fail every pending task;
`worker_pool` turns that into `WorkerDied`, a clear error, instead of a hang.
"""

from __future__ import annotations

import contextlib
import os

__all__ = ["limit_threads", "worker_pool", "ordered_map", "WorkerDied"]


class WorkerDied(RuntimeError):
    """A worker process of `worker_pool` died before returning a result, which is then lost."""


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


@contextlib.contextmanager
def worker_pool(n, initializer=None, initargs=(), *, what):
    """`with worker_pool(n, what=...) as pool:` n spawned worker processes, a
    concurrent.futures.ProcessPoolExecutor (`pool.submit(fn, *args)` -> Future), each process
    limited to one BLAS/OpenMP thread (the workers already fill the cores). Spawned, not forked: a
    fork would copy this process's thread pools. initializer(*initargs), if given, then runs once
    in each worker (e.g. to keep data that every task needs, so that the tasks need not carry it).

    what: what the workers run, for the error message (e.g. "scene flow of split train").
    If a worker dies (killed by the system), the executor fails every task not finished with
    BrokenProcessPool, which `future.result()` raises in the block and leaving the block turns into
    `WorkerDied`. Leaving the block on any error (also KeyboardInterrupt, WorkerDied of an inner
    pool) cancels the tasks not started and terminates the workers at once, without waiting for
    the running tasks; leaving it normally waits for the running tasks (and cancels the others).

    The block must not cancel futures itself: when the workers end while a future cancelled from
    outside is still queued, Python 3.11's executor manager thread dies with InvalidStateError
    (8 runs in 10 here with executor.map, whose iterator cancels its futures when closed early, so
    `ordered_map` does not use it; not seen with 3.12, 3.13). shutdown(cancel_futures=True) cancels
    them in that thread, which is safe.
    """
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor
    from concurrent.futures.process import BrokenProcessPool

    pool = ProcessPoolExecutor(
        n, mp_context=multiprocessing.get_context("spawn"), initializer=_init_worker,
        initargs=(initializer, initargs),
    )
    try:
        yield pool
        pool.shutdown(wait=True, cancel_futures=True)
    except BrokenProcessPool as e:
        _stop(pool)
        raise WorkerDied(
            f"a worker process died while running {what}, so its result is lost: it was killed, "
            "perhaps by the system for lack of memory (or it could not start: see any traceback "
            "above). Rerun with --jobs 1 (jobs=1 from Python) or fewer jobs, which hold less in "
            "memory at once; `ogc-ref train` and `ogc-ref demo` continue from their checkpoints "
            "with --resume."
        ) from e
    except BaseException:
        _stop(pool)
        raise


def _stop(pool):
    """Cancel the pool's tasks not started and terminate its workers now (running tasks are lost)."""
    terminate = getattr(pool, "terminate_workers", None)  # Python >= 3.14
    if terminate is not None:
        terminate()
        return
    # Python < 3.14 has no public way to end the workers: shutdown(wait=False) lets the running
    # tasks run on, and the interpreter's exit then waits for them. So the processes are taken
    # from the private _processes ({pid: Process}; shutdown drops it, hence read first), guarded
    # in case a version lacks it. Terminated workers are then noticed by the executor's manager
    # thread, which fails their tasks and reaps the processes.
    procs = list((getattr(pool, "_processes", None) or {}).values())
    pool.shutdown(wait=False, cancel_futures=True)
    for p in procs:
        with contextlib.suppress(OSError, ValueError):  # already ended or closed
            p.terminate()


def _init_worker(initializer, initargs):
    import signal

    # Ctrl-C reaches every process of the terminal's group: the parent alone handles it (it ends
    # the workers, `_stop`), so a worker does not print a traceback of its own
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    limit_threads()
    if initializer is not None:
        initializer(*initargs)


@contextlib.contextmanager
def ordered_map(fn, tasks, jobs, n_tasks, *, what):
    """`with ordered_map(fn, tasks, jobs, n_tasks, what=...) as results:` fn over tasks, results in
    task order.

    With jobs > 1 and more than one task, in min(jobs, n_tasks) worker processes (`worker_pool`:
    every task is submitted at once, chunks of one task; the workers are terminated on leaving the
    block on an error, and a dead worker raises WorkerDied, `what` saying what was running);
    otherwise here, one task after another. fn must be picklable (module level) and its results
    must not depend on the process."""
    if jobs > 1 and n_tasks > 1:
        with worker_pool(min(jobs, n_tasks), what=what) as pool:
            yield _results_in_order([pool.submit(fn, t) for t in tasks])
    else:
        yield map(fn, tasks)


def _results_in_order(futures):
    """The futures' results, first to last; each future is dropped once its result is yielded (so
    the results already consumed are not kept alive here). Never cancels: see `worker_pool`."""
    import collections

    queue = collections.deque(futures)
    while queue:
        yield queue.popleft().result()
