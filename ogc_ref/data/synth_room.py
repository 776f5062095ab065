"""OGC-DR-like dynamic rooms written in the official OGC-DR layout.

A room is a floor (y = -0.5, thickness 0.01, not kept in the points) of size 1 x U(0.6, 1)
(axis chosen at random) with walls; 4-8 solid objects (boxes, cylinders, tables, chairs,
lamps, sofas built from boxes and cylinders) of longest side in the official per-count
scale intervals (8 objects: 0.2-0.3 ... 4 objects: 0.25-0.45), standing on the floor, initial
yaw U(0, 360), non-overlapping xz bounding boxes. In each of the next 3 frames every object
turns by U(-10, 10) deg about y (p = 0.6) or about x or z (p = 0.2 each), is put back onto
the floor, and shifts in x and z by +-U(0.02, 0.04) each (the official lower bound that
enforces motion); placements that overlap another object or leave the room are redrawn
(as in the official `build_ogcdr.py`). Points: 8 x n_points area-weighted surface samples,
furthest-point subsampled to n_points (official: 100k then FPS to 2048).

Layout written (official): ROOT/data/{train,val,test}.lst, ROOT/data/<NN_XXXXXX>/pc_XX.npy
(N, 3) float32 (world frame), segm_XX.npy (N,) int16 ids 1..K, pose_XX.npy (K, 4, 4) float64.
Deterministic: scene k of a split comes from default_rng([seed, split offset + k]).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from . import fileio
from . import geometry as G

DEG = np.pi / 180
GROUND_LEVEL = -0.5 + 0.01
WALL = 0.01
SPLIT_OFFSET = {"train": 0, "val": 100000, "test": 200000}
SCALE_INTERVALS = {8: (0.2, 0.3), 7: (0.2, 0.35), 6: (0.25, 0.35), 5: (0.25, 0.4), 4: (0.25, 0.45)}


def _solid(rng):
    """Canonical object: primitives centred at the bbox centre, longest side 1 (scaled later)."""
    kind = rng.choice(["box", "cylinder", "table", "chair", "lamp", "sofa"])
    if kind == "box":
        prims = [G.box((0, 0, 0), rng.uniform(0.4, 1.0, 3))]
    elif kind == "cylinder":
        prims = [G.cyl((0, 0, 0), rng.uniform(0.2, 0.5), rng.uniform(0.4, 1.0))]
    elif kind == "table":
        w, d, h, t, leg = rng.uniform(0.7, 1.0), rng.uniform(0.5, 1.0), rng.uniform(0.5, 0.8), 0.06, 0.07
        prims = [G.box((0, h - t / 2, 0), (w, t, d))]
        prims += [
            G.box((sx * (w / 2 - leg), (h - t) / 2, sz * (d / 2 - leg)), (leg, h - t, leg))
            for sx in (-1, 1)
            for sz in (-1, 1)
        ]
    elif kind == "chair":
        w, hs, hb, t, leg = rng.uniform(0.5, 0.7), rng.uniform(0.4, 0.5), rng.uniform(0.4, 0.5), 0.06, 0.06
        prims = [G.box((0, hs - t / 2, 0), (w, t, w)), G.box((0, hs + hb / 2, -w / 2 + t / 2), (w, hb, t))]
        prims += [
            G.box((sx * (w / 2 - leg), (hs - t) / 2, sz * (w / 2 - leg)), (leg, hs - t, leg))
            for sx in (-1, 1)
            for sz in (-1, 1)
        ]
    elif kind == "lamp":
        r, hp, rs = rng.uniform(0.15, 0.25), rng.uniform(0.6, 0.9), rng.uniform(0.2, 0.3)
        prims = [
            G.cyl((0, 0.02, 0), r, 0.04),
            G.cyl((0, 0.04 + hp / 2, 0), 0.03, hp),
            G.cyl((0, 0.04 + hp, 0), rs, 0.25),
        ]
    else:  # sofa: seat, back, two arms
        w, d, hs, hb = (
            rng.uniform(0.8, 1.0),
            rng.uniform(0.35, 0.5),
            rng.uniform(0.2, 0.3),
            rng.uniform(0.2, 0.3),
        )
        a = 0.1
        prims = [
            G.box((0, hs / 2, 0), (w, hs, d)),
            G.box((0, hs + hb / 2, -d / 2 + a / 2), (w, hb, a)),
            G.box((-w / 2 + a / 2, hs + a / 2, 0), (a, a, d)),
            G.box((w / 2 - a / 2, hs + a / 2, 0), (a, a, d)),
        ]
    v = np.concatenate([G.vertices(p) for p in prims])
    c, ext = 0.5 * (v.min(0) + v.max(0)), (v.max(0) - v.min(0)).max()
    out = []
    for p in prims:
        q = dict(p)
        T = p["T"].copy()
        T[:3, 3] = (T[:3, 3] - c) / ext
        q["T"], q["size"] = T, p["size"] / ext
        out.append(q)
    return out, str(kind)


def _scaled(prims, s):
    out = []
    for p in prims:
        T = p["T"].copy()
        T[:3, 3] *= s
        out.append({"kind": p["kind"], "T": T, "size": p["size"] * s})
    return out


def _xz_box(verts):
    return np.array([verts[:, [0, 2]].min(0), verts[:, [0, 2]].max(0)])


def _overlap(a, b):
    return bool(np.all(np.abs(a.sum(0) - b.sum(0)) / 2 < ((a[1] - a[0]) + (b[1] - b[0])) / 2))


def _inside(box, xz_range):
    lo, hi = -xz_range / 2 + WALL, xz_range / 2 - WALL
    return bool(np.all(box[0] >= lo) and np.all(box[1] <= hi))


def _grounded(R, t_xz, verts_local):
    """Pose with rotation R, xz translation t_xz, lifted so the lowest vertex is on the floor."""
    w = verts_local @ R.T
    T = G.make_T(R, [t_xz[0], GROUND_LEVEL - w[:, 1].min(), t_xz[1]])
    return T


def _first_frame(rng, verts, xz_range, max_iter=1000):
    poses, boxes = [], []
    for v in verts:
        R = G.rot((0, 1, 0), rng.uniform(0, 360) * DEG)
        w = v @ R.T
        ext = w[:, [0, 2]].max(0) - w[:, [0, 2]].min(0)
        for _ in range(max_iter):
            loc0 = -xz_range / 2 + WALL + rng.uniform(0, 1, 2) * (xz_range - ext - 2 * WALL)
            box = np.array([loc0, loc0 + ext])
            if not any(_overlap(box, b) for b in boxes):
                break
        else:
            return None
        boxes.append(box)
        poses.append(_grounded(R, loc0 - w[:, [0, 2]].min(0), v))
    return poses


def _next_frame(rng, verts, poses, xz_range, max_iter=1000):
    new, boxes = [], []
    for v, T in zip(verts, poses):
        if rng.uniform() < 0.6:
            axis = (0, 1, 0)
        else:
            axis = (1, 0, 0) if rng.uniform() < 0.5 else (0, 0, 1)
        R = G.rot(axis, rng.uniform(-10, 10) * DEG) @ T[:3, :3]
        base = _grounded(R, T[[0, 2], 3], v)
        for _ in range(max_iter):
            d = rng.uniform(0.02, 0.04, 2) * rng.choice([-1.0, 1.0], 2)
            cand = base.copy()
            cand[[0, 2], 3] += d
            box = _xz_box(G.transform(cand, v))
            if _inside(box, xz_range) and not any(_overlap(box, b) for b in boxes):
                break
        else:
            return None
        boxes.append(box)
        new.append(cand)
    return new


def _sample_frame(rng, objs, poses, n_points, xz_range, oversample=8):
    from ogc_ref.ops import furthest_point_sample

    prims, owner = [], []
    for k, (o, T) in enumerate(zip(objs, poses)):
        for p in o:
            q = dict(p)
            q["T"] = T @ p["T"]
            prims.append(q)
            owner.append(k)
    x, which = G.sample(prims, oversample * n_points, rng)
    segm = np.asarray(owner)[which] + 1
    keep = x[:, 1] > GROUND_LEVEL - 1e-4
    keep &= np.all(np.abs(x[:, [0, 2]]) < xz_range / 2 - WALL + 1e-4, axis=1)
    x, segm = x[keep].astype(np.float32), segm[keep]
    perm = rng.permutation(x.shape[0])  # FPS starts at index 0: make that a random point
    x, segm = x[perm], segm[perm]
    idx = np.asarray(furthest_point_sample(x[None], n_points)[0])
    return x[idx], segm[idx].astype(np.int16)


def make_room(rng, *, n_points=2048, n_frames=4, n_objects=None):
    """One scene: dict pc (F, N, 3) float32, segm (F, N) int16, pose (F, K, 4, 4) float64, kinds."""
    while True:
        K = int(n_objects or rng.integers(4, 9))
        lo, hi = SCALE_INTERVALS.get(K, (0.2, 0.45))
        objs, kinds = [], []
        for _ in range(K):
            prims, kind = _solid(rng)
            objs.append(_scaled(prims, rng.uniform(lo, hi)))
            kinds.append(kind)
        r = rng.uniform(0.6, 1.0)
        xz_range = np.array([1.0, r]) if rng.uniform() < 0.5 else np.array([r, 1.0])
        verts = [np.concatenate([G.vertices(p) for p in o]) for o in objs]
        poses = _first_frame(rng, verts, xz_range)
        if poses is None:
            continue
        seq = [poses]
        for _ in range(20 * n_frames):
            if len(seq) == n_frames:
                break
            nxt = _next_frame(rng, verts, seq[-1], xz_range)
            if nxt is not None:
                seq.append(nxt)
        if len(seq) < n_frames:
            continue
        pcs, segms = zip(*(_sample_frame(rng, objs, P, n_points, xz_range) for P in seq))
        return {"pc": np.stack(pcs), "segm": np.stack(segms), "pose": np.array(seq), "kinds": kinds}


def generate(out_dir, *, seed=0, n_train=20, n_val=4, n_test=8, n_points=2048, n_frames=4, readme=True):
    """Write an OGC-DR-layout set of synthetic rooms to out_dir; returns {split: [scene names]}.

    n_points: 2048 like OGC-DR; 512 or 1024 is the CPU preset (the bundled ogcdr_tiny uses 1024).
    """
    out = Path(out_dir)
    lists = {}
    for split, n in (("train", n_train), ("val", n_val), ("test", n_test)):
        if int(n) < 0:
            raise ValueError(f"n_{split} must be >= 0, got {n}")
        names = []
        for k in range(int(n)):
            rid = SPLIT_OFFSET[split] + k
            room = make_room(np.random.default_rng([int(seed), rid]), n_points=n_points, n_frames=n_frames)
            name = f"{room['pose'].shape[1]:02d}_{rid:06d}"
            for f in range(n_frames):
                d = out / "data" / name
                fileio.write_npy(d / f"pc_{f:02d}.npy", room["pc"][f].astype(np.float32))
                fileio.write_npy(d / f"segm_{f:02d}.npy", room["segm"][f].astype(np.int16))
                fileio.write_npy(d / f"pose_{f:02d}.npy", room["pose"][f].astype(np.float64))
            names.append(name)
        (out / "data").mkdir(parents=True, exist_ok=True)
        (out / "data" / f"{split}.lst").write_text("".join(n + "\n" for n in names))
        lists[split] = names
    if readme:
        args = f"--seed {seed} --n-train {n_train} --n-val {n_val} --n-test {n_test} --n-points {n_points}"
        (out / "README.md").write_text(
            "# Synthetic OGC-DR-like dynamic rooms (official OGC-DR layout)\n\n"
            "Generated by ogc-ref, deterministically (same command -> same bytes):\n\n"
            f"    ogc-ref data synth-room {out_dir} {args}\n\n"
            "Not real OGC-DR data: 4-8 solids (boxes, cylinders, tables, chairs, lamps, sofas) on a floor,\n"
            "moving rigidly over 4 frames (rotation +-10 deg about y/x/z w.p. 0.6/0.2/0.2, x-z shifts of\n"
            "0.02-0.04). See docs/data.md.\n"
        )
    return lists
