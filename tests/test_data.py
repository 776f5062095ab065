"""Readers of the official layouts: bundled sets, hand-made minimal files, flow formula, pickle
refusal, malformed files, flow_preds I/O, flow sources."""

import json

import numpy as np
import pytest
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from ogc_ref.data import DataError, open_dataset
from ogc_ref.data.fileio import write_npz


def _T(rotvec, t):
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(rotvec).as_matrix()
    T[:3, 3] = t
    return T


def _trans(d):
    tr = np.empty((), dtype=object)
    tr[()] = d
    return tr


def make_sapien(root, *, N=64, seed=0, corrupt=None):
    """A minimal official-layout SAPIEN set: 1 object (id 7), 2 parts, 4 views.

    View v's points are the SAME part points moved by the known poses, so the gt flow from
    view i to view j must equal pc[j] - pc[i] exactly."""
    rng = np.random.default_rng(seed)
    V = 4
    cams = np.stack([_T(rng.normal(size=3) * 0.2, rng.normal(size=3) * 0.1) for _ in range(V)])
    parts = {
        p: np.stack([_T(rng.normal(size=3) * 0.3, rng.normal(size=3) * 0.2) for _ in range(V)])
        for p in (1, 2)
    }
    local = rng.uniform(-0.5, 0.5, (N, 3))
    segm1 = np.where(np.arange(N) < N // 3, 2, 1)
    pc = np.zeros((V, N, 3))
    for v in range(V):
        for p in (1, 2):
            sel = segm1 == p
            M = np.linalg.inv(cams[v]) @ parts[p][v]
            pc[v, sel] = local[sel] @ M[:3, :3].T + M[:3, 3]
    segm = np.tile(segm1, (V, 1))
    arrays = {"pc": pc.astype(np.float32), "segm": segm, "trans": _trans({"cam": cams, **parts})}
    if corrupt == "segm_shape":
        arrays["segm"] = segm[:, :-1]
    elif corrupt == "no_trans":
        del arrays["trans"]
    elif corrupt == "bad_part":
        arrays["segm"] = np.where(segm == 2, 3, segm)
    (root / "data").mkdir(parents=True)
    write_npz(root / "data" / "000007.npz", arrays, allow_pickle=True)
    (root / "meta.json").write_text(json.dumps({"train": [7], "val": [], "test": [7]}))
    return pc, segm


def make_ogcdr(root, *, N=50, K=3, seed=0, corrupt=None):
    rng = np.random.default_rng(seed)
    local = rng.uniform(-0.2, 0.2, (N, 3))
    segm = rng.integers(1, K + 1, N).astype(np.int16)
    d = root / "data" / "05_000001"
    d.mkdir(parents=True)
    pcs = []
    for f in range(4):
        poses = np.stack([_T(rng.normal(size=3) * 0.2, rng.normal(size=3) * 0.3) for _ in range(K)])
        pc = np.zeros((N, 3))
        for k in range(K):
            sel = segm == k + 1
            pc[sel] = local[sel] @ poses[k][:3, :3].T + poses[k][:3, 3]
        pcs.append(pc.astype(np.float32))
        np.save(d / f"pc_{f:02d}.npy", pc.astype(np.float32))
        s = segm[:-1] if (corrupt == "segm_len" and f == 2) else segm
        np.save(d / f"segm_{f:02d}.npy", s)
        np.save(d / f"pose_{f:02d}.npy", poses)
    for split in ("train", "val", "test"):
        (root / "data" / f"{split}.lst").write_text("05_000001\n")
    return np.stack(pcs)


# -- bundled sets -------------------------------------------------------------------------------


def test_bundled_sapien_shapes_dtypes():
    ds = open_dataset("sapien_tiny")  # bundled: pickle allowed (the package wrote it)
    assert ds.kind == "sapien"
    n_train, n_test = len(ds.items("train")), len(ds.items("test"))
    assert n_train > 0 and n_test > 0
    pairs = ds.pairs("train")
    assert len(pairs) == 3 * n_train
    p = pairs[1]
    assert p["view_sel"] == (1, 2)
    for k in ("pc1", "pc2", "flow1", "flow2"):
        assert p[k].shape == (512, 3) and p[k].dtype == np.float32
    for k in ("segm1", "segm2"):
        assert p[k].shape == (512,) and p[k].dtype == np.int64
    labs = np.unique(np.concatenate([p["segm1"], p["segm2"]]))
    assert labs.tolist() == list(range(labs.size)) and labs.size >= 2
    frames = ds.frames("test")
    assert len(frames) == 4 * n_test
    assert [frames[k]["view"] for k in range(4)] == [0, 1, 2, 3]
    assert frames[0]["pc"].shape == (512, 3) and frames[0]["segm"].dtype == np.int64


def test_bundled_ogcdr_shapes_dtypes():
    ds = open_dataset("ogcdr_tiny")
    assert ds.kind == "ogcdr"
    p = ds.pairs("test")[0]
    N = p["pc1"].shape[0]
    assert p["pc1"].shape == (N, 3) and p["flow1"].dtype == np.float32 and p["segm1"].dtype == np.int64
    d = ds.root / "data" / ds.items("test")[0]
    assert np.load(d / "segm_00.npy").dtype == np.int16
    assert np.load(d / "pc_00.npy").dtype == np.float32
    pose = np.load(d / "pose_00.npy")
    assert pose.dtype == np.float64 and pose.shape[1:] == (4, 4)
    assert pose.shape[0] == np.load(d / "segm_00.npy").max()


@pytest.mark.parametrize("name", ["sapien_tiny", "ogcdr_tiny"])
def test_bundled_gt_flow_lands_on_frame2(name):
    """Warping frame 1 by the gt flow lands on frame 2's surface (NN distance) far better than not."""
    ds = open_dataset(name)
    warped, raw = [], []
    for p in ds.pairs("test", max_objects=4):
        tree = cKDTree(p["pc2"])
        warped.append(tree.query(p["pc1"] + p["flow1"])[0].mean())
        raw.append(tree.query(p["pc1"])[0].mean())
        tree1 = cKDTree(p["pc1"])
        warped.append(tree1.query(p["pc2"] + p["flow2"])[0].mean())
    assert np.mean(warped) < 0.75 * np.mean(raw)


# -- hand-made official-layout files ------------------------------------------------------------


def test_sapien_exact_flow_formula(tmp_path):
    pc, _ = make_sapien(tmp_path)
    ds = open_dataset(tmp_path, allow_pickle=True)
    for pair in ds.pairs("train", view_sel=[[0, 1], [2, 3], [3, 1]]):
        i, j = pair["view_sel"]
        np.testing.assert_allclose(pair["flow1"], pc[j] - pc[i], atol=2e-6)
        np.testing.assert_allclose(pair["flow2"], pc[i] - pc[j], atol=2e-6)
        np.testing.assert_allclose(pair["pc1"] + pair["flow1"], pair["pc2"], atol=2e-6)


def test_ogcdr_exact_flow_formula(tmp_path):
    pcs = make_ogcdr(tmp_path)
    ds = open_dataset(tmp_path)
    for pair in ds.pairs("train", view_sel=[[0, 1], [1, 3]]):
        i, j = pair["view_sel"]
        np.testing.assert_allclose(pair["flow1"], pcs[j] - pcs[i], atol=2e-6)
        np.testing.assert_allclose(pair["flow2"], pcs[i] - pcs[j], atol=2e-6)


def test_pickle_refused_unless_allowed(tmp_path):
    make_sapien(tmp_path)
    ds = open_dataset(tmp_path)
    with pytest.raises(ValueError) as e:
        ds.pairs("train")[0]
    msg = str(e.value)
    assert "000007.npz" in msg and "'trans'" in msg and "allow_pickle=True" in msg and "--allow-pickle" in msg
    assert open_dataset(tmp_path, allow_pickle=True).pairs("train")[0]["pc1"].shape == (64, 3)


@pytest.mark.parametrize(
    "corrupt, words",
    [("segm_shape", ["000007.npz", "'segm'", "(4, 64)"]), ("no_trans", ["000007.npz", "missing key 'trans'"]),
     ("bad_part", ["000007.npz", "'segm'", "[3]"])],
)  # fmt: skip
def test_sapien_malformed_errors_name_file_and_key(tmp_path, corrupt, words):
    make_sapien(tmp_path, corrupt=corrupt)
    with pytest.raises(DataError) as e:
        open_dataset(tmp_path, allow_pickle=True).pairs("train")[0]
    for w in words:
        assert w in str(e.value), (w, str(e.value))


def test_missing_files_named(tmp_path):
    make_sapien(tmp_path)
    (tmp_path / "data" / "000007.npz").unlink()
    with pytest.raises(FileNotFoundError, match="000007.npz"):
        open_dataset(tmp_path, allow_pickle=True).pairs("train")[0]
    with pytest.raises(FileNotFoundError, match="not a dataset"):
        open_dataset(tmp_path / "data")


def test_ogcdr_inconsistent_segm(tmp_path):
    make_ogcdr(tmp_path, corrupt="segm_len")
    with pytest.raises(DataError, match=r"segm_02\.npy.*'segm'"):
        open_dataset(tmp_path).pairs("train", view_sel=[[1, 2]])[0]


def test_flow_preds_roundtrip_outside_data(tmp_path):
    ds = open_dataset("sapien_tiny", flow_root=tmp_path / "fp")
    names = ds.names("train", max_objects=2)
    rng = np.random.default_rng(0)
    flows = {n: rng.normal(size=(6, 512, 3)).astype(np.float32) for n in names}
    folder = ds.write_flow_preds("flowstep3d_R1", "train", flows)
    assert folder == tmp_path / "fp" / "flowstep3d_R1"
    assert json.loads((tmp_path / "fp" / "flowstep3d_R1.json").read_text()) == {
        "view_sel": [[0, 1], [1, 0], [1, 2], [2, 1], [2, 3], [3, 2]]
    }
    arr = np.load(folder / f"{names[0]}.npy")
    assert arr.shape == (6, 512, 3) and arr.dtype == np.float32
    sel, back = ds.read_flow_preds("flowstep3d_R1", "train", max_objects=2)
    assert list(back) == names and np.array_equal(back[names[1]], flows[names[1]])
    pairs = ds.pairs("train", flow="flowstep3d_R1", max_objects=2)
    p = pairs[4]  # second object, view_sel (1, 2) -> rows 2 and 3
    assert p["name"] == names[1] and p["view_sel"] == (1, 2)
    np.testing.assert_array_equal(p["flow1"], flows[names[1]][2])
    np.testing.assert_array_equal(p["flow2"], flows[names[1]][3])
    with pytest.raises(ValueError, match="must be"):
        ds.write_flow_preds("bad", "train", {names[0]: np.zeros((6, 100, 3))})
    with pytest.raises(FileNotFoundError, match="no flow predictions"):
        ds.pairs("train", flow="nonexistent")


def test_flow_preds_must_cover_view_sel(tmp_path):
    ds = open_dataset("sapien_tiny", flow_root=tmp_path)
    n = ds.names("train")[0]
    ds.write_flow_preds("one", "train", {n: np.zeros((2, 512, 3))}, view_sel=[[0, 1], [1, 0]])
    assert ds.pairs("train", view_sel=[[0, 1]], flow="one", ids=[n])[0]["flow1"].shape == (512, 3)
    with pytest.raises(ValueError, match="do not cover"):
        ds.pairs("train", view_sel=[[1, 2]], flow="one")


def test_flow_sources_and_options():
    ds = open_dataset("sapien_tiny")
    gt = ds.pairs("train", max_objects=1)[0]
    z = ds.pairs("train", max_objects=1, flow="zero")[0]
    assert not z["flow1"].any() and not z["flow2"].any()
    n1 = ds.pairs("train", max_objects=1, flow="gt+noise:0.02", seed=3)[0]
    n2 = ds.pairs("train", max_objects=1, flow="gt+noise:0.02", seed=3)[0]
    n3 = ds.pairs("train", max_objects=1, flow="gt+noise:0.02", seed=4)[0]
    assert np.array_equal(n1["flow1"], n2["flow1"]) and not np.array_equal(n1["flow1"], n3["flow1"])
    assert abs(np.std(n1["flow1"] - gt["flow1"]) - 0.02) < 0.003
    with pytest.raises(ValueError, match="STD"):
        ds.pairs("train", flow="gt+noise:abc")
    c = ds.pairs("train", max_objects=1, centre=True)[0]
    np.testing.assert_allclose(0.5 * (c["pc1"].mean(0) + c["pc2"].mean(0)), 0, atol=1e-6)
    np.testing.assert_array_equal(c["flow1"], gt["flow1"])
    oh = ds.pairs("train", max_objects=1, onehot=8)[0]
    assert oh["mask1"].shape == (512, 8) and oh["mask1"].dtype == np.float32
    np.testing.assert_array_equal(oh["mask1"].argmax(1), gt["segm1"])
    np.testing.assert_array_equal(oh["mask1"].sum(1), 1)
    names = ds.names("test")
    sub = ds.frames("test", ids=[names[2], int(names[0])])
    assert [f["name"] for f in sub][::4] == [names[0], names[2]]
    assert len(ds.frames("test", max_objects=3)) == 12
    with pytest.raises(ValueError, match="ids not in split"):
        ds.frames("test", ids=["999999"])


def test_kittisf_minimal(tmp_path):
    rng = np.random.default_rng(0)
    d = tmp_path / "data" / "000003"
    d.mkdir(parents=True)
    pc1 = rng.normal(size=(40, 3)).astype(np.float32)
    flow1 = rng.normal(size=(40, 3)).astype(np.float32) * 0.1
    for k, a in {"pc1": pc1, "pc2": pc1 + flow1, "flow1": flow1, "flow2": -flow1,
                 "segm1": rng.integers(0, 3, 40), "segm2": rng.integers(0, 3, 40)}.items():  # fmt: skip
        np.save(d / f"{k}.npy", a)
    ds = open_dataset(tmp_path)
    assert ds.kind == "kittisf"
    p = ds.pairs("train")[0]
    np.testing.assert_array_equal(p["flow1"], flow1)
    assert len(ds.frames("train")) == 2
    ds.write_flow_preds("fs", "train", {3: np.stack([flow1 * 2, -flow1])}, flow_root=tmp_path / "fp")
    assert (tmp_path / "fp" / "fs" / "000003" / "flow2.npy").is_file()
    q = ds.pairs("train", flow="fs", flow_root=tmp_path / "fp")[0]
    np.testing.assert_array_equal(q["flow1"], flow1 * 2)
    np.testing.assert_array_equal(q["flow2"], -flow1)
