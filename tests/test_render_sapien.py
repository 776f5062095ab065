"""The renderer of real models (`ogc-ref data render-sapien`): layout, labels, exact flow,
determinism, and its errors. Needs pybullet (the `render` extra); skipped without it."""

import sys
import textwrap

import numpy as np
import pytest
from scipy.spatial import cKDTree

from ogc_ref.cli import main
from ogc_ref.data import open_dataset

pytest.importorskip("pybullet")

from ogc_ref.synth import bullet, render_sapien  # noqa: E402

MODELS = ["kuka_iiwa/model.urdf", "bicycle/bike.urdf"]  # an arm and the bicycle, both validation models


@pytest.fixture(scope="module")
def rendered(tmp_path_factory):
    root = tmp_path_factory.mktemp("render") / "set"
    meta = render_sapien.generate(root, MODELS, seed=3, n_train=4, n_val=2, n_test=0)
    return root, meta


def _world(d, v):
    cam = d["cam"][v]
    return d["pc"][v].astype(np.float64) @ cam[:3, :3].T + cam[:3, 3]


def test_layout_shapes_and_labels(rendered):
    root, meta = rendered
    assert meta == {"train": [0, 1, 2, 3], "val": [100000, 100001], "test": []}
    ds = open_dataset(root, allow_pickle=True)  # the reader checks keys, shapes and rigid poses
    cfg = render_sapien.RenderConfig()
    for item in ds.items("train") + ds.items("val"):
        d = ds.load_item(item)
        assert d["pc"].shape == (4, 512, 3) and d["pc"].dtype == np.float32
        P = len(d["parts"])
        assert 2 <= P <= 4
        for v in range(4):
            counts = np.bincount(d["segm"][v], minlength=P + 1)[1:]
            assert counts.min() >= cfg.min_part_frac * 512, (item, v, counts)
        world = np.concatenate([_world(d, v) for v in range(4)])
        side = (world.max(0) - world.min(0)).max()
        assert 0.75 - 1e-6 <= side <= 1.0 + 1e-6
        box_centre = np.mean([0.5 * (x.min(0) + x.max(0)) for x in d["pc"]], 0)
        assert np.abs(box_centre).max() < 1e-5


def test_flow_carries_the_scans_onto_the_next_view(rendered):
    """The official formula (ogc_ref's `sapien_flow`, matched to `compute_flow` in
    test_data_official) carries view i onto view i+1 to within the scan's sampling distance, and
    halves the zero flow's distance (pooled over the set: a part hidden in the next view, as a
    base behind the arm that swung in front of it, lands where that view has no points)."""
    root, _ = rendered
    ds = open_dataset(root, allow_pickle=True)
    after, before, spacing = [], [], []
    for item in ds.items("train") + ds.items("val"):
        d = ds.load_item(item)
        for i, j in ds.train_view_sel:
            x, f = d["pc"][i], ds.gt_flow(d, i, j)
            tree = cKDTree(d["pc"][j])
            spacing.append(np.median(tree.query(d["pc"][j], k=2)[0][:, 1]))
            after.append(tree.query(x + f)[0])
            before.append(tree.query(x)[0])
    after, before = np.concatenate(after), np.concatenate(before)
    assert np.median(after) <= 1.2 * np.median(spacing)
    assert np.median(after) <= 0.5 * np.median(before)


def test_flow_puts_every_part_on_the_model_surface_of_the_next_view():
    """Occlusion aside: each part's points of view i, moved by the stored poses, lie on the
    model's surface at view j's joint state (a dense survey from 8 directions)."""
    cfg = render_sapien.RenderConfig()
    for path in MODELS:
        with bullet.Model(render_sapien.find_models([path])[0]) as m:
            info = render_sapien.survey(m, cfg)
            obj = render_sapien.make_object(np.random.default_rng([5, 0]), m, info, cfg)
            s, c = obj["similarity"]
            cams = obj["trans"]["cam"]
            for i, j in [(0, 1), (2, 1), (3, 0)]:
                from ogc_ref.data.sapien import sapien_flow

                parts = {p: T for p, T in obj["trans"].items() if p != "cam"}
                x = obj["pc"][i] + sapien_flow(obj["pc"][i], obj["segm"][i], cams, parts, i, j)
                world = (x @ cams[j][:3, :3].T + cams[j][:3, 3]) / s + c  # the model's units
                dense, _, _ = render_sapien.dense_points(m, obj["states"][j], cfg)
                tree = cKDTree(dense)
                gap = np.median(tree.query(dense, k=2)[0][:, 1])
                for p in np.unique(obj["segm"][i]):
                    dist = tree.query(world[obj["segm"][i] == p])[0]
                    assert np.percentile(dist, 90) <= 3 * gap, (path, i, j, p, np.percentile(dist, 90), gap)


