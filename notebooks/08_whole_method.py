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
# # 8 · The whole method: Algorithm 1 end to end
#
# Paper Section 3.3, Algorithm 1 ("Iterative optimization of object segmentation and scene flow
# estimation"):
#
# * **Stage 0** — estimate the scene flow $\boldsymbol{M}^t$ of every training pair with a
#   self-supervised estimator (notebook 7).
# * For $R$ rounds:
#   * **Stage 1** — train the segmentation network (notebook 4) from scratch with
#     $$\ell_{seg} = \ell_{dynamic} + \ell_{smooth} + \ell_{invariant}$$
#     (notebook 3; official weights 10, 0.1, 0.1; "we exclude the invariance loss from object
#     segmentation optimization stage in the early rounds ... and then add $l_{invariant}$ back
#     in the final round"), and predict masks $\boldsymbol{O}^t, \boldsymbol{O}^{t+1}$;
#   * **Stage 2** — improve every pair's flow with object-aware ICP (notebook 5):
#     $\boldsymbol{M}^t \leftarrow \boldsymbol{\hat M}^t$.
#
# Then the test frames are segmented from single point clouds (no flow at test time) and
# scored with the metrics of notebook 6, next to the classical baselines of the paper's
# Table 1 (WardLinkage and DBSCAN on geometry; TrajAffn and SSC on the same flow). Everything
# here runs `ogc_ref.iterative.run_ogc` and `ogc_ref.baselines` at a notebook-sized budget on
# `tiny_data/sapien_tiny`; `ogc-ref demo` runs the same pipeline at a larger one.

# %%
import dataclasses
import tempfile
import time
from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np
from autograd import grad
from IPython.display import Image, display
from scipy.optimize import linear_sum_assignment
from threadpoolctl import threadpool_limits

from ogc_ref import baselines, config, flow, inference, iterative, losses, paths, viz
from ogc_ref.data import augment_transform, open_dataset
from ogc_ref.golden import check as gcheck
from ogc_ref.golden import format as gformat
from ogc_ref.viz import notebook_setup

# %% tags=["parameters"]
FAST, HAVE_TORCH = notebook_setup(torch_threads=1)  # OGC_REF_FAST, OGC_REF_NO_TORCH
MAX_OBJECTS = 3 if FAST else 10  # objects per split (train / val / test)
EPOCHS = 4 if FAST else 10  # epochs per round
INVARIANCE_EPOCHS = 0  # last epochs of the last round trained on two augmented views + l_invariant
# the preset's lr 1e-3 and smoothness after 200 samples; the fast setting (36 samples per round)
# needs a larger step and an earlier smoothness start to get anywhere
LR, SMOOTH_START = (3e-3, 24) if FAST else (1e-3, 200)
ROUNDS = 2  # R
# Stage 0: the fast setting uses the ground truth + noise as a stand-in for the estimator
# (estimating 6 flow rows per object takes ~1-4 s each); the full setting runs ogc_ref.flow.
STAGE0 = "gt+noise:0.01" if FAST else "estimate"
threadpool_limits(1)  # one BLAS thread: faster for these thin matmuls on 2 cores (docs/train.md)
if HAVE_TORCH:
    import torch
T0 = time.perf_counter()

# %% [markdown]
# ## Stage 0: the initial scene flow

# %%
ds = open_dataset("sapien_tiny")
work = Path(tempfile.mkdtemp(prefix="ogc_nb8_"))
flow_root = work / "flow_preds"  # never written into the bundled data
if STAGE0 == "estimate":
    for split in ("train", "val", "test"):
        r = flow.estimate_dataset(ds, split, "estimated", flow_root=flow_root, progress=False,
                                  max_objects=MAX_OBJECTS, preset="fast")
        print(f"{split:5s}: {r['n_pairs']} flows, EPE3D {r['estimated']['EPE3D']:.4f} "
              f"(zero flow {r['zero']['EPE3D']:.4f}), {r['seconds_per_pair']:.1f} s each")
    spec = "estimated"
else:
    spec = STAGE0
print("training flow:", spec)

