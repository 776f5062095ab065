"""Self-supervised scene flow at reduced scale: piecewise-rigid multi-motion ICP, no training.

OGC learns from scene flow that no human labelled (paper Section 3.1: "any self-supervised motion
estimator"); the paper uses FlowStep3D, a recurrent network too big to train on a CPU. This module
estimates the flow of one pair of frames, without labels and without training, from the structure
the data has: a few rigid parts, each moving with its own rigid motion.

    flow = estimate(pc1, pc2)                # pc1 (N, 3), pc2 (M, 3) -> (N, 3) float32
    flow12, flow21 = estimate_pair(pc1, pc2)   # both directions from one solution
    flow, labels = estimate_segments(pc1, pc2)  # and the rigid segments it comes from (N,)
    flows = estimate_views(pcs, [(0, 1), (1, 2), (2, 3)])  # an object's views: {(i, j): (N_i, 3)}

The default algorithm (mode "regions"; one pair, every step vectorised over motion hypotheses):

1. Surface normals of both frames from kNN covariances (k = 12), made robust at edges: each point
   takes the plane of the most planar neighbourhood among its neighbours' that passes through it.
2. Hypotheses: `n_seeds` regions (the `region_k` nearest neighbours of furthest-point seeds) plus the
   whole cloud, each aligned to frame 2 by *trimmed* point-to-plane ICP from the identity (only the
   best-matching half of the points pull: the dominant part wins instead of a compromise), then
   re-fitted once on all points it explains (local optimisation, as in LO-RANSAC); with
   `untrimmed` each region is also aligned by untrimmed ICP (docs/flow.md, sixth session). Preset
   `starts`: each region also starts rotated by +-15 and +-30 deg about x, y and z through its
   centroid (parts rotate 10-40 deg per step, outside the basin of ICP from the identity; hinges
   are near the camera axes), 6 x 12 more hypotheses.
3. Selection: hypothesis h gives point i the cost C[h, i] = truncated squared surface distance of
   R_h p_i + t_h to frame 2 (point-to-plane plus a small point-to-point part), averaged over the kNN
   graph of pc1; a greedy facility-location choice keeps motions that lower sum_i min_h C[h, i]
   by more than `penalty` points' worth of truncated cost.
4. EM: assign points to motions (mean-field Potts over the kNN graph; motions other than the first
   pay a `margin`), re-fit each motion on its points by symmetric point-to-plane ICP.
5. Two-frame co-segmentation (`cosegment` rounds, when more than one motion survives): frame 2
   gets labels too (frame 2 pulled back by each T^-1 onto frame 1), and from then on a point of
   frame 1 labelled k is scored only against the frame-2 points labelled k, and back. Under the
   base motion a moving part that overlaps its old position lands on *some* surface of frame 2,
   but not on a base-labelled one. Each round first re-searches every moving label's motion
   (`_search_motion`, relative to the base) between its points in the two frames, kept if it
   lowers their two-sided Chamfer, then re-assigns both frames (mean-field Potts).
6. Both ways (`both_ways`, presets default and fast): steps 2-5 also run from frame 2 (then
   inverted); the solution of lower two-frame energy (`_energy`: label-restricted costs of both
   frames + margins + `penalty` per label) is kept. The two solves start from different seed
   regions and fail on different pairs.
7. Base re-fit (`base_huber`, preset default 0.001): the kept base motion is re-fitted by
   symmetric point-to-plane ICP between the base-labelled points of both frames with a small
   Huber scale (all other ICP uses `huber`, 0.003 in the default preset). Thin plates give every
   point matches on both faces; a scale near the plate thickness lets those pull the fit off.
8. Multi-view (`multiview`, `estimate_views`, which `estimate_dataset` uses per object): the view
   pairs that were not solved get a base registration too (step 7, from the chained motion), and
   `posegraph.average_poses` gives one base pose per view that agrees best with all of them; each
   solved pair takes the averaged base motion unless it moves its base points > `multiview_gate`.
9. flow_i = R_l(i) p_i + t_l(i) - p_i for frame 1; frame 2's points take the inverse motion of
   their label (`estimate_pair`; `estimate_views` for all the view pairs of an object).

Mode "sequential" instead adds motions one at a time, each found by an exhaustive pose search
(rotations about x/y/z up to 40 deg x a translation grid on a distance field, then ICP, ranked by
the two-sided squared Chamfer distance) between the points that no motion explains yet.

Why surface distances: the two frames are sampled independently (spacing ~0.023-0.03 at 512
points, mean motion ~0.05), so a point-to-point objective (Chamfer) snaps each point to the other
frame's nearest *sample*. On flat faces the distance to the tangent plane of frame 2 is ~0 under the
true motion. On sapien_tiny's thin plates (thickness 0.015-0.03, about one spacing) it is not: the
two sides mix in every neighbourhood and the residual at the true motion is ~0.01.

Measured (bundled sapien_tiny, train objects 0-7, 24 forward pairs, threshold 0.01, 2 cores;
zero flow: EPE3D 0.0549, AccS 1.4 %, AccR 12.2 %, Outlier 100 %):

| variant (preset)                                            | EPE3D  | AccS % | AccR % | Outl % | s/pair |
|-------------------------------------------------------------|--------|--------|--------|--------|--------|
| free flow, 0.75 Chamfer + 0.25 smooth (issue 5, PyTorch)    | worse than zero flow              |        |
| NSFP-style MLP, squared Chamfer (issue 5, PyTorch)          | ~zero  |        | 52-68  |        | ~1     |
| first version tuned on box-only pairs (`boxes`)             | 0.0616 | 13.2   | 30.0   | 97.9   | 0.96   |
| PCA normals, one-sided, no trimming (`pca_one_sided`)       | 0.0613 | 17.0   | 26.8   | 97.3   | 0.57   |
| sequential search, no margin                                | 0.0693 | 24.5   | 45.4   | 97.9   | 1.3    |
| sequential search, margin 0.6, no EM (`sequential`)         | 0.0404 | 28.0   | 52.8   | 98.4   | 1.6    |
| regions, 12 seeds, one-sided refits, no margin              | 0.0399 | 30.0   | 49.1   | 96.1   | 0.54   |
| the same, point-to-point residuals                          | 0.0385 | 32.6   | 53.3   | 96.5   | 0.95   |
| default + 4 searched hypotheses (`search_regions=4`)        | 0.0363 | 46.7   | 59.3   | 91.4   | 1.5    |
| one rigid motion, trimmed + symmetric ICP (`rigid`)         | 0.0392 | 43.1   | 56.4   | 92.6   | 0.13   |
| regions, 6 seeds, symmetric refits, margin 0.3 (`regions`)  | 0.0357 | 45.5   | 58.4   | 91.9   | 0.45   |
| oracle: true part labels, ICP from the identity             | 0.0427 | 43.8   | 60.0   | 95.5   |        |
| oracle: true part labels, rotation starts + translation search | 0.0292 | 42.2 | 63.1   | 92.5   |        |
| --- second engineer (co-segmentation; machine loaded, timings pessimistic) --- |  |  |  |  |     |
| `regions` (the previous default, re-run)                    | 0.0357 | 45.5   | 58.4   | 91.9   | 0.47   |
| co-segmentation, 4 rounds, restricted ICP re-fits, no search | 0.0368 | 43.0  | 56.2   | 93.1   | 0.60   |
| co-segmentation, 2 rounds, per-label re-search (`cosegment`) | 0.0350 | 45.5  | 58.5   | 91.7   | 0.56   |
| the same, 4 rounds                                          | 0.0347 | 45.5   | 58.6   | 91.7   | 1.1    |
| the same + one label seeded with all unexplained points     | 0.0373 | 45.5   | 58.6   | 91.6   | 0.98   |
| + propose/verify labels from unexplained components (energy) | 0.0350 | 45.5  | 58.5   | 91.7   | 2.2    |
| selection also counting frame 2 (`sym_select`) only         | 0.0360 | 46.8   | 57.6   | 91.5   | 0.43   |
| sym_select + 4 searched + 1 all-unexplained hypothesis, no coseg | 0.0383 | 47.6 | 58.3 | 91.3  | 2.5    |
| the same + co-segmentation (`cosegment_search`)             | 0.0354 | 48.9   | 60.0   | 90.9   | 3.4    |
| PEARL-like: all 7 hypotheses as labels, coseg + label drop  | 0.0375 | 38.6   | 56.4   | 95.0   | 0.53   |
| co-segmentation, margin 0                                   | 0.0346 | 45.9   | 59.7   | 92.2   | 0.87   |
| co-segmentation, margin 0.08                                | 0.0342 | 46.0   | 59.9   | 92.2   | 0.94   |
| co-segmentation, margin 0.2                                 | 0.0344 | 45.6   | 59.2   | 91.7   | 0.81   |
| co-segmentation, margin 0.15, penalty 20                    | 0.0387 | 47.7   | 60.4   | 91.3   | 1.8    |
| co-segmentation, margin 0.15 (`cosegment_fast`, then default) | 0.0338 | 46.0   | 61.4   | 91.8   | 0.97   |
| the same, 3 rounds                                          | 0.0337 | 47.1   | 61.8   | 90.6   | 1.1    |
| the same (2 rounds), 8 seed regions                         | 0.0334 | 44.6   | 59.3   | 91.2   | 1.1    |
| default + rotated starts 15/30 deg per seed region         | 0.0379 | 47.3   | 63.1   | 92.4   | 1.9    |
| the same + sym_select                                       | 0.0392 | 49.0   | 58.5   | 93.0   | 2.1    |
| rotated starts, margin 0.3                                  | 0.0357 | 47.7   | 62.8   | 91.3   | 1.8    |
| rotated starts 20 deg only, penalty 80                      | 0.0351 | 45.0   | 59.9   | 92.7   | 0.86   |
| rotated starts 15/30, penalty 80 (120 the same) (`starts`)  | 0.0343 | 45.3   | 63.2   | 92.8   | 1.6    |
| oracle: true labels in BOTH frames, search relative to base | 0.0155 | -      | 75.0   | -      |        |

Held-out check (val, 10 objects, 30 forward pairs; zero 0.0527): previous default (`regions`)
0.0340 / AccS 40.7 / AccR 57.3 / Outlier 87.9 at 0.46 s; rigid 0.0342 / 39.2 / 58.6 / 88.6 at
0.18 s; `cosegment` 0.0332 / 40.7 / 57.3 / 87.9; `cosegment_search` 0.0326 / 41.0 / 57.5 / 89.4
at 3.1 s; default (margin 0.15) 0.0315 / 42.1 / 59.2 / 86.7 at 0.81 s; `starts` 0.0295 / 45.6 /
63.1 / 85.7 at 1.7 s (but worse on the full test and train splits: not the default; docs/flow.md).
All rows of every object (`ogc-ref flow`, default preset; zero flow in brackets): train 0.0291
(0.0584) AccR 60.7 %, val 0.0252 (0.0524) AccR 69.0 %, test 0.0280 (0.0566) AccR 62.4 %, ~0.4 s
per row; pooled 0.0284 (0.0573) = 0.496 x, AccR 62.0 %. Session 3's default (`both_ways`, Huber
0.01, no base re-fit, pair by pair): 0.0320 / 0.0284 / 0.0331, AccR 58.0 / 65.1 / 56.1 %; solved
one way (`cosegment_fast`): 0.0343 / 0.0309 / 0.0343; before co-segmentation: 0.0366 / 0.0326 /
0.0371. docs/flow.md has the tables of the third session (choosing among more solves, fusion,
other choice scores) and the fourth (Huber scale, base re-fit, multi-view averaging).
Bars of issue 5: EPE3D <= 0.5 x zero met on every split, narrowly (0.498 / 0.481 / 0.495); AccR
>= 60 % met on every split. What is left is mostly moving parts that stay inside the base label
(on test a quarter of the points, 0.020 of the 0.028; docs/flow.md).

Where co-segmentation stops: the hypotheses. On the 45 moving parts of the 24 tuning pairs the
global motion is off by 0.077 on the part, the best of the 7 region hypotheses by 0.057, the best
searched one by 0.164; only 7 % of parts have any hypothesis within 0.02 (searches from 8-12
seed regions of 48-110 points, relative to the base: 2-7 %; ICP from rotated starts of 8 regions:
18 %, 42 % within 0.03, but a region's own cost ranks the right start first for only 4 %).
With the true labels in both frames the same search reaches 0.28 x zero flow, AccR 75 %: finding
the parts is what is missing.

Where it fails: (a) moving parts rotate 10-40 deg per step, outside the basin of ICP from the
identity, and one-sided costs cannot rank poses of a plate (it fits on any plate of frame 2); the
two-sided squared Chamfer can (search between the true part point sets recovers most parts to
0.003-0.05), but (b) the sets of unexplained points that should feed it have precision 0.5-0.75 and
recall ~0.57, because moving parts overlap their old positions; (c) the residual base motion error
after trimmed ICP is ~0.014. On box-only scratch pairs (2-4 touching boxes, 30 pairs, zero 0.062)
the `boxes` preset reached EPE3D 0.027, AccR 65 %.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, replace

import numpy as np

from ogc_ref._validate import check_array, check_positive
from ogc_ref.ops import furthest_point_sample, knn

__all__ = [
    "FlowConfig",
    "PRESETS",
    "estimate",
    "estimate_dataset",
    "estimate_pair",
    "estimate_segments",
    "estimate_views",
    "flow_source",
    "surface_normals",
]


@dataclass(frozen=True)
class FlowConfig:
    normal_k: int = 12  # neighbours of the covariance that gives a normal (with its own point)
    robust_normals: bool = True  # take the most planar neighbouring plane through the point (edges)
    n_seeds: int = 6  # seed regions -> motion hypotheses (plus one for the whole cloud)
    region_k: int = 64  # points per seed region (~1/8 of a 512-point object)
    hyp_iters: int = 20  # ICP iterations of every hypothesis from the identity
    refit_iters: int = 8  # ICP iterations of each re-fit (local optimisation, EM)
    dmax: tuple = (0.15, 0.05)  # correspondence cut-off, annealed geometrically over hyp_iters
    dmax_refit: tuple = (0.05, 0.03)  # the same for re-fits that start close to the answer
    huber: float = 0.01  # point-to-plane residual beyond which a pair is down-weighted (IRLS)
    tau: float = 0.02  # truncation of the surface distance in the selection / assignment cost
    alpha: float = 0.1  # weight of the squared point-to-point distance inside the cost
    smooth_k: int = 8  # kNN graph of pc1 over which costs are averaged
    penalty: float = 40.0  # a new motion must explain this many points' worth of truncated cost
    max_motions: int = 8  # at most this many rigid motions per pair
    n_em: int = 1  # assign / re-fit rounds
    symmetric: bool = True  # EM re-fits also pull frame 2 onto frame 1 (cancels edge bias)
    beta: float = 2.0  # mean-field Potts weight of the assignment (0: independent argmin)
    mf_iters: int = 10  # mean-field iterations
    margin: float = 0.3  # extra cost (in tau^2) of every motion but the first in the assignment
    point_to_plane: bool = True  # False: point-to-point residuals everywhere (ablation)
    trim: float = 0.5  # trimmed ICP: fraction of each hypothesis' best matches that is used
    mode: str = "regions"  # "regions": hypotheses from seed regions; "sequential": see below
    explained: float = 0.04  # a point is explained when its kNN-averaged distance is below this
    min_points: int = 12  # stop adding motions when fewer unexplained points remain (either frame)
    search_degrees: float = 40.0  # exhaustive rotation search about x, y, z up to +-this angle
    search_deg_step: float = 5.0  # ... in steps of this many degrees
    search_radius: float = 0.2  # translation grid half-width (centred on the centroid offset)
    search_step: float = 0.04  # translation grid step
    df_step: float = 0.02  # voxel size of the distance field of frame 2
    search_keep: int = 6  # best grid poses refined by ICP
    chamfer_cap: float = 0.1  # truncation of the distances of the search / two-sided Chamfer
    search_two_sided: bool = True  # rank searched poses by the two-sided (else one-sided) Chamfer
    search_regions: int = 0  # regions mode: searched hypotheses from unexplained seed regions
    seq_search: bool = False  # regions mode: one more searched hypothesis, all unexplained points
    sym_select: bool = False  # selection also counts frame-2 points (pulled back by T^-1)
    cosegment: int = 0  # rounds of two-frame co-segmentation (label-restricted costs) after EM
    start_degrees: tuple = ()  # extra hypotheses: each seed region also starts rotated by +-these
    start_dmax: tuple = (0.08, 0.03)  # ... about x, y, z through its centroid (ICP cut-offs)
    both_ways: bool = False  # solve pc1->pc2 and pc2->pc1, keep the lower two-frame energy
    untrimmed: bool = False  # each seed region also aligned by untrimmed ICP (trimming keeps the
    # faces that slide along a part's motion, so a trimmed hypothesis can stop short of it)
    joint_rows: bool = True  # estimate_dataset: both rows of a view pair from one solution (else
    # each direction is solved on its own, from its own first frame; OGC trains better on that)
    base_huber: float = 0.0  # > 0: the base motion is re-fitted last, on the base-labelled points
    # of both frames, with this Huber scale (small: opposite faces of thin plates stop pulling)
    multiview: bool = False  # estimate_views / estimate_dataset: the base motions of an item's
    # view pairs are averaged over all its views (pose graph; needs joint_rows and > 2 views)
    multiview_gate: float = 0.01  # an averaged base motion that moves a pair's base points by
    # more than this (mean) is not taken: that pair's label 0 is probably another part


PRESETS = {
    # the measured best on sapien_tiny (docs/flow.md): "regions" + three rounds of two-frame
    # co-segmentation, a smaller margin for the moving motions, solved from both frames (the lower
    # two-frame energy kept), a small Huber scale (thin plates), the base re-fitted with a smaller
    # one, and the base motions averaged over the 4 views of an object
    "default": FlowConfig(
        cosegment=3, margin=0.15, both_ways=True, huber=0.003, base_huber=0.001, multiview=True
    ),
    # the session-3 default: two co-segmentation rounds, Huber 0.01, no base re-fit, pair by pair
    "both_ways": FlowConfig(cosegment=2, margin=0.15, both_ways=True),
    # the previous default: the same solved from frame 1 only
    "cosegment_fast": FlowConfig(cosegment=2, margin=0.15),
    # + rotated starts of every seed region (stricter selection): better on val, worse on test,
    # 2-3x slower (docs/flow.md)
    "starts": FlowConfig(cosegment=2, margin=0.15, start_degrees=(15.0, 30.0), penalty=80.0),
    # the previous default: multi-motion from seed regions, strict model selection, trimmed
    # one-sided ICP, larger normal neighbourhoods (thin plates)
    "regions": FlowConfig(),
    # fewer hypotheses, one-sided re-fits, no co-segmentation, each direction on its own (the
    # demo's: OGC trained on it beats OGC trained on the both-ways flows; docs/flow.md)
    "fast": FlowConfig(n_seeds=4, symmetric=False, joint_rows=False),
    # one rigid motion for the whole object (trimmed ICP): nearly as good on sapien_tiny, 3x faster
    "rigid": FlowConfig(n_seeds=0, max_motions=1, beta=0.0, n_em=3),
    # motions one at a time, each by exhaustive pose search between the unexplained points
    "sequential": FlowConfig(mode="sequential", trim=0.6, normal_k=6, n_em=0, margin=0.6),
    # the first version, tuned on box-only scratch pairs (see the table)
    "boxes": FlowConfig(normal_k=6, n_seeds=24, n_em=3, penalty=10.0, trim=1.0, margin=0.0),
    # ablations
    "pca_one_sided": FlowConfig(
        robust_normals=False, normal_k=10, beta=0.0, penalty=10.0, trim=1.0, symmetric=False, margin=0.0
    ),
    "point_to_point": FlowConfig(point_to_plane=False),
    # "regions" + two rounds of co-segmenting both frames (a point labelled k must land on frame-2
    # points labelled k, and back), each after re-searching every moving part's motion
    "cosegment": FlowConfig(cosegment=2),
    # the same + searched hypotheses and a selection that also counts frame 2 (slower)
    "cosegment_search": FlowConfig(cosegment=2, search_regions=4, seq_search=True, sym_select=True),
}


def _config(cfg) -> FlowConfig:
    preset = cfg.pop("preset", "default")
    if preset not in PRESETS:
        raise ValueError(f"preset must be one of {sorted(PRESETS)}, got {preset!r}")
    base = PRESETS[preset]
    unknown = set(cfg) - set(asdict(base))
    if unknown:
        raise ValueError(f"unknown flow config fields {sorted(unknown)}; known: {sorted(asdict(base))}")
    return replace(base, **cfg)


# -- geometry helpers (plain float64 NumPy; nothing here is differentiated) ----------------------


def _nn(query, ref):
    """Nearest point of ref (M, 3) for each row of query (..., 3) -> (dist (...), idx (...))."""
    q = query.reshape(1, -1, 3)
    d, i = knn(1, q, ref[None], method="tree")
    return d[0, :, 0].reshape(query.shape[:-1]), i[0, :, 0].reshape(query.shape[:-1])


def _knn_self(pc, k):
    return knn(k, pc[None], pc[None], method="tree")[1][0]


def _rotvec_to_matrix(w):
    """Rodrigues: (H, 3) rotation vectors -> (H, 3, 3)."""
    th = np.linalg.norm(w, axis=-1)[:, None, None]
    k = w / np.maximum(th[:, :, 0], 1e-12)
    K = np.zeros(w.shape[:-1] + (3, 3))
    K[:, 0, 1], K[:, 0, 2], K[:, 1, 2] = -k[:, 2], k[:, 1], -k[:, 0]
    K = K - np.swapaxes(K, -1, -2)
    return np.eye(3) + np.sin(th) * K + (1 - np.cos(th)) * (K @ K)


def surface_normals(pc, k=6, robust=True):
    """Unit normals (N, 3) from kNN covariances of pc (N, 3) float.

    robust: a point near an edge has a neighbourhood spanning two faces and a tilted normal; it
    takes instead the normal of the most planar neighbourhood among its k neighbours' whose plane
    passes within 0.002 of it (falls back to its own).
    """
    pc = np.asarray(pc, np.float64)
    idx = _knn_self(pc, min(k, len(pc)))
    c = pc[idx].mean(1)
    nb = pc[idx] - c[:, None]
    lam, vec = np.linalg.eigh(np.einsum("nki,nkj->nij", nb, nb))
    n = vec[..., 0]
    if not robust:
        return n
    flat = lam[:, 0] / np.maximum(lam.sum(1), 1e-30)
    off = np.abs(np.einsum("nki,nki->nk", n[idx], pc[:, None] - c[idx]))
    score = flat[idx] + 1e3 * (off > 0.002)
    return n[idx[np.arange(len(pc)), np.argmin(score, 1)]]


def _transform(R, t, pc):
    return np.einsum("hij,nj->hni", R, pc) + t[:, None]


def _icp(pc1, pc2, n1, n2, W, R, t, n_iter, dmax, cfg, symmetric=False):
    """Weighted point-to-plane ICP (Gauss-Newton, small-angle step) for H hypotheses at once.

    pc1 (N,3) shared or (H,n,3) one set per hypothesis; pc2 (M,3); n1/n2 normals; W (H,n) point
    weights; R (H,3,3), t (H,3) start.
    symmetric: add the pc2 -> transformed-pc1 terms (normals of pc1), weighted by W of the match.
    """
    H = W.shape[0]
    eye6 = np.eye(6)
    shared = pc1.ndim == 2
    for it in range(n_iter):
        dm = dmax[0] * (dmax[1] / dmax[0]) ** (it / max(n_iter - 1, 1))
        q = _transform(R, t, pc1) if shared else np.einsum("hij,hnj->hni", R, pc1) + t[:, None]
        d, j = _nn(q, pc2)
        y = pc2[j]
        w = W * (d < dm)
        if cfg.trim < 1.0:
            # trimmed ICP: only the best-matching fraction of each hypothesis' points pulls
            dd = np.where(W > 0, d, np.inf)
            keep = np.maximum(1, (cfg.trim * (W > 0).sum(1)).astype(int))
            cut = np.take_along_axis(np.sort(dd, 1), (keep - 1)[:, None], 1)
            w = w * (d <= cut)
        if cfg.point_to_plane:
            nn = n2[j]
            r = np.einsum("hni,hni->hn", q - y, nn)
            a = np.concatenate([np.cross(q, nn), nn], -1)  # d r / d (omega, delta)
            w = w * np.minimum(1.0, cfg.huber / np.maximum(np.abs(r), 1e-12))
            A = np.einsum("hn,hni,hnj->hij", w, a, a)
            b = np.einsum("hn,hni,hn->hi", w, a, r)
        else:
            # point-to-point: three residuals per pair, d(q)/d(omega) = -[q]x
            e = q - y
            w = w * np.minimum(1.0, cfg.huber / np.maximum(np.linalg.norm(e, axis=-1), 1e-12))
            A = np.zeros((H, 6, 6))
            b = np.zeros((H, 6))
            for ax in range(3):
                u = np.zeros(3)
                u[ax] = 1.0
                a = np.concatenate([np.cross(q, u), np.broadcast_to(u, q.shape)], -1)
                A += np.einsum("hn,hni,hnj->hij", w, a, a)
                b += np.einsum("hn,hni,hn->hi", w, a, e[..., ax])
        if symmetric and cfg.point_to_plane and shared:
            m1 = np.einsum("hij,nj->hni", R, n1)
            for h in range(H):
                d2, j2 = _nn(pc2, q[h])
                m = m1[h, j2]
                r2 = np.einsum("mi,mi->m", q[h, j2] - pc2, m)
                # moving q and its normal together: d r2 / d(omega, delta) = (y x m, m)
                a2 = np.concatenate([np.cross(pc2, m), m], -1)
                w2 = W[h, j2] * (d2 < dm) * np.minimum(1.0, cfg.huber / np.maximum(np.abs(r2), 1e-12))
                A[h] += np.einsum("m,mi,mj->ij", w2, a2, a2)
                b[h] += np.einsum("m,mi,m->i", w2, a2, r2)
        # damping keeps flat (under-constrained) regions and empty hypotheses finite
        A = A + (1e-4 * W.sum(1) + 1e-9)[:, None, None] * eye6
        x = -np.linalg.solve(A, b[..., None])[..., 0]
        dR = _rotvec_to_matrix(x[:, :3])
        R = dR @ R
        t = np.einsum("hij,hj->hi", dR, t) + x[:, 3:]
    return R, t


def _rotation_starts(degrees):
    """Identity plus rotations by +-each angle about x, y and z: (1 + 6 len(degrees), 3, 3)."""
    w = [np.zeros(3)]
    for ax in range(3):
        for a in degrees:
            for sgn in (-1.0, 1.0):
                v = np.zeros(3)
                v[ax] = sgn * np.deg2rad(a)
                w.append(v)
    return _rotvec_to_matrix(np.stack(w))


def _unexplained(p1, p2, R, t, c):
    """Boolean masks of the points of pc1 / pc2 that no motion (R, t) explains: the distance to the
    nearest point of the other (warped) frame, averaged over each point's kNN neighbourhood (single
    distances are ~ the sampling spacing everywhere), exceeds c.explained."""
    q = _transform(R, t, p1)  # (K, N, 3)
    e1 = _nn(q, p2)[0].min(0)
    e2 = np.stack([_nn(p2, q[k])[0] for k in range(len(q))]).min(0)
    k = c.smooth_k
    e1 = e1[_knn_self(p1, min(k, len(p1)))].mean(1)
    e2 = e2[_knn_self(p2, min(k, len(p2)))].mean(1)
    return e1 > c.explained, e2 > c.explained


def _distance_field(pc, step, margin):
    """Euclidean distance transform of the voxels of pc (M, 3): (field, origin, step)."""
    from scipy import ndimage

    lo = pc.min(0) - margin
    shape = np.ceil((pc.max(0) + margin - lo) / step).astype(int) + 1
    free = np.ones(shape, bool)
    free[tuple(np.round((pc - lo) / step).astype(int).T)] = False
    return ndimage.distance_transform_edt(free) * step, lo, step


def _field_at(df, q):
    field, lo, step = df
    ijk = np.clip(np.round((q - lo) / step).astype(int), 0, np.array(field.shape) - 1)
    return field[ijk[..., 0], ijk[..., 1], ijk[..., 2]]


def _search_motion(x, y, ny, c):
    """Best rigid motion taking points x (n, 3) onto points y (m, 3), by exhaustive search.

    Rotations about the centroid of x (identity, and every axis x/y/z with angles up to
    c.search_degrees), each with the best translation on a grid against the distance field of y;
    the `c.search_keep` best poses are refined by trimmed point-to-plane ICP and the one with the
    smallest two-sided truncated distance between the moved x and y wins.
    """
    cx = x.mean(0)
    angles = np.arange(c.search_deg_step, c.search_degrees + 1e-9, c.search_deg_step)
    starts = _rotation_starts(tuple(angles))
    df = _distance_field(y, c.df_step, c.search_radius + 0.05)
    g = np.arange(-c.search_radius, c.search_radius + 1e-9, c.search_step)
    T = np.stack(np.meshgrid(g, g, g, indexing="ij"), -1).reshape(-1, 3) + (y.mean(0) - cx)
    sub = x[:: max(1, len(x) // 48)]
    q = np.einsum("hij,nj->hni", starts, sub - cx) + cx  # (A, n, 3)
    cost = np.empty((len(starts), len(T)))
    for k in range(0, len(T), 128):
        d = _field_at(df, q[:, None] + T[None, k : k + 128, None])
        cost[:, k : k + 128] = (np.minimum(d, c.chamfer_cap) ** 2).mean(-1)
    best_t = np.argmin(cost, 1)
    order = np.argsort(cost[np.arange(len(starts)), best_t])[: c.search_keep]
    R0 = starts[order]
    t0 = cx - np.einsum("hij,j->hi", R0, cx) + T[best_t[order]]
    K = len(R0)
    cfg = replace(c, trim=min(c.trim, 0.8))
    Rk, tk = _icp(np.broadcast_to(x, (K,) + x.shape), y, None, ny, np.ones((K, len(x))), R0, t0,
                  c.refit_iters, c.dmax_refit, cfg)
    # choose among grid poses and refined poses by the two-sided squared Chamfer distance: unlike
    # a tightly truncated or point-to-plane cost it sees a part's extent (plates slide in-plane)
    Rk, tk = np.concatenate([R0, Rk]), np.concatenate([t0, tk])
    moved = np.einsum("hij,nj->hni", Rk, x) + tk[:, None]
    cap2 = c.chamfer_cap**2
    fwd = np.minimum(_nn(moved, y)[0] ** 2, cap2).mean(1)
    bwd = np.array([np.minimum(_nn(y, moved[k])[0] ** 2, cap2).mean() for k in range(len(Rk))])
    if not c.search_two_sided:
        bwd = 0.0 * bwd
    b = int(np.argmin(fwd + bwd))
    return Rk[b : b + 1], tk[b : b + 1]


def _sequential_motions(p1, p2, n2, c):
    """Rigid motions one at a time (sequential RANSAC-like): the global motion first (trimmed ICP),
    then each new motion found by `_search_motion` from the frame-1 points that no motion explains
    yet to the frame-2 points that no motion explains yet."""
    N = len(p1)
    R, t = _icp(p1, p2, None, n2, np.ones((1, N)), np.eye(3)[None], np.zeros((1, 3)), c.hyp_iters, c.dmax, c)
    while len(R) < c.max_motions:
        u1, u2 = _unexplained(p1, p2, R, t, c)
        if u1.sum() < c.min_points or u2.sum() < c.min_points:
            break
        # start from the motion of the base: parts move relative to it
        x = p1[u1] @ R[0].T + t[0]
        Rk, tk = _search_motion(x, p2[u2], n2[u2], c)
        Rk, tk = Rk @ R[0], np.einsum("hij,j->hi", Rk, t[0]) + tk
        R, t = np.concatenate([R, Rk]), np.concatenate([t, tk])
    return R, t


def _surface_distance(pc1, pc2, n2, R, t, cfg):
    """(H, N): sqrt(plane^2 + alpha point^2) of each transformed pc1 point to frame 2."""
    q = _transform(R, t, pc1)
    d, j = _nn(q, pc2)
    if not cfg.point_to_plane:
        return d
    r = np.einsum("hni,hni->hn", q - pc2[j], n2[j])
    return np.sqrt(r**2 + cfg.alpha * d**2)


def _region_hypotheses(p1, p2, n1, n2, c):
    """Seed regions + the whole cloud, ICP from the identity, then re-fitted on their inliers."""
    N = len(p1)
    S = min(c.n_seeds, N)
    W = np.ones((1, N))
    if S > 0:
        seeds = furthest_point_sample(p1[None], S)[0]
        region = knn(min(c.region_k, N), p1[seeds][None], p1[None], method="tree")[1][0]
        Wr = np.zeros((S, N))
        Wr[np.arange(S)[:, None], region] = 1.0
        W = np.concatenate([Wr, W])
    H = len(W)
    R, t = _icp(p1, p2, n1, n2, W, np.tile(np.eye(3), (H, 1, 1)), np.zeros((H, 3)), c.hyp_iters, c.dmax, c)
    if S > 0 and c.untrimmed:
        Ru, tu = _icp(p1, p2, n1, n2, Wr, np.tile(np.eye(3), (S, 1, 1)), np.zeros((S, 3)), c.hyp_iters,
                      c.dmax, replace(c, trim=1.0))
        R, t, W = np.concatenate([Ru, R]), np.concatenate([tu, t]), np.concatenate([Wr, W])
    if S > 0 and c.start_degrees:
        # parts rotate 10-40 deg per step, outside the basin of ICP from the identity: start each
        # region also rotated about its centroid (hinges are near the camera axes)
        rot = _rotation_starts(tuple(c.start_degrees))[1:]
        cen = p1[region].mean(1)  # (S, 3)
        R0 = np.tile(rot, (S, 1, 1))
        cs = np.repeat(cen, len(rot), 0)
        t0 = cs - np.einsum("hij,hj->hi", R0, cs)
        Ws = np.repeat(Wr, len(rot), 0)
        Rs, ts = _icp(p1, p2, n1, n2, Ws, R0, t0, c.hyp_iters, c.start_dmax, c)
        R, t, W = np.concatenate([Rs, R]), np.concatenate([ts, t]), np.concatenate([Ws, W])
    inl = (_surface_distance(p1, p2, n2, R, t, c) < c.tau).astype(np.float64)
    return _icp(p1, p2, n1, n2, inl, R, t, c.refit_iters, c.dmax_refit, c)


def _searched_hypotheses(p1, p2, n2, Rg, tg, c):
    """Extra hypotheses for parts that moved far: seed regions among the frame-1 points that the
    global motion (Rg, tg) leaves unexplained, each searched (`_search_motion`) against the
    unexplained points of frame 2."""
    u1, u2 = _unexplained(p1, p2, Rg, tg, c)
    if u1.sum() < c.min_points or u2.sum() < c.min_points:
        return np.zeros((0, 3, 3)), np.zeros((0, 3))
    x_all = p1[u1]
    S = min(c.search_regions, len(x_all))
    seeds = furthest_point_sample(x_all[None], S)[0]
    region = knn(min(c.region_k, len(x_all)), x_all[seeds][None], x_all[None], method="tree")[1][0]
    out_R, out_t = [], []
    for s in range(S):
        x = x_all[region[s]] @ Rg[0].T + tg[0]
        Rk, tk = _search_motion(x, p2[u2], n2[u2], replace(c, search_two_sided=False))
        out_R.append(Rk @ Rg[0])
        out_t.append(np.einsum("hij,j->hi", Rk, tg[0]) + tk)
    return np.concatenate(out_R), np.concatenate(out_t)


def _inverse(R, t):
    Ri = np.swapaxes(R, -1, -2)
    return Ri, -np.einsum("hij,hj->hi", Ri, t)


def _restricted_costs(pa, pb, nb, lab_b, R, t, c):
    """(K, N): truncated squared surface distance of T_k pa_i to the points of pb labelled k only
    (tau^2 where fewer than 3 points carry label k). Restricting the target set is what separates
    a moving part from the base where the part overlaps its old position: a door point near the
    hinge lands on *some* surface under the base motion, but not on a base-labelled one."""
    q = _transform(R, t, pa)
    out = np.full((len(R), len(pa)), c.tau**2)
    for k in range(len(R)):
        sel = np.flatnonzero(lab_b == k)
        if len(sel) < 3:
            continue
        d, j = _nn(q[k], pb[sel])
        j = sel[j]
        if c.point_to_plane:
            d = np.sqrt(np.einsum("ni,ni->n", q[k] - pb[j], nb[j]) ** 2 + c.alpha * d**2)
        out[k] = np.minimum(d, c.tau) ** 2
    return out


def _two_sided(x, y, cap):
    """Mean capped squared Chamfer distance between point sets x and y, both ways."""
    if len(x) < 3 or len(y) < 3:
        return np.inf
    return (np.minimum(_nn(x, y)[0], cap) ** 2).mean() + (np.minimum(_nn(y, x)[0], cap) ** 2).mean()


def _prior(K, c):
    """(K, 1) extra assignment cost: motions after the first (the base) pay `margin` tau^2."""
    return np.r_[0.0, np.full(K - 1, c.margin * c.tau**2)][:, None]


def _two_frame_costs(p1, p2, n1, n2, nb1, nb2, R, t, l1, l2, c):
    """Label-restricted costs of both frames under motions (R, t): C1 (K, N) for frame 1 moved by
    T_k onto frame 2's points labelled k, C2 (K, M) for frame 2 pulled back by T_k^-1 onto frame
    1's points labelled k; each averaged over its frame's kNN graph (nb1, nb2)."""
    C1 = _restricted_costs(p1, p2, n2, l2, R, t, c)[:, nb1].mean(-1)
    Ri, ti = _inverse(R, t)
    C2 = _restricted_costs(p2, p1, n1, l1, Ri, ti, c)[:, nb2].mean(-1)
    return C1, C2


def _cosegment(p1, p2, n1, n2, nb1, nb2, R, t, prior, l1, l2, c, min_points=10):
    """Two-frame co-segmentation: labels l1 (N,) of frame 1 and l2 (M,) of frame 2 that share the
    motions (R, t) (K of them, motion 0 = the base). Each round: (a) every moving label's motion is
    re-searched (`_search_motion`, relative to the base) between its points of frame 1 and of
    frame 2, kept if it lowers their two-sided Chamfer; (b) both frames are re-assigned (mean-field
    Potts) with costs restricted to the other frame's points of the same label."""
    R, t = R.copy(), t.copy()
    K = len(R)
    for _ in range(c.cosegment):
        for k in range(1, K):
            s1, s2 = l1 == k, l2 == k
            if s1.sum() < min_points or s2.sum() < min_points:
                continue
            Rk, tk = _search_motion(p1[s1] @ R[0].T + t[0], p2[s2], n2[s2], c)
            Rn, tn = Rk[0] @ R[0], Rk[0] @ t[0] + tk[0]
            x, y, cap = p1[s1], p2[s2], c.chamfer_cap
            if _two_sided(x @ Rn.T + tn, y, cap) < _two_sided(x @ R[k].T + t[k], y, cap):
                R[k], t[k] = Rn, tn
        C1, C2 = _two_frame_costs(p1, p2, n1, n2, nb1, nb2, R, t, l1, l2, c)
        l1 = _assign(C1 + prior, nb1, c.beta, c.mf_iters, c.tau**2)
        l2 = _assign(C2 + prior, nb2, c.beta, c.mf_iters, c.tau**2)
    return R, t, l1, l2


