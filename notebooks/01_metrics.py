# ---
# jupyter:
#   jupytext:
#     formats: ipynb,py:percent
#     text_representation:
#       extension: .py
#       format_name: percent
#   kernelspec:
#     display_name: Python 3
#     language: python
#     name: python3
# ---

# %% [markdown]
# # 6 · The segmentation metrics: AP, PQ, F1, mIoU, RI
#
# "We follow [Nunes 2018] and report the F1-score, Precision, and Recall with an IoU threshold
# of 0.5. In addition, we report the Average Precision (AP) score following COCO dataset and
# the Panoptic Quality (PQ) score. The mean Intersection over Union (mIoU) score and the Rand
# Index (RI) score implemented in [Huang 2021] are also included. Note that, all metrics are
# computed in a class-agnostic manner." (paper Section 4)
#
# A predicted object is the set of points whose argmax slot it is. It is a **true positive**
# when its IoU with some ground-truth object is $\ge 0.5$. With $TP$, $FP$ (other predictions)
# and $FN$ (ground-truth objects without a match):
#
# $$
# \mathrm{Pre} = \frac{TP}{TP+FP},\quad \mathrm{Rec} = \frac{TP}{TP+FN},\quad
# F_1 = \frac{2\,\mathrm{Pre}\,\mathrm{Rec}}{\mathrm{Pre}+\mathrm{Rec}},\quad
# PQ = \frac{\sum_{(p,g)\in TP} \mathrm{IoU}(p,g)}{TP + \tfrac12 FP + \tfrac12 FN}
# $$
#
# **AP** ranks the predictions by confidence (the mean soft score of a prediction over its
# points) and averages the monotone precision at 101 recall levels (COCO). **mIoU** matches
# ground-truth objects to slots one-to-one (Hungarian, maximising IoU) and averages the IoU
# over ground-truth objects. **RI** is the fraction of point pairs $(i, j)$ on which "same
# ground-truth object" and "same predicted slot" agree:
#
# $$ RI = \frac{1}{N^2}\sum_{i,j} \mathbb{1}\big[\,[g_i = g_j] = [s_i = s_j]\,\big]. $$
#
# AP, PQ, F1, Pre and Rec pool all predicted objects over the whole test set; mIoU and RI are
# per frame, then averaged (as the official test script).

# %%
import matplotlib.pyplot as plt
import numpy as np
from scipy.optimize import linear_sum_assignment

from ogc_ref import paths
from ogc_ref.data import open_dataset
from ogc_ref.golden import check as gcheck
from ogc_ref.golden import format as gformat
from ogc_ref.metrics import segmentation_metrics
from ogc_ref.viz import notebook_setup

# %% tags=["parameters"]
FAST, HAVE_TORCH = notebook_setup(torch_threads=0)  # OGC_REF_FAST, OGC_REF_NO_TORCH
K = 8
N_FRAMES = 6 if FAST else 24  # test frames for the live comparison
if HAVE_TORCH:
    import torch

# %% [markdown]
# ## Hand-made predictions with obvious answers
#
# 100 points, three ground-truth objects of 40, 30 and 30 points.
#
# * **perfect** (other slot numbers): every object found exactly — all metrics 1.
# * **one slot**: a single prediction, IoU 0.4 with the largest object, so no match —
#   AP = PQ = F1 = 0; mIoU = 0.4/3; RI = (40²+30²+30²)/100² = 0.34.
# * **fragmented** 70/30: each object cut into a 70 % piece (scored 0.9) and a 30 % piece
#   (scored 0.6): 3 TP of IoU 0.7 and 3 FP — Pre ½, Rec 1, F1 ⅔, PQ = 2.1/4.5, mIoU 0.7,
#   RI = 1 − 2(28·12+21·9+21·9)/100², and AP = 1: the confident predictions are all right.
# * **spurious, confident**: perfect, plus 5 points of object 0 in a 4th slot scored *more*
#   confidently than the rest — F1 = 6/7, AP = ¾ (the false positive ranks first).
# * **spurious, unsure**: the same with the spurious slot scored *less* confidently — F1 = 6/7,
#   AP = 1.

# %%
gt = np.repeat([0, 1, 2], [40, 30, 30])


def masks_from(slots, conf):
    m = np.full((len(slots), K), 0.0)
    m[np.arange(len(slots)), slots] = conf
    m += (1 - m.sum(1, keepdims=True)) / K  # rows sum to 1, argmax unchanged
    return m[None]


def pieces(frac):
    out = gt * 2
    for g in range(3):
        idx = np.flatnonzero(gt == g)
        out[idx[int(frac * len(idx)):]] += 1
    return out