# %% [markdown]
# ## Stages 1 and 2, for R rounds
#
# The `tiny` preset's network and data (the `lite` network on 128-point subsamples, batches of
# 4, the schedule shape) with the official loss weights and smoothness radii and lr 1e-3,
# `EPOCHS` epochs per round, object-aware ICP with 20 iterations after round 1. The invariance
# loss is implemented (and verified below), but switched off here (`INVARIANCE_EPOCHS = 0`): in
# rounds this short, adding it for the last 2 of 6 epochs lowered test F1 from 45.6 to 38.6
# (measured, `ogc_ref.config`); the paper, too, trains without it first (Appendix A.4).
# `ogc-ref demo` trains longer and differs in three measured ways (`ogc_ref.config._tiny`,
# docs/train.md): smoothness radii twice the official ones (they are meant for 512 points; at
# 128 the same neighbours are twice as far) with weight 0.03, the invariance loss in the last
# round from epoch 11, and 2 seeds probed per round. Note also that an all-in-one-slot mask has
# zero smoothness *and* zero invariance loss: only the dynamic loss argues against it.

# %%
cfg = config.preset("tiny")
cfg.rounds = ROUNDS
# one seed per round: the preset's restarts (2 seeds probed, the lowest validation loss kept; not
# part of the paper) would nearly double the cost of these short rounds
cfg.train = dataclasses.replace(cfg.train, epochs=EPOCHS, aug_transform_epoch=EPOCHS - INVARIANCE_EPOCHS,
                                start_steps=[0, SMOOTH_START, 0], lr=LR, restarts=1,
                                weights=[10.0, 0.1, 0.1], knn_radius=0.1, ball_q_radius=0.2)
test_frames = list(ds.frames("test", max_objects=MAX_OBJECTS))
rounds = iterative.run_ogc(ds, cfg, work / "runs", flow=spec, flow_root=flow_root, max_objects=MAX_OBJECTS,
                       test_frames=test_frames, show_progress=False, log=print,
                       icp_splits=("train", "val"))  # the flows later rounds train and validate on
t_train = time.perf_counter() - T0
final = rounds[-1]["result"]

fig, axes = plt.subplots(1, 2, figsize=(10, 3.2))
for r in rounds:
    axes[0].plot([h["train_loss"] for h in r["history"]], "o-", label=f"round {r['round']}")
axes[0].set_xlabel("epoch")
axes[0].set_title("training loss (l_seg)")
axes[0].legend()
labels, epe = [], []
for r in rounds:
    labels.append(f"R{r['round']} train flow")
    epe.append(r["flow"]["EPE3D"])
axes[1].bar(labels, epe, color=["C0", "C2", "C2"][: len(epe)])
axes[1].set_ylabel("EPE3D")
axes[1].set_title("flow each round trains on (after OA-ICP)")
plt.tight_layout()
plt.show()

# %% [markdown]
# ## The ranking against the baselines
#
# Each baseline's free parameter (number of clusters, or DBSCAN's radius) is chosen by F1 on
# the validation frames; the motion baselines get the same initial flow as OGC — and they need
# it at test time, while OGC segments single frames. How they rank depends on that flow: with
# the estimated flow (the full setting, whose outputs are committed here) its errors hit the
# motion baselines directly, while OGC only learnt from it, as in the paper's Table 1; with the
# fast setting's near-perfect flow (ground truth + 0.01 noise) the motion baselines win at
# this tiny training budget (a few hundred gradient steps on a few objects, against the
# paper's 40 epochs on 82k pairs). `docs/train.md` has larger measured runs.

# %%
sel = iterative.subset(ds, "val", MAX_OBJECTS)
val = list(ds.pairs("val", view_sel=ds.test_view_sel, flow=spec, flow_root=flow_root, **sel))
test = list(ds.pairs("test", view_sel=ds.test_view_sel, flow=spec, flow_root=flow_root,
                     **iterative.subset(ds, "test", MAX_OBJECTS)))
