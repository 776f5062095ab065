"""The OFFICIAL PyTorch loaders read the bundled sets, and agree with ogc_ref.data pair by pair.

Needs torch, pyquaternion, the official source (OGC_SRC, default /work/ogc_src) and the CPU
oracle shim (OGC_ORACLE, default /work/shared/oracle); skipped otherwise.
"""

import sys

import numpy as np
import pytest

from ogc_ref.data import open_dataset
from ogc_ref.paths import tiny_data

from .conftest import OGC_SRC
from .conftest import ORACLE as _ORACLE

pytestmark = pytest.mark.torch

SRC, ORACLE = OGC_SRC, _ORACLE


@pytest.fixture(scope="module")
def ogc():
    pytest.importorskip("torch")
    pytest.importorskip("pyquaternion")
    if not (SRC / "datasets").is_dir() or not (ORACLE / "official.py").is_file():
        pytest.skip("official source or oracle shim not available")
    sys.path.insert(0, str(ORACLE))
    import official

    return official.load(str(SRC))


@pytest.mark.parametrize(
    "module, cls, name",
    [("datasets.dataset_sapien", "SapienDataset", "sapien_tiny"),
     ("datasets.dataset_ogcdr", "OGCDynamicRoomDataset", "ogcdr_tiny")],
)  # fmt: skip
@pytest.mark.parametrize("variant", ["plain", "centred_onehot"])
def test_official_loader_agrees(ogc, module, cls, name, variant):
    root = str(tiny_data() / name)
    sels = [[0, 1], [1, 2], [2, 3]]
    kw = dict(decentralize=True, onehot_label=True, max_n_object=8) if variant != "plain" else {}
    off = getattr(ogc(module), cls)(root, split="test", view_sels=sels, **kw)
    ours = open_dataset(root).pairs(
        "test", view_sel=sels, centre=variant != "plain", onehot=8 if variant != "plain" else None
    )
    assert len(off) == len(ours)
    for k in range(0, len(off), 3 if variant == "plain" else 7):
        pcs, segms, flows, _ = off[k]
        p = ours[k]
        np.testing.assert_allclose(pcs[0], p["pc1"], atol=1e-6)
        np.testing.assert_allclose(pcs[1], p["pc2"], atol=1e-6)
        np.testing.assert_allclose(flows[0], p["flow1"], atol=1e-6)
        np.testing.assert_allclose(flows[1], p["flow2"], atol=1e-6)
        if variant == "plain":
            np.testing.assert_array_equal(segms[0], p["segm1"])
            np.testing.assert_array_equal(segms[1], p["segm2"])
        else:
            np.testing.assert_array_equal(segms[0], p["mask1"])
            np.testing.assert_array_equal(segms[1], p["mask2"])