def _energy(p1, p2, n1, n2, nb1, nb2, R, t, l1, l2, c):
    """Two-frame energy of a solution (motions R, t (K, ...), labels l1 (N,), l2 (M,)): the
    label-restricted costs of both frames (as in the co-segmentation), the margin of the moving
    motions, and `penalty` per label in use. Lower is better; it is what `both_ways` compares."""
    prior = _prior(len(R), c)[:, 0]
    C1, C2 = _two_frame_costs(p1, p2, n1, n2, nb1, nb2, R, t, l1, l2, c)
    data = (C1[l1, np.arange(len(l1))] + prior[l1]).sum() + (C2[l2, np.arange(len(l2))] + prior[l2]).sum()
    return float(data + c.penalty * c.tau**2 * len(np.unique(l1)))


def _select(C, penalty, max_motions):
    """Greedy facility location over hypotheses: C (H, N) costs -> list of kept rows."""
    sel = [int(np.argmin(C.sum(1)))]
    best = C[sel[0]].copy()
    while len(sel) < max_motions:
        gain = (best[None] - np.minimum(best[None], C)).sum(1)
        h = int(np.argmax(gain))
        if gain[h] < penalty:
            break
        sel.append(h)
        best = np.minimum(best, C[h])
    return sel


def _assign(C, nbr, beta, n_iter, scale):
    """Labels (N,) from costs C (K, N): argmin, or mean-field Potts over the kNN graph nbr (N, k)."""
    if beta <= 0 or C.shape[0] == 1:
        return np.argmin(C, 0)
    U = -C / scale
    L = U
    for _ in range(n_iter):
        Q = np.exp(L - L.max(0))
        Q /= Q.sum(0)
        L = U + beta * Q[:, nbr].mean(-1)
    return np.argmax(L, 0)


