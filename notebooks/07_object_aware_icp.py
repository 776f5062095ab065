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
# # 5 · Object-aware ICP
#
# Between the rounds of Algorithm 1, OGC improves the scene flow with the masks it has learnt
# (paper Appendix A.2, Algorithm 2). Given two frames $\boldsymbol{P}^t, \boldsymbol{P}^{t+1}$, a
# flow $\boldsymbol{M}^t$ and masks $\boldsymbol{O}^t, \boldsymbol{O}^{t+1}$:
#
# 1. **Match the masks of the two frames**: warp $\boldsymbol{P}^t$ by the flow, give each point of
#    $\boldsymbol{P}^{t+1}$ the mask of its nearest warped point ($\boldsymbol{\hat O}^{t+1}$), match
#    the slots of $\boldsymbol{\hat O}^{t+1}$ and $\boldsymbol{O}^{t+1}$ by IoU (Hungarian) and
#    reorder. Object consistency: $\boldsymbol{O} = \boldsymbol{O}^t (\boldsymbol{O}^{t+1})^{\intercal}$.
# 2. **Iterate**: soft correspondences restricted to the same object,
#    $$\boldsymbol{C}_{ij} = \exp(- \boldsymbol{\delta}_{ij} / \tau), \quad
#    \boldsymbol{\delta}_{ij} = \Big\| \boldsymbol{p}^t_i + \boldsymbol{m}^t_i -
#    \boldsymbol{p}^{t+1}_j \Big\|_2,
#    \qquad \boldsymbol{C} = \boldsymbol{C} * \boldsymbol{O},$$
#    a flow from them,
#    $$\boldsymbol{m}^t_i = \dfrac{ \sum_{j=1}^{N} \boldsymbol{C}_{ij} (\boldsymbol{p}^{t+1}_j -
#    \boldsymbol{p}^{t}_i) }{ \sum_{j=1}^{N} \boldsymbol{C}_{ij} },$$
#    one weighted-Kabsch motion $\boldsymbol{T}_k$ per object, and the rigid flow
#    $$\boldsymbol{M}^t = \sum_{k=1}^K \boldsymbol{O}_k^t * ( \boldsymbol{T}_k \circ \boldsymbol{P}^t -
#    \boldsymbol{P}^t ).$$
#
# In words: classical ICP, but every object is aligned separately, and only to the points of
# the same object in the next frame. The plain **weighted Kabsch** refinement (one rigid fit
# per object to the *given* flow, no second frame) can only make the flow rigid; object-aware
# ICP can also correct it, because it looks at where the next frame's points actually are.

# %%
import matplotlib.pyplot as plt
import numpy as np
from autograd import grad
from scipy.optimize import linear_sum_assignment

from ogc_ref import icp, paths
from ogc_ref.data import open_dataset
from ogc_ref.golden import check as gcheck
from ogc_ref.golden import format as gformat
from ogc_ref.metrics import eval_flow
from ogc_ref.viz import notebook_setup

# %% tags=["parameters"]
FAST, HAVE_TORCH = notebook_setup(torch_threads=2)  # OGC_REF_FAST, OGC_REF_NO_TORCH
N_PAIRS = 8 if FAST else 24  # pairs for the EPE curves
N_ITER = 20  # object-aware ICP iterations (round 1 of the paper)
TAU = 0.01  # temperature
K = 8
if HAVE_TORCH:
    import torch

# %% [markdown]
# ## A biased flow to correct
#
# Pairs of the bundled SAPIEN-like set with the true part masks (slightly soft; the slots of
# frame 2 shuffled, so step 1 has something to match). The starting flow is the ground truth
# with a **systematic error per part** (each part's flow shifted by a random 0.03) plus noise
# (0.01 per coordinate) — the kind of error a flow estimator makes on a whole part.

# %%
ds = open_dataset("sapien_tiny")
pairs = [ds.pairs("train", flow="gt")[i] for i in range(0, 3 * N_PAIRS, 3)]
rng = np.random.default_rng(0)


def soft(labels, p=0.95):
    m = np.full((len(labels), K), (1 - p) / (K - 1), np.float32)
    m[np.arange(len(labels)), labels] = p
    return m


