"""Golden adapters for ogc_ref.data (see adapters/__init__.py for the contract)."""

from __future__ import annotations

import numpy as np

from ogc_ref.data import augment as _aug
from ogc_ref.data import labels as _lab


def _labels(inputs, params):
    segm = np.asarray(inputs["in/segm_raw"]).astype(np.int64)
    K = int(params["K"])
    out = {
        "out/compress_label_id": np.stack([_lab.compress_label_id(s) for s in segm]),
        "out/segm_to_mask_K": _lab.segm_to_mask(segm[0], K),
        "out/segm_to_mask_nomax": _lab.segm_to_mask(segm[0]),
    }
    m, v = _lab.batch_segm_to_mask(segm.copy(), K, 0)
    out["out/batch_segm_to_mask_thr0/masks"], out["out/batch_segm_to_mask_thr0/valids"] = m, v
    after = segm.copy()
    m, v = _lab.batch_segm_to_mask(after, K, 30, inplace=True)
    out["out/batch_segm_to_mask_thr30/masks"], out["out/batch_segm_to_mask_thr30/valids"] = m, v
    out["out/batch_segm_to_mask_thr30/segms_after_call"] = after
    confs = [np.asarray(inputs[f"in/confs/{b}"]) for b in range(segm.shape[0])]
    m, v = _lab.batch_segm_to_mask_withconf(segm.copy(), confs, K, 0)
    out["out/batch_segm_to_mask_withconf_thr0/masks"] = m
    out["out/batch_segm_to_mask_withconf_thr0/valids"] = v
    return out


def _fps_upsample(inputs, params):
    pc = np.asarray(inputs["in/pc"])
    feat = _lab.upsample_feat(
        pc[None], np.asarray(inputs["in/pc_fps"])[None], np.asarray(inputs["in/feat_fps"])[None]
    )
    return {
        "out/fps_idx": _lab.fps_downsample(pc, int(params["n_sample_point"])),
        "out/upsampled_feat": np.asarray(feat)[0],
    }


class _Recording:
    """Wraps a random source and keeps every `uniform` draw (the golden `inter/uniform_draw_<i>`)."""

    def __init__(self, rng):
        self.rng, self.draws = rng, []

    def uniform(self, low=0.0, high=1.0, size=None):
        d = np.asarray(self.rng.uniform(low, high, size), np.float64)
        self.draws.append(d)
        return d


def _augment(inputs, params):
    # The official call drew from NumPy's global legacy generator right after
    # np.random.seed(np_random_seed); a RandomState with that seed replays the same stream.
    args = params["aug_transform_args"]
    rng = _Recording(np.random.RandomState(int(params["np_random_seed"])))
    pcs, flows = _aug.augment_transform(
        np.asarray(inputs["in/pcs"]),
        np.asarray(inputs["in/flows"]),
        rng,
        scale_low=args["scale_low"],
        scale_high=args["scale_high"],
        degree_range=args["degree_range"],
        shift_range=args["shift_range"],
        aug_pc2=args.get("aug_pc2"),
    )
    out = {"out/aug_pcs": pcs, "out/aug_flows": flows}
    out.update({f"inter/uniform_draw_{i}": d for i, d in enumerate(rng.draws)})
    return out


ADAPTERS: dict = {
    "data_util_labels": _labels,
    "data_util_fps_upsample": _fps_upsample,
    "augment_transform": _augment,
}