spur = np.array([5, 2, 7])[gt]
spur[:5] = 3
conf_hi, conf_lo = np.full(100, 0.9), np.full(100, 0.9)
conf_hi[:5], conf_lo[:5] = 0.99, 0.5
CASES = {
    "perfect": masks_from(np.array([5, 2, 7])[gt], np.full(100, 0.9)),
    "one slot": masks_from(np.zeros(100, int), np.full(100, 0.9)),
    "fragmented": masks_from(pieces(0.7), np.where(pieces(0.7) % 2 == 0, 0.9, 0.6)),
    "spurious, confident": masks_from(spur, conf_hi),
    "spurious, unsure": masks_from(spur, conf_lo),
}
EXPECTED = {
    "perfect": dict(AP=1, PQ=1, F1=1, Pre=1, Rec=1, mIoU=1, RI=1),
    "one slot": dict(AP=0, PQ=0, F1=0, Pre=0, Rec=0, mIoU=0.4 / 3, RI=0.34),
    "fragmented": dict(AP=1.0, PQ=2.1 / 4.5, F1=2 / 3, Pre=0.5, Rec=1, mIoU=0.7,
                       RI=1 - 2 * (28 * 12 + 21 * 9 + 21 * 9) / 100**2),
    "spurious, confident": dict(AP=0.75, F1=6 / 7, Pre=0.75, Rec=1),
    "spurious, unsure": dict(AP=1.0, F1=6 / 7, Pre=0.75, Rec=1),
}
results = {name: segmentation_metrics(m, gt[None]) for name, m in CASES.items()}
names = ["AP", "PQ", "F1", "Pre", "Rec", "mIoU", "RI"]
print(f"{'':20s}" + "".join(f"{n:>7s}" for n in names))
for case, r in results.items():
    print(f"{case:20s}" + "".join(f"{r[n]:7.3f}" for n in names))

fig, ax = plt.subplots(figsize=(9, 3.2))
w = 0.16
for i, (case, r) in enumerate(results.items()):
    ax.bar(np.arange(len(names)) + (i - 2) * w, [r[n] for n in names], w, label=case)
ax.set_xticks(range(len(names)))
ax.set_xticklabels(names)
ax.legend(fontsize=7, ncol=3)
ax.set_ylim(0, 1.15)
plt.show()

# %% [markdown]
# ## On a real object
#
# The same kinds of prediction on a SAPIEN-like test frame (true parts; all in one slot; each
# part cut in two along its longest axis), and the metrics `ogc_ref.metrics` gives them.

# %%
ds = open_dataset("sapien_tiny")
frame = max(ds.frames("test")[:8], key=lambda f: len(np.unique(f["segm"])))
pc, segm = frame["pc"], frame["segm"]
cut = segm * 2
for g in np.unique(segm):
    x = pc[segm == g] - pc[segm == g].mean(0)
    a = np.linalg.svd(x, full_matrices=False)[2][0]
    cut[np.flatnonzero(segm == g)[x @ a > 0]] += 1
real = {"truth": segm, "one slot": np.zeros_like(segm), "parts cut in two": cut}
fig = plt.figure(figsize=(12, 3.6))
for i, (name, lab) in enumerate(real.items()):
    r = segmentation_metrics(masks_from(lab, np.full(len(lab), 0.9)), segm[None])
    ax = fig.add_subplot(1, 3, i + 1, projection="3d")
    ax.scatter(pc[:, 0], pc[:, 2], pc[:, 1], c=lab, cmap="tab10", vmin=0, vmax=9, s=4)
    ax.set_xticks([])
    ax.set_yticks([])
    ax.set_zticks([])
    score = f"F1 {r['F1']:.2f}  PQ {r['PQ']:.2f}  mIoU {r['mIoU']:.2f}  RI {r['RI']:.2f}"
    ax.set_title(f"{name}\n{score}", fontsize=9)
plt.show()

# %% [markdown]
# ## Verification
#
# **Live PyTorch**: the definitions above written in torch (IoU matrix from one-hot argmax
# masks, the 0.5 match, the confidences, the COCO-style AP, PQ / F1 / Pre / Rec, the Hungarian
# mIoU, the $N \times N$ co-membership RI) on noisy predictions of `N_FRAMES` test frames
# (25 % of the points relabelled at random, slots shuffled, random soft scores), pooled like
# the official test script. The metrics have no gradient; values must agree.
#
# **Golden**: the official `eval_segm` / `calculate_AP` / `calculate_PQ_F1` /
# `ClusteringMetrics` cases (with and without ignored small objects) and `eval_flow`,
# through `ogc_ref.golden`.

