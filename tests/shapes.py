"""Synthetic surfaces for the geometry tests (tests/test_surface.py, test_registration.py,
test_flow.py): points sampled on the faces of boxes, and rotations about an axis."""

import numpy as np


def box(rng, n, size, center=(0.0, 0.0, 0.0)):
    """n points (n, 3) float64 uniform on the surface of an axis-aligned box of the given size."""
    size = np.asarray(size, float)
    areas = np.array([size[1] * size[2]] * 2 + [size[0] * size[2]] * 2 + [size[0] * size[1]] * 2)
    f = rng.choice(6, n, p=areas / areas.sum())
    u = rng.uniform(-0.5, 0.5, (n, 3)) * size
    ax = f // 2
    u[np.arange(n), ax] = np.where(f % 2, 0.5, -0.5) * size[ax]
    return u + np.asarray(center)


def rotation(axis, deg):
    """The rotation (3, 3) by deg degrees about axis (3,)."""
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    a = np.deg2rad(deg)
    return np.eye(3) + np.sin(a) * K + (1 - np.cos(a)) * K @ K
