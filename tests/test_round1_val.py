"""benchmarks/round1_val.py: one short round on the exact flow writes the val and train scores and
the loss of the network's, the true parts' and one segment's masks on both splits."""

import importlib.util
import json
from pathlib import Path

import numpy as np

from ogc_ref.data import open_dataset

ROOT = Path(__file__).resolve().parents[1]
_spec = importlib.util.spec_from_file_location("round1_val", ROOT / "benchmarks" / "round1_val.py")
round1_val = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(round1_val)


def test_round1_val_on_the_exact_flow(tmp_path, capsys):
    data = ROOT / "tiny_data" / "sapien_tiny"
    out = tmp_path / "r.jsonl"
    round1_val.main(["--data", str(data), "--flow", "gt", "--set", "train.epochs=1", "--every", "1",
                     "--tag", "t", "--out", str(out)])
    (rec,) = [json.loads(line) for line in out.read_text().splitlines()]
    ds = open_dataset(data)
    for split, key in (("val", "val"), ("train", "train")):
        s = rec[key]
        true_segments = np.mean([len(np.unique(f["segm"])) for f in ds.frames(split)])
        assert s["ngt"] == true_segments
        assert 1 <= s["nseg"] <= 8 and 0 < s["share"] <= 1 and 0 <= s["F1"] <= 100
    for key in ("loss", "loss_train"):
        ls = rec[key]
        assert set(ls) == {"network", "truth", "one"}
        # on the exact flow the true parts leave no residual and one segment leaves the parts' motion
        assert ls["truth"]["dynamic"] < 1e-6 < ls["one"]["dynamic"]
        assert ls["one"]["smooth"] == 0.0 < ls["truth"]["smooth"]
    assert rec["curve"][0]["epoch"] == 1 and rec["val"]["F1"] == rec["curve"][0]["F1"]
    text = capsys.readouterr().out
    assert "train F1" in text and "train loss" in text and "val loss" in text
