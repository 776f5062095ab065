"""`ogc-ref show`, viz helpers and `ogc-ref data` commands produce what they say."""

import numpy as np
import pytest

from ogc_ref.cli import main
from ogc_ref.viz import match_labels, plot_segmentations


def test_show_writes_png(tmp_path, capsys):
    out = tmp_path / "fig.png"
    assert main(["show", "sapien_tiny", "--split", "test", "--index", "1", "--out", str(out)]) == 0
    import matplotlib.image as mpimg

    img = mpimg.imread(out)
    assert img.shape[0] > 300 and img.shape[1] > 900
    # coloured (non-grey) pixels exist: parts are drawn in palette colours
    rgb = img[..., :3]
    assert (np.ptp(rgb, axis=2) > 0.3).mean() > 0.002


def test_show_room_from_above(tmp_path, capsys):
    """OGC-DR data: the top views and the flow from above, plus one 3-D thumbnail per object."""
    out = tmp_path / "room.png"
    assert main(["show", "ogcdr_tiny", "--split", "test", "--index", "0", "--out", str(out)]) == 0
    import matplotlib.image as mpimg

    img = mpimg.imread(out)
    assert img.shape[0] > 600 and img.shape[1] > 1200
    assert (np.ptp(img[..., :3], axis=2) > 0.3).mean() > 0.002


def test_top_view_and_grid(tmp_path):
    from ogc_ref.viz import flat_view, plot_segmentation_grid

    pc = np.array([[0.1, 0.5, 0.2], [0.3, -0.2, -0.4], [0.0, 0.0, 0.0]])
    xy, order = flat_view(pc, "top")
    np.testing.assert_array_equal(xy, [[0.1, -0.2], [0.3, 0.4], [0.0, -0.0]])  # x right, z down the page
    assert order.tolist() == [1, 2, 0]  # the highest point is drawn last
    with pytest.raises(ValueError, match="view"):
        flat_view(pc, "side")
    rng = np.random.default_rng(0)
    cloud = rng.uniform(-0.5, 0.5, (300, 3))
    gt = (cloud[:, 0] > 0).astype(int) + 1
    rows = [("room v0", cloud, {"ground truth": gt, "one segment": np.zeros(300, int)})]
    out = plot_segmentation_grid(rows, tmp_path / "grid.png", view="top")
    assert out.stat().st_size > 5000
    with pytest.raises(ValueError, match="view"):
        plot_segmentation_grid(rows, tmp_path / "x.png", view="side")


def test_show_bad_index_is_clean_error(capsys):
    assert main(["show", "sapien_tiny", "--index", "100000", "--out", "/dev/null"]) == 2
    assert "out of range" in capsys.readouterr().err


def test_pickle_flag_cli(tmp_path, capsys):
    assert (
        main(["data", "synth-sapien", str(tmp_path / "s"), "--n-train", "1", "--n-val", "0", "--n-test", "1"])
        == 0
    )
    assert main(["show", str(tmp_path / "s"), "--out", str(tmp_path / "a.png")]) == 2
    assert "--allow-pickle" in capsys.readouterr().err
    assert main(["show", str(tmp_path / "s"), "--allow-pickle", "--out", str(tmp_path / "a.png")]) == 0


def test_plot_segmentations_and_matching(tmp_path):
    rng = np.random.default_rng(0)
    pc = rng.normal(size=(200, 3))
    gt = (pc[:, 0] > 0).astype(int)
    pred = 5 - gt  # same partition, other ids
    np.testing.assert_array_equal(match_labels(gt, pred), gt)
    out = plot_segmentations(pc, [gt, pred], ["gt", "pred"], tmp_path / "seg.png")
    assert (tmp_path / "seg.png").stat().st_size > 10000 and out == tmp_path / "seg.png"


def test_notebook_setup_reads_the_environment(monkeypatch, capsys):
    import importlib.util

    import matplotlib

    from ogc_ref.viz import notebook_setup

    monkeypatch.setenv("OGC_REF_FAST", "1")
    monkeypatch.setenv("OGC_REF_NO_TORCH", "1")
    assert notebook_setup(dpi=50, blas_threads=0) == (True, False)  # torch disabled even when installed
    assert matplotlib.rcParams["figure.dpi"] == 50
    assert capsys.readouterr().out == ""  # silent: a notebook's outputs speak of the method only
    monkeypatch.setenv("OGC_REF_FAST", "0")
    monkeypatch.delenv("OGC_REF_NO_TORCH")
    fast, have_torch = notebook_setup(torch_threads=0, blas_threads=0)
    assert not fast and have_torch == (importlib.util.find_spec("torch") is not None)


def test_show_segmentation_grid_keeps_the_backend(monkeypatch):
    pytest.importorskip("IPython")
    inline = "module://matplotlib_inline.backend_inline"  # a notebook's backend
    pytest.importorskip("matplotlib_inline")
    import IPython.display
    import matplotlib

    from ogc_ref.viz import show_segmentation_grid

    shown = []
    monkeypatch.setattr(IPython.display, "display", shown.append)

    rng = np.random.default_rng(0)
    pc = rng.normal(size=(100, 3))
    gt = (pc[:, 0] > 0).astype(int)
    before = matplotlib.get_backend()
    matplotlib.use(inline)  # another backend than the Agg that plot_segmentation_grid switches to
    try:
        assert show_segmentation_grid([("frame", pc, {"truth": gt, "pred": 1 - gt})], dpi=50) is None
        assert matplotlib.get_backend() == inline
    finally:
        matplotlib.use(before)
    (image,) = shown
    assert image.data[:8] == b"\x89PNG\r\n\x1a\n" and len(image.data) > 1000


def test_setting_line_names_the_setting_and_its_sizes():
    from ogc_ref import viz

    assert viz.setting_line(False) == "full setting"
    assert viz.setting_line(True, N_PAIRS=3, PRESET="fast") == (
        "short setting (OGC_REF_FAST=1): N_PAIRS = 3, PRESET = fast")
    with pytest.raises(ValueError, match="fast"):
        viz.setting_line("0")
