"""Where a command may write: the one check of every output folder and file of the commands.

`output_dir` and `output_file` refuse, before any work, a target inside the bundled data or the
installed package, over an input, a file where a folder is meant (or the reverse), an unwritable
place and (with `fresh`) a folder that already holds something. They record what the command is
about to create; `ogc_ref.cli.main` calls `undo` when the command fails, which removes it again
unless it holds something to resume from (`keep`), so a failed command leaves nothing
half-written behind.
"""

from __future__ import annotations

import errno
import os
import shutil
import time
from pathlib import Path

__all__ = ["OutputError", "output_dir", "output_file", "check_name", "undo", "commit"]


class OutputError(ValueError):
    """An output path a command refuses to write."""


# (path, its nearest existing ancestor, its entries when checked (None: it did not exist), keep())
# of every output of the running command
_PENDING: list = []


def _protected() -> list[Path]:
    """Folders no command writes into: the package itself and its bundled data."""
    from ogc_ref import paths

    roots = [Path(paths.__file__).resolve().parent]
    try:
        roots.append(paths.tiny_data().resolve())
    except FileNotFoundError:  # a wheel without its data: only the package itself is protected
        pass
    return roots


def _inside(p: Path, root: Path) -> bool:
    return p == root or root in p.parents


def _check_target(path, what: str, inputs) -> tuple[Path, Path]:
    """(the resolved path, its nearest existing ancestor) after the checks every output gets."""
    if path is None or str(path).strip() == "":
        raise OutputError(f"{what}: an empty path; name the folder or file to write")
    p = Path(path).expanduser().resolve()
    for root in _protected():
        if _inside(p, root):
            raise OutputError(f"{what} {path} is inside the installed ogc-ref ({root}), which is never "
                              "written to; choose a folder elsewhere")
    for inp in inputs:
        if inp is not None and str(inp) and _inside(Path(inp).expanduser().resolve(), p):
            raise OutputError(f"{what} {path} is (or holds) {inp}, an input of this command, which is never "
                              "overwritten")
    # the nearest folder that exists must be one we may create entries in (an existing file is
    # replaced by a new one beside it: atomic writes), unless the target is an existing folder
    anc = p.parent
    while not anc.exists():
        anc = anc.parent
    if not anc.is_dir():
        raise OutputError(f"{what} {path}: {anc} is a file, not a folder")
    if not p.is_dir() and not os.access(anc, os.W_OK | os.X_OK):
        raise PermissionError(errno.EACCES, "not writable", str(anc))
    return p, anc


def output_dir(path, *, what="--out", inputs=(), fresh=False, keep=None, record=True) -> Path:
    """The output folder `path`, checked (see the module doc). fresh: it must be absent or empty
    (a generator's). keep(path) -> bool: on failure, whether what the command wrote there is kept
    (e.g. a checkpoint to resume from); by default it is removed. record=False: only the checks
    (the command changes the folder before it writes). Returns the Path as given."""
    p, anc = _check_target(path, what, inputs)
    if p.exists() and not p.is_dir():
        raise OutputError(f"{what} {path} is a file, not a folder")
    if fresh and p.is_dir() and any(p.iterdir()):
        raise OutputError(f"{what} {path} is not empty; a new set is written into a new or empty folder")
    if p.is_dir() and not os.access(p, os.W_OK | os.X_OK):
        raise PermissionError(errno.EACCES, "not writable", str(path))
    if record:
        if not _PENDING:
            _STARTED[0] = time.time()
        _PENDING.append((p, anc, set(p.iterdir()) if p.is_dir() else None, keep))
    return Path(path)


def output_file(path, *, what, inputs=()) -> Path:
    """The output file `path`, checked (see the module doc): not a folder, its folder creatable
    and writable. Returns the Path as given."""
    p, anc = _check_target(path, what, inputs)
    if p.is_dir():
        raise OutputError(f"{what} {path} is a folder, not a file")
    if p.exists() and not os.access(p, os.W_OK):
        raise PermissionError(errno.EACCES, "not writable", str(path))
    # an existing file is replaced whole (atomic writes) or not at all: nothing to undo there
    _PENDING.append((p, anc, set() if p.exists() else None, None))
    return Path(path)


def check_name(name, what: str) -> str:
    """A flow_preds name: one plain path component, so that it stays inside its flow root."""
    if not isinstance(name, str) or not name or name in (".", "..") or any(c in name for c in "/\\\0"):
        raise OutputError(f"{what} must be a plain name (no '/', not '.' or '..'), got {name!r}")
    return name


def undo() -> list[Path]:
    """Remove what the failed command created at its outputs (newest first), except where keep()
    says it holds something to resume from. Returns the outputs kept."""
    kept = []
    while _PENDING:
        p, anc, before, keep = _PENDING.pop()
        if keep is not None and p.exists() and keep(p):
            kept.append(p)
            if _written_since(p, _STARTED):  # this command's checkpoints stay, unfinished
                _mark_incomplete(p)
            continue
        if before is None:  # created by the command, with the folders above it up to `anc`
            _remove(p)
            for d in p.parents:
                if d == anc or not _inside(d, anc) or not d.is_dir() or any(d.iterdir()):
                    break
                d.rmdir()
        elif p.is_dir():
            for q in set(p.iterdir()) - before:
                _remove(q)
    return kept


def _remove(p: Path) -> None:
    # ignore_errors: undo runs while another error propagates, which a second one would hide
    if p.is_dir() and not p.is_symlink():
        shutil.rmtree(p, ignore_errors=True)
    elif p.exists() or p.is_symlink():
        p.unlink()


INCOMPLETE = "INCOMPLETE"  # the file that marks a kept, unfinished output (a run to resume)
_STARTED = [0.0]  # when the running command checked its first output (time.time())


def _written_since(p: Path, t0) -> bool:
    """Whether the command wrote a checkpoint (.npz) under p: its work is what stays unfinished."""
    return any(q.stat().st_mtime >= t0[0] for q in p.rglob("*.npz") if q.is_file())


def _mark_incomplete(p: Path) -> None:
    """Say in the kept folder itself that it holds an unfinished run (`--resume` continues it)."""
    try:
        (p / INCOMPLETE).write_text(
            "This run stopped before it finished. `ogc-ref train --out THIS_FOLDER --resume` (with the\n"
            "same options) continues it from its last checkpoint; this file goes when it completes.\n"
        )
    except OSError:  # the disk that stopped the run may refuse this too: the message still says it
        pass


def commit() -> None:
    """The command succeeded: its outputs stay, and a folder it finished loses its INCOMPLETE file."""
    for p, *_ in _PENDING:
        if (p / INCOMPLETE).is_file():
            (p / INCOMPLETE).unlink()
    _PENDING.clear()