def _check_pair(pc1, pc2, cfg):
    dims: dict = {}
    check_array("pc1", pc1, ("N", 3), dims)
    check_array("pc2", pc2, ("M", 3), dims)
    c = _config(dict(cfg))
    check_positive("region_k", c.region_k, integer=True)
    check_positive("max_motions", c.max_motions, integer=True)
    if dims["N"] < 4 or dims["M"] < 4:
        raise ValueError(f"pc1 and pc2 need at least 4 points, got N={dims['N']}, M={dims['M']}")
    dt = np.asarray(pc1).dtype
    out_dtype = dt if dt in (np.float32, np.float64) else np.float32
    return np.asarray(pc1, np.float64), np.asarray(pc2, np.float64), c, out_dtype


def _frame(p, c):
    """What every solve needs of one frame: robust normals (N, 3) and its kNN graph (N, k)."""
    return surface_normals(p, c.normal_k, c.robust_normals), _knn_self(p, min(c.smooth_k, len(p)))


def _solve(p1, p2, f1, f2, c):
    """One solve from the side of frame 1 (steps 2-5 of the module docstring).

    p1 (N, 3), p2 (M, 3) float64; f1, f2 = `_frame` of each. Returns motions R (K, 3, 3), t (K, 3)
    taking frame 1 to frame 2 (motion 0 = the base) and labels l1 (N,), l2 (M,) of both frames.
    """
    (n1, nbr), (n2, nbr2) = f1, f2

    def costs(R, t):
        e = np.minimum(_surface_distance(p1, p2, n2, R, t, c), c.tau) ** 2
        return e[:, nbr].mean(-1)

    def back_costs(R, t):
        # frame 2 pulled back onto frame 1 by each T^-1 (the symmetric half)
        Ri, ti = _inverse(R, t)
        e = np.minimum(_surface_distance(p2, p1, n1, Ri, ti, c), c.tau) ** 2
        return e[:, nbr2].mean(-1)

    if c.mode == "sequential":
        # 2-3. motions fitted one at a time to what is still unexplained
        R, t = _sequential_motions(p1, p2, n2, c)
    elif c.mode == "regions":
        R, t = _region_hypotheses(p1, p2, n1, n2, c)
        Rg, tg = R[-1:], t[-1:]
        if c.search_regions > 0:
            Rs, ts = _searched_hypotheses(p1, p2, n2, Rg, tg, c)
            R, t = np.concatenate([R, Rs]), np.concatenate([t, ts])
        if c.seq_search:
            u1, u2 = _unexplained(p1, p2, Rg, tg, c)
            if u1.sum() >= c.min_points and u2.sum() >= c.min_points:
                Rk, tk = _search_motion(p1[u1] @ Rg[0].T + tg[0], p2[u2], n2[u2], c)
                R = np.concatenate([R, Rk @ Rg[0]])
                t = np.concatenate([t, np.einsum("hij,j->hi", Rk, tg[0]) + tk])
        # 3. selection on kNN-averaged truncated costs (of frame 2 too, if sym_select)
        C = costs(R, t)
        if c.sym_select:
            C = np.concatenate([C, back_costs(R, t)], 1)
        sel = _select(C, c.penalty * c.tau**2, c.max_motions)
        R, t = R[sel], t[sel]
    else:
        raise ValueError(f"mode must be 'sequential' or 'regions', got {c.mode!r}")

    # 4. EM: assignment <-> per-motion re-fit
    K = len(R)
    # motions after the first (the global / dominant one) must beat it by a margin to take a point
    prior = _prior(K, c)
    for _ in range(c.n_em):
        lab = _assign(costs(R, t) + prior, nbr, c.beta, c.mf_iters, c.tau**2)
        Wk = (lab[None] == np.arange(K)[:, None]).astype(np.float64)
        R, t = _icp(p1, p2, n1, n2, Wk, R, t, c.refit_iters, c.dmax_refit, c, symmetric=c.symmetric)
    lab = _assign(costs(R, t) + prior, nbr, c.beta, c.mf_iters, c.tau**2)
    lab2 = _assign(back_costs(R, t) + prior, nbr2, c.beta, c.mf_iters, c.tau**2)
    if c.cosegment > 0 and K > 1:
        R, t, lab, lab2 = _cosegment(p1, p2, n1, n2, nbr, nbr2, R, t, prior, lab, lab2, c)
    return R, t, lab, lab2