NAMES = {"ward_linkage": "WardLinkage", "dbscan": "DBSCAN", "traj_affinity": "TrajAffn", "ssc": "SSC"}
if FAST:  # SSC's sparse coding costs ~1.5 s per frame: left out of the fast setting
    NAMES.pop("ssc")
    print("SSC: left out in the fast setting")
val = val[:12]  # parameter selection on the first 12 validation frames
table = {}
base_labels = {}
for m, name in NAMES.items():
    best, _ = baselines.select_params(m, val, cfg.baseline_candidates[m])
    par = {baselines.FREE_PARAM[m]: best}
    table[name] = {k: 100 * v for k, v in baselines.evaluate(m, test, **par).items()}
    base_labels[name] = [baselines.run(m, p["pc1"], p["flow1"], **par) for p in test[:2]]
table["OGC (ours)"] = rounds[-1]["OGC"]
order = sorted(table, key=lambda k: -table[k]["F1"])
cols = ["AP", "PQ", "F1", "Pre", "Rec", "mIoU", "RI"]
print(f"{'method':12s}" + "".join(f"{c:>7s}" for c in cols))
for k in order:
    print(f"{k:12s}" + "".join(f"{table[k][c]:7.1f}" for c in cols))

# %% [markdown]
# ## Segmentations of test frames
#
# Ground truth, OGC (single frame in, no flow) and the best baseline, colours matched to the
# ground truth (`ogc_ref.viz.plot_segmentations`).

# %%
best_base = max((k for k in table if k != "OGC (ours)"), key=lambda k: table[k]["F1"])
pcs = np.stack([p["pc1"] for p in test[:2]])
ogc_masks = inference.segment(final.params, final.net_cfg, pcs, n_points=cfg.train.n_points)
panels, titles = [], []
for i in range(len(pcs)):
    gt_i = test[i]["segm1"]
    panels += [gt_i, viz.match_labels(gt_i, ogc_masks[i].argmax(-1)),
               viz.match_labels(gt_i, base_labels[best_base][i])]
    titles += [f"{test[i]['name']}: ground truth", "OGC", best_base]