def test_same_arguments_same_bytes(rendered, tmp_path):
    root, _ = rendered
    render_sapien.generate(tmp_path / "again", MODELS, seed=3, n_train=4, n_val=2, n_test=0)
    again = tmp_path / "again"
    files = sorted(p.relative_to(root) for p in root.rglob("*") if p.is_file())
    assert files == sorted(p.relative_to(again) for p in again.rglob("*") if p.is_file())
    for f in files:
        if f.name != "README.md":  # it names the output folder
            assert (root / f).read_bytes() == (tmp_path / "again" / f).read_bytes(), f


def test_official_loader_reads_a_rendered_set(rendered):
    """The official SAPIEN loader, unmodified, on the CPU (needs torch, pyquaternion and the
    official source; skipped otherwise) gives the points and flows ogc_ref's reader gives."""
    from .conftest import OGC_SRC, ORACLE

    pytest.importorskip("torch")
    pytest.importorskip("pyquaternion")
    if not (OGC_SRC / "datasets").is_dir() or not (ORACLE / "official.py").is_file():
        pytest.skip("official source or oracle shim not available")
    sys.path.insert(0, str(ORACLE))
    import official

    root, _ = rendered
    sels = [[0, 1], [1, 2], [2, 3], [1, 0]]
    loader = official.load(str(OGC_SRC))("datasets.dataset_sapien").SapienDataset
    off = loader(str(root), split="train", view_sels=sels)
    ours = open_dataset(root, allow_pickle=True).pairs("train", view_sel=sels)
    assert len(off) == len(ours) == 16
    for k in range(len(off)):
        pcs, segms, flows, _ = off[k]
        np.testing.assert_allclose(pcs[0], ours[k]["pc1"], atol=1e-6)
        np.testing.assert_allclose(flows[0], ours[k]["flow1"], atol=1e-5)
        np.testing.assert_allclose(flows[1], ours[k]["flow2"], atol=1e-5)
        np.testing.assert_array_equal(segms[0], ours[k]["segm1"])


# ------------------------------------------------------------------------------ models written here
def _urdf(tmp_path, body, name="m.urdf"):
    path = tmp_path / name
    path.write_text(
        textwrap.dedent(
            """\
            <?xml version="1.0"?>
            <robot name="t">
              <link name="base"><visual><geometry><box size="0.6 0.4 0.3"/></geometry></visual></link>
            """
        )
        + textwrap.dedent(body)
        + "</robot>\n"
    )
    return path


DOOR_AND_WHEEL = """\
    <link name="door"><visual><origin xyz="0.2 0 0"/>
      <geometry><box size="0.4 0.02 0.3"/></geometry></visual></link>
    <joint name="hinge" type="revolute"><parent link="base"/><child link="door"/>
      <origin xyz="-0.3 0.21 0"/><axis xyz="0 0 1"/>
      <limit lower="0" upper="1.6" effort="1" velocity="1"/></joint>
    <link name="wheel"><visual><origin rpy="1.5708 0 0"/>
      <geometry><cylinder radius="0.12" length="0.05"/></geometry></visual></link>
    <joint name="axle" type="continuous"><parent link="base"/><child link="wheel"/>
      <origin xyz="0.1 -0.235 0"/><axis xyz="0 1 0"/></joint>
    """


def test_a_wheel_spinning_on_its_axis_is_never_moved(tmp_path):
    path = _urdf(tmp_path, DOOR_AND_WHEEL)
    cfg = render_sapien.RenderConfig()
    with bullet.Model(path) as m:
        info = render_sapien.survey(m, cfg)
        names = {j["index"]: j["name"] for j in m.joints}
        assert [names[j] for j in info["visible"]] == ["hinge"]
        assert info["motion"][info["visible"][0]] > 4 * cfg.min_visible
        for k in range(5):
            obj = render_sapien.make_object(np.random.default_rng([0, k]), m, info, cfg)
            assert obj["moving"] == ["hinge"]
            # the wheel is carried by no moving joint: it is part of the base
            assert sorted(np.unique(obj["segm"])) == [1, 2]


