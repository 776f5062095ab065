"""Module-level tasks for the worker-pool tests (tests/test_threads.py).

Spawned workers unpickle a task function by importing its module, so the tasks live here, in a
module the workers can import (`tests.pool_tasks`, from the checkout), and not in the test module
itself, which would bring pytest into every worker.
"""

import os
import signal
import threading
import time

_GIVEN = {}  # in a worker: what `remember` was given, once


def square_late(x):
    """(x*x, the worker's pid), the earlier tasks slower: results arrive out of task order."""
    time.sleep(0.05 * (6 - x) if x < 6 else 0.0)
    return x * x, os.getpid()


def die_on(x):
    """x, except that the task x == 1 ends its process at once (as the out-of-memory killer would),
    and x == 0 takes long (a task still running when another worker dies)."""
    if x == 1:
        os._exit(1)
    time.sleep(120.0 if x == 0 else 0.0)
    return x


def sleep(seconds):
    time.sleep(seconds)
    return seconds


def remember(value):
    """A worker initializer: keeps value for `given`."""
    _GIVEN["value"] = value


def given(_):
    """What the worker's initializer kept, and the worker's BLAS/OpenMP thread counts."""
    from threadpoolctl import threadpool_info

    return _GIVEN.get("value"), sorted({i["num_threads"] for i in threadpool_info()}), os.getpid()


def kill_a_worker_when_it_starts(poll=0.05):
    """SIGKILL the first child process of this process as soon as there is one (in a thread), as
    the kernel's out-of-memory killer would. Returns the thread; its `killed` list gets the pid."""
    import multiprocessing

    def kill():
        while not t.killed:
            for p in multiprocessing.active_children():
                os.kill(p.pid, signal.SIGKILL)
                t.killed.append(p.pid)
                break
            time.sleep(poll)

    t = threading.Thread(target=kill, daemon=True)
    t.killed = []
    t.start()
    return t
