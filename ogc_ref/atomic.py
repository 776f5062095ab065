"""Files written whole or not at all: a temporary file in the target folder, then `os.replace`.

A crash or Ctrl-C in the middle of a write leaves the previous file (or none), never a torn one,
so a checkpoint that exists can always be read (`ogc-ref train --resume`).
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path


def write_bytes(path, data: bytes) -> Path:
    """Write `data` to `path` atomically (parent folders are created). Returns the Path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
        os.replace(tmp, path)
    except BaseException:  # any failure, Ctrl-C included: remove the partial file, then re-raise
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return path


def write_text(path, text: str) -> Path:
    """`write_bytes` of UTF-8 text."""
    return write_bytes(path, text.encode())
