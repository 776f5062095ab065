"""Build the executed notebooks from their paired plain-text sources.

    python notebooks/_build.py            # every notebooks/NN_*.py -> NN_*.ipynb, executed
    python notebooks/_build.py 03 05      # only these numbers
    OGC_REF_FAST=1 python notebooks/_build.py   # execute under the fast setting

The sources are jupytext "percent" scripts (`# %%` code cells, `# %% [markdown]` text cells);
the .ipynb next to each is what GitHub renders, with its outputs. Needs jupytext (for the
conversion) and nbclient + ipykernel (for the execution). Prints each notebook's run time.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import jupytext
import nbformat
from nbclient import NotebookClient

HERE = Path(__file__).resolve().parent
KERNEL = {"display_name": "Python 3", "language": "python", "name": "python3"}


def sources(selected=()):
    out = sorted(HERE.glob("[0-9][0-9]_*.py"))
    if selected:
        out = [p for p in out if any(p.name.startswith(s) for s in selected)]
    return out


def build(src: Path, timeout: int = 600) -> float:
    nb = jupytext.read(src)
    nb.metadata["kernelspec"] = KERNEL
    nb.metadata.pop("jupytext", None)
    t0 = time.perf_counter()
    res = {"metadata": {"path": str(HERE)}}
    client = NotebookClient(nb, timeout=timeout, kernel_name="python3", resources=res)
    try:
        client.execute()
    finally:  # written even when a cell fails, to read its error in place
        dt = time.perf_counter() - t0
        for cell in nb.cells:  # keep the committed files small and diff-friendly
            cell.metadata.pop("execution", None)
        nbformat.write(nb, src.with_suffix(".ipynb"))
    return dt


if __name__ == "__main__":
    for src in sources(sys.argv[1:]):
        dt = build(src)
        size = src.with_suffix(".ipynb").stat().st_size / 1024
        print(f"{src.stem:32s} {dt:6.1f} s  {size:7.0f} KB", flush=True)