def _solve_pair(p1, p2, c, f1=None, f2=None):
    """The solution of a pair (R, t, l1, l2) in the frame-1 -> frame-2 direction: the solve from
    frame 1, or with `both_ways` also the solve from frame 2 (inverted), whichever has the lower
    two-frame energy. The two solves start from different seed regions, so they fail on different
    pairs (docs/flow.md). With `base_huber`, the base motion of the kept solution is re-fitted
    last (`_refit_base`). f1, f2: `_frame` of each frame when the caller has them."""
    f1 = _frame(p1, c) if f1 is None else f1
    f2 = _frame(p2, c) if f2 is None else f2
    sol = _solve(p1, p2, f1, f2, c)
    if c.both_ways:
        Rb, tb, lb2, lb1 = _solve(p2, p1, f2, f1, c)
        back = (*_inverse(Rb, tb), lb1, lb2)
        e = [_energy(p1, p2, f1[0], f2[0], f1[1], f2[1], *s, c) for s in (sol, back)]
        sol = sol if e[0] <= e[1] else back
    if c.base_huber > 0:
        R, t, l1, l2 = sol
        Rb, tb = _refit_base(p1, p2, f1[0], f2[0], l1 == 0, l2 == 0, R[0], t[0], c)
        sol = (*_with_base(R, t, Rb, tb), l1, l2)
    return sol