pc1 = np.stack([p["pc1"] for p in pairs])
pc2 = np.stack([p["pc2"] for p in pairs])
gt = np.stack([p["flow1"] for p in pairs])
mask1 = np.stack([soft(p["segm1"]) for p in pairs])
mask2 = np.stack([soft(p["segm2"])[:, rng.permutation(K)] for p in pairs])
bias = np.stack([rng.normal(0, 0.03 / np.sqrt(3), (K, 3))[p["segm1"]] for p in pairs])
flow0 = (gt + bias + rng.normal(0, 0.01, gt.shape)).astype(np.float32)


def epe(f):
    return eval_flow(gt, f)["EPE3D"]


kabsch_flow = icp.weighted_kabsch_flow(pc1, flow0, mask1)
curve = [epe(flow0)]
for it in range(1, N_ITER + 1):
    curve.append(epe(icp.object_aware_icp(pc1, pc2, flow0, mask1, mask2, n_iter=it, temperature=TAU)))
oa_flow = icp.object_aware_icp(pc1, pc2, flow0, mask1, mask2, n_iter=N_ITER, temperature=TAU)
res = {"initial": eval_flow(gt, flow0), "weighted Kabsch": eval_flow(gt, kabsch_flow),
       "object-aware ICP": eval_flow(gt, oa_flow)}
print(f"{'':18s} {'EPE3D':>7s} {'AccS':>6s} {'AccR':>6s} {'Outl.':>6s}")
for k, v in res.items():
    acc = f"{100 * v['AccS']:6.1f} {100 * v['AccR']:6.1f} {100 * v['Outlier']:6.1f}"
    print(f"{k:18s} {v['EPE3D']:7.4f} {acc}")

plt.figure(figsize=(5.5, 3.5))
plt.plot(range(N_ITER + 1), curve, "o-", label="object-aware ICP")
plt.axhline(res["weighted Kabsch"]["EPE3D"], color="C1", ls="--", label="weighted Kabsch")
plt.axhline(curve[0], color="0.5", ls=":", label="initial flow")
plt.xlabel("iteration")
plt.ylabel("EPE3D")
plt.legend()
plt.title(f"{N_PAIRS} pairs, tau = {TAU}")
plt.show()

# %% [markdown]
# ## The flow of one pair, iteration by iteration
#
# Error of each point (colour, clipped at 0.05) for the initial flow, after 1, 3 and
# `N_ITER` iterations. Each part's error drops as a whole: the object-level alignment fixes
# the part's systematic shift.

# %%
shots = [0, 1, 3, N_ITER]
fig = plt.figure(figsize=(14, 3.6))
for i, it in enumerate(shots):
    f = flow0[:1] if it == 0 else icp.object_aware_icp(pc1[:1], pc2[:1], flow0[:1], mask1[:1], mask2[:1],
                                                       n_iter=it, temperature=TAU)
    e = np.linalg.norm(f[0] - gt[0], axis=-1)
    ax = fig.add_subplot(1, len(shots), i + 1, projection="3d")
    ax.scatter(pc1[0, :, 0], pc1[0, :, 2], pc1[0, :, 1], c=np.minimum(e, 0.05), cmap="magma_r",
               vmin=0, vmax=0.05, s=5)
    ax.set_xticks([])
    ax.set_yticks([])
    ax.set_zticks([])
    ax.set_title(f"iteration {it}: EPE {e.mean():.4f}")
plt.show()

# %% [markdown]
# ## Verification
#
# **Live PyTorch**: Algorithm 2 written in torch from the equations above (nearest-neighbour
# mask interpolation, IoU + Hungarian, `torch.cdist`, the softmax restricted by
# $\boldsymbol{O}$, the per-object weighted Kabsch with `torch.linalg.svd`, the blend), run on the
# same inputs; the output flows must agree. Object-aware ICP is not differentiated in OGC (it
# produces training targets), so the gradient check is on its differentiable step 1, the
# mask interpolation: `autograd.grad` vs `backward()` of a random linear functional.
#
# **Golden**: the official `object_aware_icp` (5, 10 and 20 iterations), `weighted_kabsch` and
# `interpolate_mask_by_flow` cases, through `ogc_ref.golden`.

