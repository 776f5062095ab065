"""Where the bundled data lives: inside an installed wheel, or at the top of a checkout."""

from __future__ import annotations

from pathlib import Path

_PKG = Path(__file__).resolve().parent


def tiny_data() -> Path:
    """The `tiny_data/` folder: `ogc_ref/tiny_data` in a wheel, `<checkout>/tiny_data` otherwise."""
    for cand in (_PKG / "tiny_data", _PKG.parent / "tiny_data"):
        if cand.is_dir():
            return cand
    raise FileNotFoundError(
        "the bundled tiny_data/ folder was not found next to the ogc_ref package "
        f"({_PKG / 'tiny_data'} or {_PKG.parent / 'tiny_data'}); reinstall ogc-ref"
    )


def resolve_data(path) -> Path:
    """A data argument: an existing path, or the name of a bundled set (`sapien_tiny`)."""
    p = Path(path)
    if p.exists():
        return p
    cand = tiny_data() / str(path)
    if cand.exists():
        return cand
    raise FileNotFoundError(f"no data at {path!r} (neither a path nor a bundled set under {tiny_data()})")
