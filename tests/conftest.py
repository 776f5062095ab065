"""Shared fixtures: the bundled golden set and seeded generators."""

import os
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parent.parent
GOLDEN = ROOT / "tiny_data" / "golden" / "official"

# The official OGC source and the CPU oracle (development aids, never required): the tests that
# compare live with the official code skip without them (and without torch). Defaults: beside
# the checkout, where the development machines keep them.
OGC_SRC = Path(os.environ.get("OGC_SRC", ROOT.parent / "ogc_src"))
ORACLE = Path(os.environ.get("OGC_ORACLE", ROOT.parent / "shared" / "oracle"))


def load_official(module: str):
    """An official OGC module run through the CPU oracle, or pytest.skip when unavailable."""
    pytest.importorskip("torch")
    if not (OGC_SRC.is_dir() and ORACLE.is_dir()):
        pytest.skip(f"official source ({OGC_SRC}) or oracle ({ORACLE}) not available")
    if str(ORACLE) not in sys.path:
        sys.path.insert(0, str(ORACLE))
    import official

    return official.load(str(OGC_SRC))(module)


@pytest.fixture(scope="session", autouse=True)
def _blas_thread_limit():
    """The whole session at the BLAS/OpenMP thread limit of the workers and of every ogc-ref command
    (`threads.limit_threads`: OGC_REF_BLAS_THREADS, default 1). The tests that compare a run in
    worker processes with one in this process need it: with NumPy 2.4.6 (OpenBLAS 0.3.31) a
    two-thread matmul rounds differently from a one-thread one, so an unlimited pytest process
    (2 threads on 2 cores) trains a slightly different network than its one-thread workers."""
    from ogc_ref.threads import limit_threads

    with limit_threads():
        yield


@pytest.fixture
def rng():
    return np.random.default_rng(0)


@pytest.fixture(scope="session")
def golden_dir():
    return GOLDEN
