"""benchmarks/part_gain.py: the gain of the true parts is 1 on a flow that moves each part rigidly,
0 for one segment, and the gain of masks follows their argmax."""

import importlib.util
from pathlib import Path

import numpy as np

from .shapes import box, rotation

_spec = importlib.util.spec_from_file_location(
    "part_gain", Path(__file__).resolve().parents[1] / "benchmarks" / "part_gain.py")
part_gain = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(part_gain)


def _two_parts(rng, n=200):
    """Frames (2, n, 3), their flows and parts: part 1 turns 20 deg about z, part 0 holds still."""
    pcs, flows, segms = [], [], []
    for _ in range(2):
        base, part = box(rng, n // 2, (0.5, 0.3, 0.3)), box(rng, n // 2, (0.2, 0.2, 0.2), (0.5, 0, 0))
        p = np.concatenate([base, part])
        s = np.r_[np.zeros(n // 2, int), np.ones(n // 2, int)]
        f = np.where(s[:, None] == 1, p @ rotation([0, 0, 1], 20.0).T - p, 0.0)
        pcs.append(p), flows.append(f), segms.append(s)
    return np.stack(pcs)[None], np.stack(flows)[None], np.stack(segms)[None]


def test_true_parts_explain_a_rigid_per_part_flow_and_one_segment_does_not():
    pcs, flows, segms = _two_parts(np.random.default_rng(0))
    truth = np.eye(2)[segms]
    one, g_true, g_masks = part_gain.gains(pcs, flows, segms, 0.9 * truth + 0.05)
    assert one > 0 and abs(g_true - 1.0) < 1e-6 and abs(g_masks - 1.0) < 1e-6  # soft masks: their argmax
    _, _, g_one = part_gain.gains(pcs, flows, segms, np.ones(segms.shape + (3,)) * [0.5, 0.3, 0.2])
    assert abs(g_one) < 1e-9