png = viz.plot_segmentations([pcs[i // 3] for i in range(len(panels))], panels, titles, work / "seg.png",
                             match_to=None, dpi=50, ncols=3)
display(Image(filename=str(png)))
t_all = time.perf_counter() - T0
print(f"stage 0 + Algorithm 1: {t_train:.1f} s; with baselines and pictures: {t_all:.1f} s")

# %% [markdown]
# ## Verification
#
# What training optimises is `losses.ogc_unsup_loss` on two augmented views of each pair
# (`data.augment_transform`): $10\,\ell_{dynamic} + 0.1\,\ell_{smooth}$ summed over the four
# frames and halved (two views), plus $0.1\,\ell_{invariant}$ between the views of frame 1 and
# of frame 2.
#
# **Live PyTorch**: that total written in torch from the equations (as in notebook 3, compact)
# on the four frames with the trained network's masks; value and gradient wrt the masks
# against `autograd.grad` of ogc_ref.
#
# **Golden**: the official `UnsupervisedOGCLoss` cases (4 frames, before and after the
# smoothness starts) and `augment_transform` (with its recorded random draws).

# %%
pair = ds.pairs("train", flow="gt")[0]
aug_pcs, aug_flows = augment_transform(np.stack([pair["pc1"], pair["pc2"]]),
                                       np.stack([pair["flow1"], pair["flow2"]]), np.random.default_rng(0))
aug_pcs, aug_flows = aug_pcs.astype(np.float64), aug_flows.astype(np.float64)
frames4 = [aug_pcs[i][None] for i in range(4)]
flows4 = [aug_flows[i][None] for i in range(4)]
masks4 = np.stack([inference.segment(final.params, final.net_cfg, f.astype(np.float32)) for f in frames4])
masks4 = 0.9 * masks4.astype(np.float64) + 0.1 / masks4.shape[-1]  # (4, 1, N, K); every slot non-empty


def ours_total(ms):
    return losses.ogc_unsup_loss(frames4, ms, flows4, it=None)[0]


ours_val = float(ours_total(masks4))
ours_grad = grad(ours_total)(masks4)

checks = {}
if HAVE_TORCH:
    def t_dyn(p, m, f):
        out = torch.zeros_like(p)
        for k in range(m.shape[1]):
            w = m[:, k].detach()
            mu1, mu2 = (w[:, None] * p).sum(0) / w.sum(), (w[:, None] * (p + f)).sum(0) / w.sum()
            U, s, Vh = torch.linalg.svd((p - mu1).T @ (w[:, None] * (p + f - mu2)))
            d = torch.sign(torch.det(Vh.T @ U.T))
            R = Vh.T @ torch.diag(torch.stack([torch.ones_like(d), torch.ones_like(d), d])) @ U.T
            out = out + m[:, k:k + 1] * (p @ R.T + mu2 - R @ mu1).detach()
        return torch.linalg.norm(out - (p + f), dim=-1).mean()

    def t_smooth(p, m):
        d = torch.cdist(p, p)
        dk, knn = torch.topk(d, 8, largest=False)
        knn = torch.where(dk > 0.1, knn[:, :1], knn)
        ball = []
        for i in range(len(p)):
            hits = torch.nonzero(d[i] ** 2 < 0.2**2)[:, 0][:16]
            ball.append(torch.cat([hits, hits[:1].repeat(16 - len(hits))]))
        ball = torch.stack(ball)
        return 3 * (m[:, None] - m[knn]).abs().sum(-1).mean() + (m[:, None] - m[ball]).abs().sum(-1).mean()

    def t_match(a, b):
        K = a.shape[1]
        ha = torch.nn.functional.one_hot(a.argmax(-1), K).double()
        hb = torch.nn.functional.one_hot(b.argmax(-1), K).double()
        inter = ha.T @ hb
        iou = inter / (ha.sum(0)[:, None] + hb.sum(0)[None] - inter).clamp(min=1e-10)
        r, c = linear_sum_assignment(iou.float().numpy(), maximize=True)
        P = torch.zeros_like(iou)
        P[r, c] = 1
        return (b @ P.T).detach()

    def t_inv(a, b):
        d_ab = torch.linalg.norm(a - t_match(a, b), dim=-1).mean()
        return d_ab + torch.linalg.norm(b - t_match(b, a), dim=-1).mean()

    tp = [torch.tensor(f[0]) for f in frames4]
    tf = [torch.tensor(f[0]) for f in flows4]
    tm = [torch.tensor(m[0], requires_grad=True) for m in masks4]
    total = 0.5 * sum(10 * t_dyn(p, m, f) + 0.1 * t_smooth(p, m) for p, m, f in zip(tp, tm, tf))
    total = total + 0.1 * (t_inv(tm[0], tm[2]) + t_inv(tm[1], tm[3]))
    total.backward()
    checks["total loss"] = abs(total.item() - ours_val)
    checks["d/dmasks"] = max(np.abs(t.grad.numpy() - g[0]).max() for t, g in zip(tm, ours_grad))
    for k, v in checks.items():
        print(f"live torch, max abs difference of {k:10s}: {v:.1e}")

# %%
GOLDEN = paths.tiny_data() / "golden" / "official"
manifest = gformat.load_manifest(GOLDEN)
rows = []
for case in manifest["cases"]:
    if case["op"] in {"ogc_unsup_loss", "augment_transform"}:
        rows += gcheck.check_case(case, gformat.load_case(GOLDEN, case))
for r in rows:
    note = f" ({r.note})" if r.note else ""
    print(f"{r.case:30s} {r.key:32s} max abs err {r.max_abs:9.2e} (atol {r.atol:.0e})  "
          f"{'PASS' if r.ok else 'FAIL'}{note}")
# %%
assert all(r.ok for r in rows), [r for r in rows if not r.ok]
assert len(rows) >= 10
assert all(np.isfinite(v) for v in table["OGC (ours)"].values())
assert table["OGC (ours)"]["F1"] > table["WardLinkage"]["F1"]  # learnt parts beat geometric clustering
if HAVE_TORCH:
    assert all(v < 1e-9 for v in checks.values()), checks
print("all checks passed")
