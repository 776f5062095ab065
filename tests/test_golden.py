"""Every case of the bundled official golden set passes (network cases included), every key at
its stored tolerance."""

import pytest

from ogc_ref.golden import format as gformat
from ogc_ref.golden.adapters import ADAPTERS
from ogc_ref.golden.check import check_case

from .conftest import GOLDEN

MANIFEST = gformat.load_manifest(GOLDEN)
CASES = {c["name"]: c for c in MANIFEST["cases"]}


@pytest.mark.parametrize("name", sorted(CASES))
def test_golden_case(name):
    case = CASES[name]
    assert case["op"] in ADAPTERS, f"no adapter for op {case['op']!r}"
    rows = check_case(case, gformat.load_case(GOLDEN, case))
    assert rows, "case has no expected keys"
    bad = [f"{r.key}: abs {r.max_abs:.3e} rel {r.max_rel:.3e} {r.note}" for r in rows if not r.ok]
    assert not bad, "\n".join(bad)