def _with_base(R, t, Rb, tb):
    """Copies of the motions R (K, 3, 3), t (K, 3) with motion 0 (the base) replaced by (Rb, tb)."""
    R, t = R.copy(), t.copy()
    R[0], t[0] = Rb, tb
    return R, t


def _refit_base(x, y, nx, ny, mx, my, R, t, c, n_iter=15):
    """Symmetric point-to-plane ICP of the points mx (N,) bool of x (N, 3) onto the points my of
    y (M, 3), from (R (3, 3), t (3,)), with Huber scale `base_huber` (if 0, the solver's `huber`).
    Returns (R, t); unchanged when either side has fewer than 10 points.

    Why small: independently sampled thin plates (thickness ~ one point spacing) give every point
    matches on both faces; with a Huber scale of 0.01 the opposite-face matches pull the optimum
    ~0.009 off the truth, with 0.001 ~0.0045 (docs/flow.md, "Tried in the fourth session")."""
    if mx.sum() < 10 or my.sum() < 10:
        return R, t
    sel = np.flatnonzero(my)
    huber = c.base_huber if c.base_huber > 0 else c.huber
    Rb, tb = _icp(x, y[sel], nx, ny[sel], mx[None].astype(np.float64), R[None], t[None], n_iter,
                  (0.05, 0.02), replace(c, trim=1.0, huber=huber), symmetric=True)
    return Rb[0], tb[0]


