"""Synthetic generators: determinism (hashes), official layout, parts touching, motion, rooms."""

import hashlib
import json

import numpy as np
from scipy.spatial import cKDTree

from ogc_ref.data import open_dataset, synth_room, synth_sapien


def _hashes(root):
    return {
        str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(root.rglob("*"))
        if p.is_file()
    }


def test_sapien_generator_deterministic_and_layout(tmp_path):
    a, b, c = tmp_path / "a", tmp_path / "b", tmp_path / "c"
    for out in (a, b):
        synth_sapien.generate(out, seed=5, n_train=2, n_val=1, n_test=1, readme=False)
    ha = _hashes(a)
    assert ha == _hashes(b)
    synth_sapien.generate(c, seed=6, n_train=3, n_val=0, n_test=0, readme=False)
    assert _hashes(c)["data/000000.npz"] != ha["data/000000.npz"]
    assert json.loads((a / "meta.json").read_text()) == {"train": [0, 1], "val": [100000], "test": [200000]}
    z = np.load(a / "data" / "000001.npz", allow_pickle=True)
    assert sorted(z.files) == ["pc", "segm", "trans"]
    assert z["pc"].shape == (4, 512, 3) and z["segm"].shape == (4, 512)
    trans = z["trans"].item()
    P = len(trans) - 1
    assert set(trans) == {"cam", *range(1, P + 1)} and 2 <= P <= 5
    assert all(np.asarray(v).shape == (4, 4, 4) for v in trans.values())
    assert set(np.unique(z["segm"])) <= set(range(1, P + 1))
    assert np.abs(z["pc"]).max() < 0.75  # fits in about a unit cube


def test_sapien_counts_do_not_change_earlier_objects(tmp_path):
    synth_sapien.generate(tmp_path / "a", seed=1, n_train=1, n_val=0, n_test=1, readme=False)
    synth_sapien.generate(tmp_path / "b", seed=1, n_train=2, n_val=0, n_test=1, readme=False)
    ha, hb = _hashes(tmp_path / "a"), _hashes(tmp_path / "b")
    assert ha["data/000000.npz"] == hb["data/000000.npz"] and ha["data/200000.npz"] == hb["data/200000.npz"]


def test_sapien_parts_touch_and_move():
    """Each moving part touches another part (geometry alone must not separate them) and moves."""
    for k in range(12):
        obj = synth_sapien.make_object(np.random.default_rng([0, 500 + k]), n_points=6000)
        pc, segm = obj["pc"][0].astype(np.float64), obj["segm"][0]
        for p in range(2, segm.max() + 1):
            sel = segm == p
            if not sel.any():
                continue
            gap = cKDTree(pc[~sel]).query(pc[sel])[0].min()
            assert gap < 0.02, (obj["template"], p, gap)
            T = obj["trans"][p]
            rel = [np.abs(T[v] - T[v + 1]).max() for v in range(3)]
            assert max(rel) > 1e-3, (obj["template"], p)


def test_sapien_gt_flow_on_dense_object(tmp_path):
    """Warped frame 1 is as close to frame 2 as an independent resample of frame 2 is (the floor)."""
    synth_sapien.generate(tmp_path, seed=2, n_train=1, n_val=0, n_test=0, n_points=6000, readme=False)
    ds = open_dataset(tmp_path, allow_pickle=True)
    for p in ds.pairs("train"):
        half1, half2 = p["pc2"][:3000], cKDTree(p["pc2"][3000:])
        floor = half2.query(half1)[0]
        d_warp = half2.query((p["pc1"] + p["flow1"])[:3000])[0]
        d_raw = half2.query(p["pc1"][:3000])[0]
        for q in (50, 95, 99):
            assert np.percentile(d_warp, q) < 1.1 * np.percentile(floor, q)
        assert d_warp.mean() < 0.8 * d_raw.mean()  # and the pair does move


def test_room_generator_deterministic_and_layout(tmp_path):
    for out in ("a", "b"):
        synth_room.generate(tmp_path / out, seed=3, n_train=1, n_val=0, n_test=0, n_points=256, readme=False)
    ha = _hashes(tmp_path / "a")
    assert ha == _hashes(tmp_path / "b")
    ds = open_dataset(tmp_path / "a")
    scene = ds.items("train")[0]
    d = tmp_path / "a" / "data" / scene
    K = int(scene.split("_")[0])
    assert 4 <= K <= 8
    segm, pose, pc = np.load(d / "segm_01.npy"), np.load(d / "pose_01.npy"), np.load(d / "pc_01.npy")
    assert (
        segm.dtype == np.int16 and pose.shape == (K, 4, 4) and pc.shape == (256, 3) and pc.dtype == np.float32
    )
    assert pc[:, 1].min() >= synth_room.GROUND_LEVEL - 1e-4  # floor not kept
    for p in ds.pairs("train"):
        m = np.linalg.norm(p["flow1"], axis=1)
        assert 0.005 < m.mean() < 0.2