def test_links_take_the_part_of_their_nearest_moving_ancestor():
    class Chain:  # base <- 0 <- 1 <- 2 <- 3, and 4 on the base
        n_links = 5
        parent = {0: -1, 1: 0, 2: 1, 3: 2, 4: -1}

    assert render_sapien.part_of_links(Chain, [1, 3]) == {-1: 1, 0: 1, 1: 2, 2: 2, 3: 3, 4: 1}
    assert render_sapien.part_of_links(Chain, [3, 0]) == {-1: 1, 0: 3, 1: 3, 2: 3, 3: 2, 4: 1}
    assert render_sapien.subtree(Chain, 1) == {1, 2, 3}


def test_a_missing_mesh_is_named(tmp_path, capsys):
    path = _urdf(
        tmp_path,
        """\
        <link name="lid"><visual><geometry><mesh filename="meshes/lid.obj"/></geometry></visual></link>
        <joint name="j" type="revolute"><parent link="base"/><child link="lid"/>
          <axis xyz="1 0 0"/><limit lower="0" upper="1" effort="1" velocity="1"/></joint>
        """,
    )
    with pytest.raises(FileNotFoundError, match="meshes/lid.obj"):
        bullet.Model(path)
    assert main(["data", "render-sapien", str(tmp_path / "out"), "--urdf", str(path), "--n-train", "1"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "meshes/lid.obj" in err[0] and "not found" in err[0]
    assert not (tmp_path / "out" / "meta.json").exists()


def test_a_model_without_a_movable_joint_is_refused(tmp_path, capsys):
    path = _urdf(
        tmp_path,
        """\
        <link name="top"><visual><geometry><box size="0.1 0.1 0.1"/></geometry></visual></link>
        <joint name="f" type="fixed"><parent link="base"/><child link="top"/><origin xyz="0 0 0.3"/></joint>
        """,
    )
    with pytest.raises(ValueError, match="no revolute or prismatic joint"):
        render_sapien.generate(tmp_path / "out", [path], n_train=1, n_val=0, n_test=0)
    assert main(["data", "render-sapien", str(tmp_path / "out2"), "--urdf", str(path)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "no revolute or prismatic joint" in err[0]


def test_without_pybullet_the_command_says_what_to_install(tmp_path, capsys, monkeypatch):
    monkeypatch.setitem(sys.modules, "pybullet", None)  # import pybullet now raises ImportError
    with pytest.raises(bullet.MissingDependency, match=r"\.\[render\]"):
        bullet.require()
    assert main(["data", "render-sapien", str(tmp_path / "out"), "--urdf", MODELS[0]]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and 'pip install -e ".[render]"' in err[0]


def test_a_set_is_never_rendered_into_a_folder_that_holds_files(tmp_path, capsys):
    out = tmp_path / "old"
    out.mkdir()
    (out / "meta.json").write_text("{}")
    assert main(["data", "render-sapien", str(out), "--urdf", MODELS[0], "--n-train", "1"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "not empty" in err[0]
    assert [p.name for p in out.iterdir()] == ["meta.json"] and (out / "meta.json").read_text() == "{}"


def test_the_bundled_arms_tiny_is_what_its_command_renders(tmp_path):
    """tiny_data/arms_tiny's README command, on its first objects of each split (the objects of a
    set do not depend on its counts), gives the bundled bytes with the pybullet it was made with."""
    from importlib.metadata import version

    from ogc_ref.paths import tiny_data

    if version("pybullet") != "3.2.7":
        pytest.skip(f"arms_tiny was rendered with pybullet 3.2.7, this is {version('pybullet')}")
    models = ["kuka_iiwa/model.urdf", "franka_panda/panda.urdf", "xarm/xarm6_robot.urdf"]
    assert " ".join(f"--urdf {m}" for m in models) in (tiny_data() / "arms_tiny" / "README.md").read_text()
    render_sapien.generate(tmp_path / "a", models, seed=0, n_train=2, n_val=1, n_test=1)
    for name in ("000000", "000001", "100000", "200000"):
        f = f"data/{name}.npz"
        assert (tmp_path / "a" / f).read_bytes() == (tiny_data() / "arms_tiny" / f).read_bytes(), f


def test_a_slider_without_travel_holds_still(tmp_path):
    path = _urdf(
        tmp_path,
        DOOR_AND_WHEEL
        + """\
        <link name="slider"><visual><geometry><box size="0.1 0.1 0.1"/></geometry></visual></link>
        <joint name="free_slide" type="prismatic"><parent link="base"/><child link="slider"/>
          <origin xyz="0 0 0.25"/><axis xyz="1 0 0"/>
          <limit lower="0" upper="0" effort="1" velocity="1"/></joint>
        """,
    )
    cfg = render_sapien.RenderConfig()
    with bullet.Model(path) as m:
        info = render_sapien.survey(m, cfg)
        names = {j["index"]: j["name"] for j in m.joints}
        assert [names[j] for j in info["visible"]] == ["hinge"]
        obj = render_sapien.make_object(np.random.default_rng([0, 0]), m, info, cfg)
        slide = next(j["index"] for j in m.joints if j["name"] == "free_slide")
        assert obj["moving"] == ["hinge"] and all(s[slide] == 0.0 for s in obj["states"])


def test_a_file_pybullet_cannot_read_is_named_with_its_reason(tmp_path):
    path = _urdf(tmp_path, """\
        <link name="s"><visual><geometry><box size="0.1 0.1 0.1"/></geometry></visual></link>
        <joint name="j" type="prismatic"><parent link="base"/><child link="s"/><axis xyz="1 0 0"/></joint>
        """)  # fmt: skip
    with pytest.raises(ValueError, match="cannot load it") as e:
        bullet.Model(path)
    assert str(path) in str(e.value) and "joint" in str(e.value)  # pybullet's own reason


def test_a_partnet_mobility_folder_is_read_as_its_objects(tmp_path, capsys):
    """--urdf-dir DIR takes DIR/*/mobility.urdf (PartNet-Mobility's layout) in sorted order."""
    for name in ("102", "101"):
        (tmp_path / "pm" / name).mkdir(parents=True)
        _urdf(tmp_path / "pm" / name, DOOR_AND_WHEEL, name="mobility.urdf")
    (tmp_path / "pm" / "notes").mkdir()  # a folder without mobility.urdf is not an object
    found = render_sapien.find_models(urdf_dir=tmp_path / "pm")
    assert [p.parent.name for p in found] == ["101", "102"]
    out = tmp_path / "set"
    assert main(["data", "render-sapien", str(out), "--urdf-dir", str(tmp_path / "pm"),
                 "--n-train", "2", "--n-val", "0", "--n-test", "0", "--n-points", "256"]) == 0  # fmt: skip
    assert "train 2" in capsys.readouterr().out
    d = open_dataset(out, allow_pickle=True)
    assert d.load_item(0)["pc"].shape == (4, 256, 3)
    assert "101/mobility.urdf" in (out / "README.md").read_text()
    with pytest.raises(FileNotFoundError, match="mobility.urdf"):
        render_sapien.find_models(urdf_dir=tmp_path / "pm" / "notes")


def test_a_missing_mesh_of_an_sdf_is_named(tmp_path):
    path = tmp_path / "m.sdf"
    path.write_text(textwrap.dedent("""\
        <?xml version="1.0"?>
        <sdf version="1.6"><world name="w"><model name="m">
          <link name="base"><visual name="v">
            <geometry><box><size>0.3 0.3 0.3</size></box></geometry></visual></link>
          <link name="lid"><visual name="v">
            <geometry><mesh><uri>meshes/lid.obj</uri></mesh></geometry></visual></link>
          <joint name="j" type="revolute"><parent>base</parent><child>lid</child>
            <axis><xyz>1 0 0</xyz><limit><lower>0</lower><upper>1</upper></limit></axis></joint>
        </model></world></sdf>
        """))  # fmt: skip
    with pytest.raises(FileNotFoundError, match="meshes/lid.obj"):
        bullet.Model(path)


def test_a_model_that_cannot_move_visibly_is_left_out_of_a_set_of_several(tmp_path, capsys):
    still = _urdf(tmp_path, """\
        <link name="wheel"><visual><origin rpy="1.5708 0 0"/>
          <geometry><cylinder radius="0.12" length="0.05"/></geometry></visual></link>
        <joint name="axle" type="continuous"><parent link="base"/><child link="wheel"/>
          <origin xyz="0.1 -0.235 0"/><axis xyz="0 1 0"/></joint>
        """, name="cart.urdf")  # fmt: skip
    door = _urdf(tmp_path, DOOR_AND_WHEEL, name="door.urdf")
    out = tmp_path / "set"
    assert main(["data", "render-sapien", str(out), "--urdf", str(still), str(door),
                 "--n-train", "2", "--n-val", "0", "--n-test", "0", "--n-points", "256"]) == 0  # fmt: skip
    cap = capsys.readouterr()
    assert "left out" in cap.err and "cart.urdf" in cap.err and "axle" in cap.err
    readme = (out / "README.md").read_text()
    assert "drawn in turn: " in readme and "Left out:" in readme and "cart.urdf" in readme
    with pytest.raises(ValueError, match="moves anything visible"):  # alone, it is an error
        render_sapien.generate(tmp_path / "none", [still], n_train=1, n_val=0, n_test=0)
