"""The `ogc-ref` command: a thin layer over the library.

Each subcommand lives in its own module here with two functions:
`add_parser(subparsers)` declares it, and the parser's `func` default runs it and returns an
exit code. `main` wires the modules listed in COMMANDS and runs every command with one BLAS
thread (`threads.limit_threads`).
"""

from __future__ import annotations

import argparse
import contextlib
import importlib
import signal
import sys
import threading

# Module names under ogc_ref.cli, in the order `ogc-ref --help` lists them.
COMMANDS = ["golden", "data", "show", "flow", "train", "icp", "eval", "export", "baselines", "demo"]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="ogc-ref",
        description="OGC (Song & Yang, NeurIPS 2022) in NumPy: unsupervised 3D object segmentation "
        "from the rigid dynamics of point clouds, on a CPU.",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMANDS:
        importlib.import_module(f"ogc_ref.cli.{name}").add_parser(sub)
    return parser


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    from ogc_ref.threads import WorkerDied, limit_threads

    try:
        # Every command with one BLAS/OpenMP thread per runtime (env OGC_REF_BLAS_THREADS), as its
        # worker processes have: faster here (threads.py says why), and the numbers of a command
        # do not depend on the machine's thread count or on --jobs.
        with limit_threads(), _sigterm_unwinds():
            return int(args.func(args) or 0)
    except (ValueError, FileNotFoundError, PermissionError, WorkerDied) as e:
        print(f"ogc-ref {args.command}: error: {e}", file=sys.stderr)
        return 2
    except BrokenPipeError:  # `ogc-ref ... | head`: the reader left; not an error of ours
        sys.stderr.close()
        return 0


@contextlib.contextmanager
def _sigterm_unwinds():
    """SIGTERM (`kill`, `timeout`, a batch scheduler's time limit) ends the command as Ctrl-C does:
    it raises SystemExit(143) here, so the with blocks unwind, and worker pools terminate their
    processes instead of leaving them behind, each with its copy of the data. By default the
    signal ends only this process. Checkpoints already written stay (`--resume`). The previous
    handler comes back afterwards (main() may run inside another program, e.g. the tests)."""
    if threading.current_thread() is not threading.main_thread():  # signals only reach that one
        yield
        return

    def stop(signum, frame):
        raise SystemExit(128 + signum)

    previous = signal.signal(signal.SIGTERM, stop)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


if __name__ == "__main__":
    sys.exit(main())
