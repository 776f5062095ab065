"""Files written whole or not at all: a temporary file in the target folder, then `os.replace`.

A crash, a full disk or Ctrl-C in the middle of a write leaves the previous file (or none), never
a torn one, so a checkpoint that exists can always be read (`ogc-ref train --resume`).
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path


def _umask() -> int:
    # os.umask can only be read by setting it; set it back at once
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def _write_all(f, data: bytes) -> None:
    f.write(data)


def write_bytes(path, data: bytes) -> Path:
    """Write `data` to `path` atomically (parent folders are created). Returns the Path.

    The file gets the mode an ordinary `open` gives (0o666 less the umask): mkstemp's 0o600
    would hide checkpoints and configs from the other users who read the flows beside them."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        os.fchmod(fd, 0o666 & ~_umask())
        with os.fdopen(fd, "wb") as f:
            _write_all(f, data)
        os.replace(tmp, path)
    except BaseException as e:  # any failure, Ctrl-C included: remove the partial file, then re-raise
        if os.path.exists(tmp):
            os.unlink(tmp)
        if isinstance(e, OSError) and e.filename is None:  # a full disk says which file it stopped
            raise OSError(e.errno, e.strerror or str(e), str(path)) from e
        raise
    return path


def write_text(path, text: str) -> Path:
    """`write_bytes` of UTF-8 text."""
    return write_bytes(path, text.encode())