def _apply(R, t, lab, p):
    return np.einsum("nij,nj->ni", R[lab], p) + t[lab] - p


def _both_flows(R, t, l1, l2, p1, p2, dtype):
    """Flows of a solution: frame 1's points by their motion, frame 2's by its inverse."""
    Ri, ti = _inverse(R, t)
    return _apply(R, t, l1, p1).astype(dtype), _apply(Ri, ti, l2, p2).astype(dtype)


def estimate(pc1, pc2, *, seed=0, **cfg):
    """Scene flow of one pair by piecewise-rigid multi-motion ICP (see the module docstring).

    pc1: (N, 3) float32/float64 frame 1.  pc2: (M, 3) frame 2 (sampled independently, M may differ).
    seed: kept for the interface; the method is deterministic (FPS seeds start at point 0).
    cfg: `preset=` one of PRESETS and/or any FlowConfig field.
    Returns flow (N, 3) in the dtype of pc1 (float32 by default) so that pc1 + flow lies on frame 2.
    For both directions of a pair use `estimate_pair` (one solution, half the work).
    """
    return estimate_segments(pc1, pc2, seed=seed, **cfg)[0]


def estimate_segments(pc1, pc2, *, seed=0, **cfg):
    """The flow of frame 1 and the rigid segments it comes from (the estimator's own labels).

    pc1: (N, 3), pc2: (M, 3) float32/float64; cfg as for `estimate`.
    Returns (flow (N, 3) in the dtype of pc1, labels (N,) int64): point i moves by motion
    labels[i], 0 being the base (the first motion kept). flow equals `estimate(pc1, pc2, **cfg)`.
    What it is for: scoring how many parts the estimator separates (benchmarks/bench_flow.py).
    """
    p1, p2, c, out_dtype = _check_pair(pc1, pc2, cfg)
    del seed  # deterministic
    R, t, l1, _ = _solve_pair(p1, p2, c)
    return _apply(R, t, l1, p1).astype(out_dtype), np.asarray(l1, np.int64)


