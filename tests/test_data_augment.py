"""augment_transform: official semantics, points and flows consistent, seeded."""

import numpy as np
import pytest

from ogc_ref.data import augment_transform


def _pair(rng, N=100):
    pc1 = rng.normal(size=(N, 3))
    flow1 = rng.normal(size=(N, 3)) * 0.1
    pc2 = rng.normal(size=(N, 3))
    flow2 = rng.normal(size=(N, 3)) * 0.1
    return np.stack([pc1, pc2]), np.stack([flow1, flow2])


def test_flow_stays_difference_of_transformed_points():
    rng = np.random.default_rng(0)
    pcs, flows = _pair(rng)
    a_p, a_f = augment_transform(pcs, flows, np.random.default_rng(1), shift_range=(0.1, 0.1, 0.1), n_view=3)
    assert a_p.shape == (6, 100, 3) and a_f.shape == (6, 100, 3)
    for v in range(3):
        # the transform is affine: T(p + f) = T(p) + A f, with A recovered from the points
        src = np.concatenate([pcs[0], pcs[1]])
        dst = np.concatenate([a_p[2 * v], a_p[2 * v + 1]])
        X = np.concatenate([src, np.ones((200, 1))], 1)
        M = np.linalg.lstsq(X, dst, rcond=None)[0]
        np.testing.assert_allclose(X @ M, dst, atol=1e-10)
        for k in range(2):
            target = np.concatenate([pcs[k] + flows[k], np.ones((100, 1))], 1) @ M
            np.testing.assert_allclose(a_p[2 * v + k] + a_f[2 * v + k], target, atol=1e-10)


def test_y_rotation_scale_and_seed():
    rng = np.random.default_rng(0)
    pcs, flows = _pair(rng)
    a1 = augment_transform(pcs, flows, np.random.default_rng(7))
    a2 = augment_transform(pcs, flows, np.random.default_rng(7))
    np.testing.assert_array_equal(a1[0], a2[0])
    # SAPIEN default: rotation about y only, no shift -> y only scaled by s_y in [0.95, 1.05]
    ratio = a1[0][:, :, 1] / np.concatenate([pcs, pcs])[:, :, 1]
    assert np.all((ratio > 0.95 - 1e-9) & (ratio < 1.05 + 1e-9))
    r = np.linalg.norm(a1[0][:, :, [0, 2]], axis=2) / np.linalg.norm(
        np.concatenate([pcs, pcs])[:, :, [0, 2]], axis=2
    )
    assert np.all((r > 0.95 - 1e-9) & (r < 1.05 + 1e-9))


def test_aug_pc2_keeps_flows_pointing_at_targets():
    rng = np.random.default_rng(0)
    pc1 = rng.normal(size=(80, 3))
    flow1 = rng.normal(size=(80, 3)) * 0.1
    pcs, flows = np.stack([pc1, pc1 + flow1]), np.stack([flow1, -flow1])
    a_p, a_f = augment_transform(
        pcs, flows, np.random.default_rng(2), degree_range=(0, 10, 0), shift_range=(0.05,) * 3,
        aug_pc2={"degree_range": (5, 5, 5), "shift_range": (0.01,) * 3},
    )  # fmt: skip
    # frame 2 was the exact target of frame 1: it still is after frame 2's extra motion
    np.testing.assert_allclose(a_p[0] + a_f[0], a_p[1], atol=1e-10)
    np.testing.assert_allclose(a_p[1] + a_f[1], a_p[0], atol=1e-10)


def test_bad_shapes():
    with pytest.raises(ValueError, match="pcs must be"):
        augment_transform(np.zeros((3, 10, 3)), None, np.random.default_rng(0))
    p, f = augment_transform(np.zeros((2, 10, 3)), None, np.random.default_rng(0))
    assert f is None and p.shape == (4, 10, 3)
