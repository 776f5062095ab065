"""Every notebook in notebooks/ runs top to bottom, headless, under the fast setting, in <= 90 s.

Each notebook ends with `assert` cells (values and gradients against PyTorch when torch is
importable, against the golden cases of the official code always), so executing it is the test.
With torch installed each notebook runs twice: the live-torch path and the golden-only path
forced by OGC_REF_NO_TORCH=1; without torch only the golden path runs.

The notebooks are executed from their paired jupytext sources' .ipynb files (what GitHub
shows); when jupytext is importable, the .ipynb cells are also checked to be in sync with the
.py sources. The committed outputs must be the full setting's (each notebook prints its setting
first); `pytest -m slow` executes the full setting, whose claims cells check the text's numbers.
"""

from __future__ import annotations

import importlib.util
import os
import time
from pathlib import Path

import pytest

nbformat = pytest.importorskip("nbformat")
nbclient = pytest.importorskip("nbclient")
pytest.importorskip("ipykernel")

NB_DIR = Path(__file__).resolve().parents[1] / "notebooks"
NOTEBOOKS = sorted(NB_DIR.glob("[0-9][0-9]_*.ipynb"))
HAVE_TORCH = importlib.util.find_spec("torch") is not None
BUDGET_S = 90.0  # per notebook, fast setting, 2 cores


def _run(path: Path, env: dict, timeout: int = 300) -> float:
    nb = nbformat.read(path, as_version=4)
    old = {k: os.environ.get(k) for k in env}
    os.environ.update(env)  # the kernel inherits the environment of this process
    try:
        client = nbclient.NotebookClient(
            nb, timeout=timeout, kernel_name="python3", resources={"metadata": {"path": str(NB_DIR)}}
        )
        t0 = time.perf_counter()
        client.execute()  # raises CellExecutionError on any failing cell (incl. the asserts)
        return time.perf_counter() - t0
    finally:
        for k, v in old.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def test_notebooks_exist():
    names = [p.stem for p in NOTEBOOKS]
    assert len(NOTEBOOKS) >= 11, names
    for want in ("00_data", "08_whole_method", "09_ablations", "10_rooms"):
        assert want in names, names
    for p in NOTEBOOKS:
        assert p.with_suffix(".py").is_file(), f"{p.name} has no paired source"


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.stem)
def test_notebook_golden_path(path):
    dt = _run(path, {"OGC_REF_FAST": "1", "OGC_REF_NO_TORCH": "1"})
    assert dt <= BUDGET_S, f"{path.name} took {dt:.1f} s under OGC_REF_FAST=1 (budget {BUDGET_S} s)"


@pytest.mark.torch
@pytest.mark.skipif(not HAVE_TORCH, reason="torch not installed")
@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.stem)
def test_notebook_torch_path(path):
    dt = _run(path, {"OGC_REF_FAST": "1", "OGC_REF_NO_TORCH": "0"})
    assert dt <= BUDGET_S, f"{path.name} took {dt:.1f} s under OGC_REF_FAST=1 (budget {BUDGET_S} s)"


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.stem)
def test_notebook_in_sync_with_source(path):
    jupytext = pytest.importorskip("jupytext")
    src = jupytext.read(path.with_suffix(".py"))
    nb = nbformat.read(path, as_version=4)

    def cells(n):
        return [(c.cell_type, c.source.strip()) for c in n.cells]

    assert cells(nb) == cells(src), (
        f"{path.name} differs from {path.with_suffix('.py').name}: rebuild with `python notebooks/_build.py`"
    )


def test_notebooks_small():
    total = sum(p.stat().st_size for p in NB_DIR.rglob("*") if p.is_file())
    assert total <= 3.5e6, f"notebooks/ is {total / 1e6:.1f} MB"


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.stem)
def test_committed_outputs_are_the_full_setting(path):
    """The parameters cell prints the setting it ran (viz.setting_line); what is committed, and
    what the text describes, is the full setting's run, never the short one."""
    nb = nbformat.read(path, as_version=4)
    (params,) = [c for c in nb.cells if c.cell_type == "code" and "parameters" in c.metadata.get("tags", [])]
    assert "viz.setting_line(FAST" in params.source, f"{path.name}: its parameters cell prints no setting"
    text = "".join(o.get("text", "") for o in params.outputs if o.get("output_type") == "stream")
    assert text.startswith("full setting"), f"{path.name} is committed with the outputs of: {text.strip()!r}"


MAX_CELL_LINES = 40  # a code cell a reader can hold in view


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.stem)
def test_code_cells_are_short(path):
    nb = nbformat.read(path, as_version=4)
    long = [(i, c.source.split("\n")[0]) for i, c in enumerate(nb.cells)
            if c.cell_type == "code" and len(c.source.rstrip("\n").split("\n")) > MAX_CELL_LINES]
    assert not long, f"{path.name}: code cells over {MAX_CELL_LINES} lines: {long}"


@pytest.mark.slow
@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.stem)
def test_notebook_full_setting(path):
    """The full setting, whose outputs are committed: its claims cells (`if not FAST`) check that
    every sentence of the text that states a result holds of the outputs beside it."""
    _run(path, {"OGC_REF_FAST": "0", "OGC_REF_NO_TORCH": "0" if HAVE_TORCH else "1"}, timeout=3600)


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.stem)
def test_every_notebook_has_math_a_figure_a_verification_and_asserts(path):
    nb = nbformat.read(path, as_version=4)
    md = "\n".join(c.source for c in nb.cells if c.cell_type == "markdown")
    code = "\n".join(c.source for c in nb.cells if c.cell_type == "code")
    assert "$" in md, f"{path.name}: no formula"
    assert any(f in code for f in ("plt.show()", "viz.show_", "display(Image")), f"{path.name}: no figure"
    assert "## Verification" in md and "check_case" in code, (
        f"{path.name}: no check against the official cases")
    last_code = [c for c in nb.cells if c.cell_type == "code"][-1]
    assert "assert " in last_code.source, f"{path.name}: its last code cell asserts nothing"