def estimate_pair(pc1, pc2, *, seed=0, **cfg):
    """Both flows of a pair from one piecewise-rigid solution: frame 1's points follow their
    motion, frame 2's points the inverse of theirs (co-segmentation labels both frames).

    pc1: (N, 3), pc2: (M, 3) float32/float64; cfg as for `estimate`.
    Returns (flow12 (N, 3), flow21 (M, 3)) in the dtype of pc1: pc1 + flow12 lies on frame 2 and
    pc2 + flow21 on frame 1. flow12 equals `estimate(pc1, pc2, **cfg)`.
    """
    p1, p2, c, out_dtype = _check_pair(pc1, pc2, cfg)
    del seed  # deterministic
    return _both_flows(*_solve_pair(p1, p2, c), p1, p2, out_dtype)


def estimate_views(pcs, view_pairs, *, seed=0, **cfg):
    """Flows of several view pairs of one object, both directions of each from one solution; with
    `multiview` the base motions are averaged over all the views (multi-view registration).

    pcs: sequence of V point clouds, pcs[v] (N_v, 3) float32/float64, each view in its own frame.
    view_pairs: [(i, j), ...] distinct views of 0..V-1, each pair once (either direction).
    cfg: as for `estimate`.
    Returns {(i, j): flow (N_i, 3), (j, i): flow (N_j, 3)} for every given pair, in the dtype of
    pcs[0]. Without `multiview` each pair's flows equal `estimate_pair(pcs[i], pcs[j])`.

    Multi-view (`multiview`; it changes something only with more than 2 views): every view pair
    that was not solved gets its base motion by `_refit_base` (base points of both views, from the
    motion chained through the solved pairs), then `posegraph.average_poses` finds one base pose
    per view that agrees best with all pairs, and each solved pair takes the averaged base motion
    unless it moves the pair's base points by more than `multiview_gate`. The base points of a
    view are those labelled 0 by every solved pair it belongs to.
    """
    del seed  # deterministic
    if len(pcs) < 2:
        raise ValueError(f"pcs must hold at least 2 views, got {len(pcs)}")
    for v, pc in enumerate(pcs):
        check_array(f"pcs[{v}]", pc, ("N", 3), {})
        if len(pc) < 4:
            raise ValueError(f"pcs[{v}] needs at least 4 points, got {len(pc)}")
    _, _, c, out_dtype = _check_pair(pcs[0], pcs[1], cfg)
    pts = [np.asarray(pc, np.float64) for pc in pcs]
    V = len(pts)
    pairs = [tuple(int(a) for a in ij) for ij in view_pairs]
    seen = set()
    for i, j in pairs:
        if not (0 <= i < V and 0 <= j < V) or i == j or (i, j) in seen or (j, i) in seen:
            raise ValueError(f"view_pairs: {(i, j)} is not a new pair of distinct views of 0..{V - 1}")
        seen.add((i, j))
    frames = [_frame(p, c) for p in pts]
    sols = {(i, j): list(_solve_pair(pts[i], pts[j], c, frames[i], frames[j])) for i, j in pairs}
    if c.multiview and len(pairs) > 0:
        _average_base(pts, frames, sols, c)
    out = {}
    for (i, j), sol in sols.items():
        out[(i, j)], out[(j, i)] = _both_flows(*sol, pts[i], pts[j], out_dtype)
    return out


