"""Shared fixtures: the bundled golden set and seeded generators."""

from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parent.parent
GOLDEN = ROOT / "tiny_data" / "golden" / "official"


@pytest.fixture
def rng():
    return np.random.default_rng(0)


@pytest.fixture(scope="session")
def golden_dir():
    return GOLDEN
