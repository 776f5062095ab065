"""Registration without correspondences: ICP of several hypotheses, the exhaustive pose search,
the two-sided Chamfer distance."""

import numpy as np
import pytest

from ogc_ref.registration import icp, search_motion, transform_points, two_sided_chamfer
from ogc_ref.surface import surface_normals

from .shapes import box, rotation


def _pair(seed, size, deg, axis, t, n=512):
    """A box and an independent resampling of it moved by (rotation(axis, deg), t)."""
    rng = np.random.default_rng(seed)
    R = rotation(axis, deg)
    a, b = box(rng, n, size), box(rng, n, size) @ R.T + t
    return a, b, R, np.asarray(t)


def _error(x, R, t, R_true, t_true):
    return np.linalg.norm(x @ (R - R_true).T + t - t_true, axis=1).mean()


def test_icp_recovers_a_small_motion_for_every_hypothesis():
    a, b, R, t = _pair(0, (0.5, 0.35, 0.25), 6.0, [1, 2, 0.5], [0.04, -0.02, 0.03])
    na, nb = surface_normals(a, 12), surface_normals(b, 12)
    W = np.ones((2, 512))
    W[1, 256:] = 0.0  # the second hypothesis fits half of the points
    for kw in (dict(trim=1.0), dict(trim=0.5), dict(symmetric=True)):
        Re, te = icp(a, b, na, nb, W, np.tile(np.eye(3), (2, 1, 1)), np.zeros((2, 3)), 20, (0.15, 0.05), **kw)
        assert Re.shape == (2, 3, 3) and te.shape == (2, 3)
        np.testing.assert_allclose(Re @ np.swapaxes(Re, 1, 2), np.tile(np.eye(3), (2, 1, 1)), atol=1e-12)
        for h in range(2):  # measured 0.0006-0.0014 (spacing ~0.03, motion ~0.05)
            assert _error(a, Re[h], te[h], R, t) < 0.003, (kw, h)


def test_search_finds_a_turn_outside_the_basin_of_icp():
    a, b, R, t = _pair(1, (0.5, 0.15, 0.35), 30.0, [0, 1, 0], [0.03, 0.0, 0.02], n=400)
    nb = surface_normals(b, 12)
    Ri, ti = icp(a, b, surface_normals(a, 12), nb, np.ones((1, 400)), np.eye(3)[None], np.zeros((1, 3)),
                 20, (0.15, 0.05), trim=0.5)
    Rs, ts = search_motion(a, b, nb)
    assert Rs.shape == (1, 3, 3) and ts.shape == (1, 3)
    # measured 0.10 from the identity, 0.0014 by the search (seeds 0-2: 0.0006-0.0014)
    assert _error(a, Ri[0], ti[0], R, t) > 0.05
    assert _error(a, Rs[0], ts[0], R, t) < 0.005


def test_two_sided_chamfer_and_transform_points():
    a, b, _, _ = _pair(2, (0.5, 0.35, 0.25), 0.0, [0, 0, 1], [0.0, 0.0, 0.0])
    assert two_sided_chamfer(a, a, 0.1) == 0.0 and two_sided_chamfer(a[:2], a, 0.1) == np.inf
    assert two_sided_chamfer(a, b, 0.1) == two_sided_chamfer(b, a, 0.1) > 0
    assert two_sided_chamfer(a, b + 1.0, 0.1) == pytest.approx(2 * 0.1**2)  # every distance capped
    R = np.stack([np.eye(3), rotation([0, 0, 1], 90.0)])
    q = transform_points(R, np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]]), a[:3])
    assert q.shape == (2, 3, 3)
    np.testing.assert_allclose(q[0], a[:3])
    np.testing.assert_allclose(q[1], a[:3] @ R[1].T + [1.0, 0.0, 0.0])