def _average_base(pts, frames, sols, c):
    """Replace, in place, the base motion (R[0], t[0]) of every solution in sols {(i, j): [R, t,
    l1, l2]} by the pose-graph average over all views (see `estimate_views`)."""
    from ogc_ref import posegraph as pg

    V = len(pts)
    base = [np.ones(len(p), bool) for p in pts]
    for (i, j), (_, _, l1, l2) in sols.items():
        base[i] &= l1 == 0
        base[j] &= l2 == 0
    edges = {ij: pg.make_pose(R[0], t[0]) for ij, (R, t, _, _) in sols.items()}
    B, root = pg.spanning_poses(edges, V)
    for i in range(V):
        for j in range(i + 1, V):
            if (i, j) in edges or (j, i) in edges or root[i] != root[j]:
                continue
            M = pg.invert(B[j]) @ B[i]  # chained through the solved pairs
            R, t = _refit_base(pts[i], pts[j], frames[i][0], frames[j][0], base[i], base[j],
                               M[:3, :3], M[:3, 3], c)
            edges[(i, j)] = pg.make_pose(R, t)
    radius = float(np.sqrt(np.mean([((p - p.mean(0)) ** 2).sum(1).mean() for p in pts])))
    B = pg.average_poses(edges, V, radius=radius)
    for (i, j), sol in sols.items():
        R, t, l1, _ = sol
        M = pg.invert(B[j]) @ B[i]
        x = pts[i][l1 == 0]
        if len(x) == 0:
            continue
        moved = np.linalg.norm(x @ (M[:3, :3] - R[0]).T + M[:3, 3] - t[0], axis=1).mean()
        if moved < c.multiview_gate:
            sol[0], sol[1] = _with_base(R, t, M[:3, :3], M[:3, 3])


# -- flow sources and the dataset driver ---------------------------------------------------------

ESTIMATED = "estimated"  # the flow_preds name that flow_source("estimated") reads


@dataclass(frozen=True)
class FlowSource:
    kind: str  # "gt" | "zero" | "noise" | "preds" | "estimated"
    value: object = None  # noise STD (noise) or the flow_preds name (preds, estimated)

    @property
    def data_spec(self) -> str:
        """The `flow=` string for `Dataset.pairs` (the data layer reads every kind but 'estimated',
        which is the flow_preds set `ESTIMATED` written by `estimate_dataset`)."""
        if self.kind == "noise":
            return f"gt+noise:{self.value}"
        if self.kind in ("preds", "estimated"):
            return str(self.value)
        return self.kind


def flow_source(spec: str) -> FlowSource:
    """Parse a flow source: 'gt' | 'gt+noise:STD' | 'zero' | 'estimated' | <flow_preds name>.

    'gt+noise:STD' is the paper's robustness ablation (Gaussian noise of std STD per coordinate);
    'estimated' is the flow_preds set named "estimated" (write it with `estimate_dataset` or
    `ogc-ref flow --out estimated`). Parsing of the other kinds is the data layer's
    (`ogc_ref.data.parse_flow_spec`); this only adds 'estimated'.
    """
    from ogc_ref.data import parse_flow_spec

    if spec == ESTIMATED:
        return FlowSource("estimated", ESTIMATED)
    kind, val = parse_flow_spec(spec)
    return FlowSource(kind, val)


def _item_flows(task):
    """One object's rows for `estimate_dataset` (module level, so worker processes can run it).

    task: (views, fwd, rows, cfg): views {view: (N, 3) array} of the object, fwd its view pairs,
    rows the (i, j) rows wanted. Returns ({(i, j): flow}, seconds of compute)."""
    import time

    views, fwd, rows, cfg = task
    t0 = time.perf_counter()
    if _config(dict(cfg)).joint_rows:
        # one object's view pairs together (multi-view base averaging needs all of them)
        order = sorted(views)
        at = {v: n for n, v in enumerate(order)}
        sol = estimate_views([views[v] for v in order], [(at[i], at[j]) for i, j in fwd], **cfg)
        est = {(a, b): sol[(at[a], at[b])] for a, b in rows}
    else:
        est = {}
        for i, j in fwd:
            if (i, j) in rows:
                est[(i, j)] = estimate(views[i], views[j], **cfg)
            if (j, i) in rows:
                est[(j, i)] = estimate(views[j], views[i], **cfg)
    return est, time.perf_counter() - t0


def estimate_dataset(dataset, split, name, flow_root=None, progress=True, *, max_objects=None, jobs=1,
                     **cfg):
    """Estimate every view pair of a split and write them as flow_preds/<name> (official layout).

    dataset: an `ogc_ref.data.Dataset`.  split: 'train' | 'val' | 'test'.  name: flow_preds name.
    Rows per item follow `dataset.flow_pred_view_sel` (SAPIEN: the 6 official rows
    [[0,1],[1,0],[1,2],[2,1],[2,3],[3,2]] that training and the iterative optimisation read);
    the view pairs of an item are estimated together by `estimate_views` (both directions of a
    pair from one solution, the base averaged over the views with `multiview`), or with
    `joint_rows=False` each row by its own `estimate` solve, from its own first frame.
    jobs: worker processes (items are independent; the result does not depend on it when this
    process has the workers' BLAS thread limit, `threads.limit_threads`, as every ogc-ref command).
    cfg: FlowConfig fields / `preset=` for `estimate`.
    Returns {"estimated": metrics, "zero": metrics, "seconds_per_pair": float (compute seconds per
    estimated row, summed over workers), "n_pairs": int (estimated rows), "path": str}, metrics
    from `ogc_ref.metrics.eval_flow` (threshold 0.01) pooled over all estimated rows, as fractions.
    """
    from ogc_ref.metrics import eval_flow
    from ogc_ref.progress import Progress

    check_positive("jobs", jobs, integer=True)
    _config(dict(cfg))  # a bad preset or field fails here, before any work
    rows = [tuple(map(int, s)) for s in dataset.flow_pred_view_sel]
    fwd = [s for s in rows if s[0] < s[1] or (s[1], s[0]) not in rows]
    pairs = dataset.pairs(split, view_sel=[list(s) for s in fwd], flow="gt", max_objects=max_objects)
    n_items = len(pairs) // max(len(fwd), 1)

    # read every item here, in this thread (the lazy pair sequence is not thread-safe), and keep
    # what the workers need (points) apart from what the metrics need (ground truth)
    tasks, truth = [], []
    for item in range(n_items):
        views, gt = {}, {}
        for p in (pairs[item * len(fwd) + v] for v in range(len(fwd))):
            i, j = map(int, p["view_sel"])
            views.setdefault(i, p["pc1"])
            views.setdefault(j, p["pc2"])
            gt[(i, j)], gt[(j, i)] = p["flow1"], p["flow2"]
            item_name = p["name"]
        tasks.append((views, fwd, rows, dict(cfg)))
        truth.append((item_name, gt))

    bar = Progress(n_items * len(rows), desc=f"flow {split}", enabled=progress)
    written: dict = {}
    gts, ests, secs = [], [], 0.0
    from ogc_ref.threads import ordered_map

    with ordered_map(_item_flows, tasks, jobs, n_items, what=f"scene flow of split {split}") as results:
        for (item_name, gt), (est, sec) in zip(truth, results):
            secs += sec
            if any(r not in est for r in rows):
                raise ValueError(f"view pairs {fwd} do not produce every row of {rows}")
            written[item_name] = np.stack([est[r] for r in rows])
            for r in rows:
                gts.append(gt[r])
                ests.append(est[r])
                bar.update(1)
    bar.close()
    sel = [list(r) for r in rows]
    path = dataset.write_flow_preds(name, split, written, view_sel=sel, flow_root=flow_root)
    # items may differ in N: pool per point by concatenating
    g = np.concatenate(gts)[None]
    e = np.concatenate(ests)[None]
    return {
        "estimated": eval_flow(g, e, 0.01),
        "zero": eval_flow(g, np.zeros_like(g), 0.01),
        "seconds_per_pair": secs / max(len(ests), 1),
        "n_pairs": len(ests),
        "path": str(path),
    }
