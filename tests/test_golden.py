"""Every case of the bundled official golden set passes (network cases included).

One documented exception, in the golden set itself rather than in ogc_ref:
`ogc_ref.golden.check.KNOWN_DEFECTS` (the reason is written there). Those entries are left out
one by one; every other entry of the same key is still checked at the stored tolerance, and the
CLI `ogc-ref golden check` still reports the row FAIL.
"""

import pytest

from ogc_ref.golden import format as gformat
from ogc_ref.golden.adapters import ADAPTERS
from ogc_ref.golden.check import KNOWN_DEFECTS, check_case, confined_to_known_defect

from .conftest import GOLDEN

MANIFEST = gformat.load_manifest(GOLDEN)
CASES = {c["name"]: c for c in MANIFEST["cases"]}


@pytest.mark.parametrize("name", sorted(CASES))
def test_golden_case(name):
    case = CASES[name]
    assert case["op"] in ADAPTERS, f"no adapter for op {case['op']!r}"
    rows = check_case(case, gformat.load_case(GOLDEN, case))
    assert rows, "case has no expected keys"
    bad = [
        f"{r.key}: abs {r.max_abs:.3e} rel {r.max_rel:.3e} {r.note}"
        for r in rows
        if not r.ok and (name, r.key) not in KNOWN_DEFECTS  # those: test_known_golden_defect_is_confined
    ]
    assert not bad, "\n".join(bad)


@pytest.mark.parametrize("case_key", sorted(KNOWN_DEFECTS))
def test_known_golden_defect_is_confined(case_key):
    """All but the documented entries match at the stored tolerance."""
    name, key = case_key
    ok, mabs, mrel, note = confined_to_known_defect(CASES[name], gformat.load_case(GOLDEN, CASES[name]), key)
    assert ok, f"{key} outside the documented entries: abs {mabs:.3e} rel {mrel:.3e} {note}"
