"""A tiny progress bar with an ETA, written to stderr (no dependency on tqdm).

    for x in progress(items, desc="epoch 1"):
        ...
Prints at most ~10 times per second; silent when `enabled=False` or when OGC_REF_NO_PROGRESS is set
(tests, pipelines). The final line stays on screen with the total time.
"""

from __future__ import annotations

import os
import sys
import time

__all__ = ["Progress", "progress", "format_seconds", "end_line"]

# the stream of a bar whose line is not finished (no newline yet), or None
_open_line = None


def end_line() -> None:
    """Finish a bar's line left open by an error, so that the error message starts a line."""
    global _open_line
    if _open_line is not None:
        _open_line.write("\n")
        _open_line.flush()
        _open_line = None


def format_seconds(s: float) -> str:
    """12.3 -> '12s', 75 -> '1m15s', 3700 -> '1h01m'."""
    s = max(0.0, float(s))
    if s < 60:
        return f"{s:.0f}s" if s >= 10 else f"{s:.1f}s"
    m, sec = divmod(int(round(s)), 60)
    if m < 60:
        return f"{m}m{sec:02d}s"
    h, m = divmod(m, 60)
    return f"{h}h{m:02d}m"


class Progress:
    """A bar for `total` steps: `.update(n=1, **postfix)`, `.close()`; usable as a context manager."""

    def __init__(
        self, total: int | None, desc: str = "", *, enabled: bool = True, stream=None, width: int = 24
    ):
        self.total, self.desc, self.width = total, desc, width
        self.enabled = enabled and not os.environ.get("OGC_REF_NO_PROGRESS")
        self.stream = stream if stream is not None else sys.stderr
        self.n, self.t0, self._last, self.postfix = 0, time.perf_counter(), 0.0, {}
        self._render(force=True)

    def update(self, n: int = 1, **postfix):
        self.n += n
        if postfix:
            self.postfix.update(postfix)
        self._render()

    def _render(self, force=False, final=False):
        if not self.enabled:
            return
        now = time.perf_counter()
        if not (force or final) and now - self._last < 0.1:
            return
        self._last = now
        el = now - self.t0
        if self.total:
            frac = min(1.0, self.n / self.total)
            fill = int(round(frac * self.width))
            bar = "#" * fill + "-" * (self.width - fill)
            if final:
                tail = f"done in {format_seconds(el)}"
            elif self.n:
                eta = el / self.n * (self.total - self.n)
                tail = f"{format_seconds(el)} elapsed, ETA {format_seconds(eta)}"
            else:
                tail = "ETA ?"
            line = f"{self.desc} [{bar}] {self.n}/{self.total} {tail}"
        else:
            line = f"{self.desc} {self.n} {format_seconds(el)}"
        if self.postfix:
            line += " " + " ".join(f"{k}={_fmt(v)}" for k, v in self.postfix.items())
        global _open_line
        end = "\n" if final else ""
        self.stream.write("\r" + line[:160].ljust(80) + end)
        self.stream.flush()
        _open_line = None if final else self.stream

    def close(self):
        self._render(final=True)
        self.enabled = False

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def _fmt(v):
    return f"{v:.4g}" if isinstance(v, float) else str(v)


def progress(iterable, desc: str = "", total: int | None = None, *, enabled: bool = True):
    """Wrap an iterable with a Progress bar."""
    if total is None:
        try:
            total = len(iterable)
        except TypeError:  # a generator: a bar that counts without a total
            total = None
    bar = Progress(total, desc, enabled=enabled)
    try:
        for x in iterable:
            yield x
            bar.update()
    finally:
        bar.close()
