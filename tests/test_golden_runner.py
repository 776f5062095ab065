"""The golden checker itself: it passes a faithful copy, fails an altered one, knows no silent skip."""

import json
import shutil

import numpy as np
import pytest

from ogc_ref.cli import main
from ogc_ref.golden.check import compare, run_check

from .conftest import GOLDEN


def _copy_case(tmp_path, name):
    manifest = json.loads((GOLDEN / "manifest.json").read_text())
    case = next(c for c in manifest["cases"] if c["name"] == name)
    manifest["cases"] = [case]
    (tmp_path / "manifest.json").write_text(json.dumps(manifest))
    shutil.copy(GOLDEN / case["file"], tmp_path / case["file"])
    return case


def test_compare_rules():
    g = np.array([1.0, np.inf, np.nan, 2.0])
    assert compare(np.array([1.0, np.inf, 5.0, 2.0]), g, 0, 1e-6)[0]  # golden NaN accepts anything
    assert not compare(np.array([1.0, 3.0, 5.0, 2.0]), g, 0, 1e-6)[0]  # inf must match
    assert not compare(np.array([1.0, np.inf, 0.0, 2.1]), g, 0, 1e-6)[0]
    assert not compare(np.array([1.0, np.inf, 0.0, np.nan]), g, 1, 1)[0]  # NaN where golden finite
    assert not compare(np.array([1, 2]), np.array([1, 3], dtype=np.int32), 1, 1)[0]  # ints exact
    assert not compare(None, g, 0, 0)[0]
    assert not compare(np.zeros(3), g, 0, 0)[0]  # shape


def test_altered_output_fails(tmp_path, capsys):
    case = _copy_case(tmp_path, "kabsch_B4_N64")
    assert run_check(tmp_path) == 0
    path = tmp_path / case["file"]
    with np.load(path) as z:
        arrays = {k: z[k] for k in z.files}
    arrays["out/t"] = arrays["out/t"] + np.float32(1e-3)
    np.savez(path, **arrays)
    assert run_check(tmp_path) == 1
    out = capsys.readouterr().out
    assert "out/t" in out and "FAIL" in out and "1 failed" in out


def test_unknown_kind_fails(tmp_path, capsys):
    case = _copy_case(tmp_path, "kabsch_B4_N64")
    manifest = json.loads((tmp_path / "manifest.json").read_text())
    manifest["cases"][0]["op"] = "no_such_op"
    (tmp_path / "manifest.json").write_text(json.dumps(manifest))
    assert run_check(tmp_path) == 1
    assert "unknown case kind" in capsys.readouterr().out
    assert case


def test_exclude_reports_left_out(tmp_path, capsys):
    _copy_case(tmp_path, "kabsch_B4_N64")
    assert main(["golden", "check", str(tmp_path), "--exclude", "fit_motion_svd_batch"]) == 0
    out = capsys.readouterr().out
    assert "left out by --only/--exclude: 1 case(s)" in out and "0 passed, 0 failed" in out
    with pytest.raises(SystemExit):
        main(["golden", "check"])
    assert main(["golden", "check", str(tmp_path), "--only", "bogus"]) == 2


def test_export_roundtrip(tmp_path):
    out = tmp_path / "export"
    assert main(["golden", "export", str(out), "--only", "fit_motion_svd_batch", "knn"]) == 0
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["set"] == "ogc_ref-float64" and len(manifest["cases"]) == 8
    with np.load(out / manifest["cases"][0]["file"]) as z:
        assert all(z[k].dtype != np.float32 for k in z.files)
    assert run_check(out) == 0