# %%
rng = np.random.default_rng(0)
frames = ds.frames("test")[:N_FRAMES]
noisy_masks, segms = [], []
for f in frames:
    lab = rng.permutation(K)[f["segm"]]
    flip = rng.random(len(lab)) < 0.25
    lab[flip] = rng.integers(0, K, flip.sum())
    noisy_masks.append(masks_from(lab, rng.uniform(0.3, 1.0, len(lab)))[0])
    segms.append(f["segm"])
noisy_masks, segms = np.stack(noisy_masks), np.stack(segms)
ours = segmentation_metrics(noisy_masks, segms)

checks = {}
if HAVE_TORCH:
    def t_frame(m, g):
        slot = m.argmax(1)
        P = torch.nn.functional.one_hot(slot, K).double()[:, torch.unique(slot)]  # predicted objects
        G = torch.nn.functional.one_hot(g).double()[:, torch.unique(g)]
        inter = G.T @ P
        iou = inter / (G.sum(0)[:, None] + P.sum(0)[None] - inter)
        conf = (P * m[:, torch.unique(slot)]).sum(0) / P.sum(0)
        Gk = torch.nn.functional.one_hot(g, max(K, int(g.max()) + 1)).double()
        Pk = torch.nn.functional.one_hot(slot, Gk.shape[1]).double()
        ik = Gk.T @ Pk
        iou_k = (ik / (Gk.sum(0)[:, None] + Pk.sum(0)[None] - ik + 1e-8))[: int(g.max()) + 1]
        r, c = linear_sum_assignment(iou_k.numpy(), maximize=True)
        same_g, same_s = g[:, None] == g[None], slot[:, None] == slot[None]
        return iou.max(0).values, conf, G.shape[1], iou_k[r, c].mean(), (same_g == same_s).double().mean()

    def t_ap(hit, conf, n_gt):
        hit = hit[torch.argsort(-conf, stable=True)]
        tp, fp = hit.cumsum(0), (1 - hit).cumsum(0)
        prec, rec = tp / (tp + fp), tp / n_gt
        prec = torch.flip(torch.cummax(torch.flip(prec, [0]), 0).values, [0])
        levels = torch.linspace(0, 1, 101, dtype=torch.float64)
        pos = torch.searchsorted(rec, levels)
        return torch.where(pos < len(prec), prec[pos.clamp(max=len(prec) - 1)], 0.0).mean()

    outs = [t_frame(torch.tensor(m), torch.tensor(g)) for m, g in zip(noisy_masks, segms)]
    iou = torch.cat([o[0] for o in outs])
    conf = torch.cat([o[1] for o in outs])
    n_gt = sum(o[2] for o in outs)
    hit = (iou >= 0.5).double()
    tp, fp = hit.sum(), len(hit) - hit.sum()
    fn = n_gt - tp
    theirs = {
        "AP": t_ap(hit, conf, n_gt), "PQ": (iou * hit).sum() / (tp + fp / 2 + fn / 2),
        "Pre": tp / (tp + fp), "Rec": tp / (tp + fn), "F1": 2 * tp / (2 * tp + fp + fn),
        "mIoU": torch.stack([o[3] for o in outs]).mean(), "RI": torch.stack([o[4] for o in outs]).mean(),
    }
    checks = {k: abs(float(v) - ours[k]) for k, v in theirs.items()}
    print("ogc_ref   :", {k: round(v, 4) for k, v in ours.items()})
    print("live torch:", {k: round(float(v), 4) for k, v in theirs.items()})

# %%
GOLDEN = paths.tiny_data() / "golden" / "official"
manifest = gformat.load_manifest(GOLDEN)
rows = []
for case in manifest["cases"]:
    if case["op"] in {"seg_metrics", "ap_pq", "eval_flow"}:
        rows += gcheck.check_case(case, gformat.load_case(GOLDEN, case))
for r in rows:
    print(f"{r.case:32s} {r.key:30s} max abs err {r.max_abs:9.2e}  {'PASS' if r.ok else 'FAIL'}")

# %%
assert len(rows) >= 20 and all(r.ok for r in rows), [r for r in rows if not r.ok]
for case, exp in EXPECTED.items():
    for k, v in exp.items():
        assert abs(results[case][k] - v) < 1e-6, (case, k, results[case][k], v)
if HAVE_TORCH:
    assert all(v < 1e-9 for v in checks.values()), checks
print("all checks passed")