# %%
checks = {}
if HAVE_TORCH:
    def t_kabsch(p, q, w):
        mu1, mu2 = (w[:, None] * p).sum(0) / w.sum(), (w[:, None] * q).sum(0) / w.sum()
        U, s, Vh = torch.linalg.svd((p - mu1).T @ (w[:, None] * (q - mu2)))
        d = torch.sign(torch.det(Vh.T @ U.T))
        R = Vh.T @ torch.diag(torch.stack([torch.ones_like(d), torch.ones_like(d), d])) @ U.T
        return R, mu2 - R @ mu1

    def t_oa_icp(p1, p2, f, o1, o2, n_iter, tau):
        o2_hat = o1[torch.cdist(p2, p1 + f).argmin(1)]  # step 1: nearest warped point's mask
        h1 = torch.nn.functional.one_hot(o2_hat.argmax(1), K).double()
        h2 = torch.nn.functional.one_hot(o2.argmax(1), K).double()
        inter = h1.T @ h2
        iou = inter / (h1.sum(0)[:, None] + h2.sum(0)[None] - inter).clamp(min=1e-10)
        r, c = linear_sum_assignment(iou.float().numpy(), maximize=True)
        o2 = o2[:, c]  # slot r[i] of frame 1 <- slot c[i] of frame 2
        O = o1 @ o2.T
        for _ in range(n_iter):
            Cm = torch.softmax(-torch.cdist(p1 + f, p2) / tau, dim=1) * O
            Cm = Cm / Cm.sum(1, keepdim=True).clamp(min=1e-10)
            target = Cm @ p2  # p1 + m_i with m_i = sum_j C_ij (p2_j - p1_i)
            f = torch.zeros_like(p1)
            for k in range(K):
                R, t = t_kabsch(p1, target, o1[:, k])
                f = f + o1[:, k:k + 1] * (p1 @ R.T + t - p1)
        return f

    b = 0
    T = [torch.tensor(a[b], dtype=torch.float64) for a in (pc1, pc2, flow0, mask1, mask2)]
    t_flow = t_oa_icp(*T, n_iter=N_ITER, tau=TAU).numpy()
    checks["OA-ICP flow"] = np.abs(t_flow - oa_flow[b]).max()

    Wm = np.random.default_rng(2).standard_normal((1, pc2.shape[1], K))
    g_ours = grad(lambda m: np.sum(Wm * icp.interpolate_mask_by_flow(pc1[:1], pc2[:1], m, flow0[:1])))(
        mask1[:1].astype(np.float64))
    tm = torch.tensor(mask1[0], dtype=torch.float64, requires_grad=True)
    nn_idx = torch.cdist(T[1], T[0] + T[2]).argmin(1)
    (torch.tensor(Wm[0]) * tm[nn_idx]).sum().backward()
    checks["interpolate_mask_by_flow grad"] = np.abs(tm.grad.numpy() - g_ours[0]).max()
    for k, v in checks.items():
        print(f"live torch, max abs difference of {k:30s}: {v:.1e}")

# %%
GOLDEN = paths.tiny_data() / "golden" / "official"
manifest = gformat.load_manifest(GOLDEN)
rows = []
for case in manifest["cases"]:
    if case["op"] in {"object_aware_icp", "weighted_kabsch", "interpolate_mask_by_flow"}:
        rows += gcheck.check_case(case, gformat.load_case(GOLDEN, case))
for r in rows:
    print(f"{r.case:30s} {r.key:26s} max abs err {r.max_abs:9.2e}  {'PASS' if r.ok else 'FAIL'}")

# %%
assert len(rows) >= 10 and all(r.ok for r in rows), [r for r in rows if not r.ok]
assert res["object-aware ICP"]["EPE3D"] < 0.8 * res["weighted Kabsch"]["EPE3D"]  # ICP corrects the bias
assert res["weighted Kabsch"]["EPE3D"] < res["initial"]["EPE3D"]  # Kabsch removes the noise only
assert curve[-1] <= curve[1]
if HAVE_TORCH:
    assert checks["OA-ICP flow"] < 1e-4 and checks["interpolate_mask_by_flow grad"] < 1e-12, checks
print("all checks passed")
