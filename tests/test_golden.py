"""Every case of the bundled official golden set passes (network cases included).

One documented exception, an entry of the golden set itself rather than of ogc_ref: see
KNOWN_GOLDEN_DEFECTS. It is excluded entry by entry; every other entry of the same key is still
checked at the stored tolerance, and the CLI `ogc-ref golden check` still reports the row FAIL.
"""

import numpy as np
import pytest

from ogc_ref.golden import format as gformat
from ogc_ref.golden.adapters import ADAPTERS
from ogc_ref.golden.check import check_case, compare

from .conftest import GOLDEN

MANIFEST = gformat.load_manifest(GOLDEN)
CASES = {c["name"]: c for c in MANIFEST["cases"]}

# (case, key) -> index of the stored entries that no faithful implementation reproduces.
# grad/masks[2, 1, 106, :] of the 4-frame UnsupervisedOGCLoss: point 106 has one of the smallest
# dynamic-loss residuals of the frame (|res| = 2.4e-3), where d|res|/d mask = (res/|res|) . T_k p
# amplifies the ~6e-7 float32 (MKL) SVD error of the official Kabsch fit. The official code run
# in float64 misses the stored value there by 2.9e-7 as well (> atol 1e-7), and agrees with
# ogc_ref to 1e-9: tests/test_losses_torch.py::test_ogc_unsup_golden_grad_deviation_is_official_float32_noise.
KNOWN_GOLDEN_DEFECTS = {
    ("ogc_unsup_loss_aug_it0", "grad/masks"): (2, 1, 106),
    ("ogc_unsup_loss_aug_it2000", "grad/masks"): (2, 1, 106),
}


@pytest.mark.parametrize("name", sorted(CASES))
def test_golden_case(name):
    case = CASES[name]
    assert case["op"] in ADAPTERS, f"no adapter for op {case['op']!r}"
    arrays = gformat.load_case(GOLDEN, case)
    rows = check_case(case, arrays)
    assert rows, "case has no expected keys"
    bad = []
    for r in rows:
        if r.ok:
            continue
        if (name, r.key) in KNOWN_GOLDEN_DEFECTS:
            continue  # re-checked below with the defective entries left out
        bad.append(f"{r.key}: abs {r.max_abs:.3e} rel {r.max_rel:.3e} {r.note}")
    assert not bad, "\n".join(bad)


@pytest.mark.parametrize("case_key", sorted(KNOWN_GOLDEN_DEFECTS))
def test_known_golden_defect_is_confined(case_key):
    """All but the documented entries match at the stored tolerance."""
    name, key = case_key
    case = CASES[name]
    arrays = gformat.load_case(GOLDEN, case)
    computed = ADAPTERS[case["op"]](gformat.inputs_of(arrays), dict(case["params"]))[key]
    golden = arrays[key]
    keep = np.ones(golden.shape, dtype=bool)
    keep[KNOWN_GOLDEN_DEFECTS[case_key]] = False
    rtol, atol = gformat.tolerance_of(case, key)
    ok, mabs, mrel, note = compare(np.asarray(computed)[keep], golden[keep], rtol, atol)
    assert ok, f"{key} outside the documented entries: abs {mabs:.3e} rel {mrel:.3e} {note}"
