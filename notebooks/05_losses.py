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
# # 3 · The three geometry-consistency losses
#
# OGC never sees a label. It learns masks $\boldsymbol{O} \in \mathbb{R}^{N\times K}$ (soft, each row
# sums to 1) from three losses (paper Section 3.2), combined as
# $\ell_{seg} = \ell_{dynamic} + \ell_{smooth} + \ell_{invariant}$ (with weights 10, 0.1, 0.1 in
# the official SAPIEN config). This notebook evaluates each loss on hand-made masks whose
# quality we know — the true parts, a mask that **merges** two parts, one that **fragments** a
# part — to see what each term rewards, then checks values and gradients against PyTorch.

# %%
import matplotlib.pyplot as plt
import numpy as np
from autograd import grad
from scipy.optimize import linear_sum_assignment

from ogc_ref import losses, paths
from ogc_ref.data import open_dataset
from ogc_ref.golden import check as gcheck
from ogc_ref.golden import format as gformat
from ogc_ref.viz import notebook_setup

# %% tags=["parameters"]
FAST, HAVE_TORCH = notebook_setup(torch_threads=2)  # OGC_REF_FAST, OGC_REF_NO_TORCH
K = 8  # object slots
if HAVE_TORCH:
    import torch

# %% [markdown]
# ## A pair and four hand-made masks
#
# A SAPIEN-like object with three parts and its ground-truth flow. The masks, all with $K = 8$
# slots, slightly soft ($0.995$ on the chosen slot, the rest spread):
# * **true**: one slot per part;
# * **merged**: two moving parts share one slot;
# * **fragmented**: the largest part is cut in two by a plane, two slots;
# * **one slot**: everything in slot 0.

# %%
ds = open_dataset("sapien_tiny")
pairs = ds.pairs("train", flow="gt")
pair = pairs[8]  # object 2, views (2, 3): three parts, a clear articulation
pc, flow, segm = pair["pc1"], pair["flow1"], pair["segm1"]


def soft(labels, k=K, p=0.995):
    m = np.full((len(labels), k), (1 - p) / (k - 1), np.float32)
    m[np.arange(len(labels)), labels] = p
    return m[None]


big = np.bincount(segm).argmax()
x = pc[segm == big] - pc[segm == big].mean(0)
axis = np.linalg.svd(x, full_matrices=False)[2][0]
frag = segm.copy()
frag[(segm == big) & ((pc - pc[segm == big].mean(0)) @ axis > 0)] = segm.max() + 1
moving = [p for p in np.unique(segm) if p != big][:2]
merged = np.where(segm == moving[1], moving[0], segm)
LABELS = {"true": segm, "merged": merged, "fragmented": frag, "one slot": np.zeros_like(segm)}
MASKS = {k: soft(v) for k, v in LABELS.items()}


def scatter3(ax, p, **kw):
    ax.scatter(p[:, 0], p[:, 2], p[:, 1], **kw)
    ax.set_xticks([])
    ax.set_yticks([])
    ax.set_zticks([])


fig = plt.figure(figsize=(13, 3.4))
for i, (name, lab) in enumerate(LABELS.items()):
    ax = fig.add_subplot(1, 4, i + 1, projection="3d")
    scatter3(ax, pc, c=lab, cmap="tab10", vmin=0, vmax=9, s=4)
    ax.set_title(name)
plt.show()

# %% [markdown]
# ## (1) Dynamic rigid loss, eq. 1
#
# $$
# \ell_{dynamic} = \frac{1}{N} \Big\| \Big(\sum_{k=1}^K \boldsymbol{o}_k^t * (\boldsymbol{T}_k \circ
# \boldsymbol{p}^t) \Big) - (\boldsymbol{p}^t + \boldsymbol{m}^t) \Big\|_2
# $$
#
# Fit one rigid motion $\boldsymbol{T}_k$ per slot (weighted Kabsch, notebook 2), move every
# point by the mask-weighted blend of the slots' motions, and measure how far that lands from
# where the flow says the point goes. "If one inferred object mask happens to include two sets
# of points with two different moving directions, the transformed point cloud can be only in
# favor of one moving direction, thereby resulting in higher errors." A fragmented part is
# *not* penalised: each fragment still moves rigidly. (As in the official code, the per-slot
# transformed points are constants for the gradient, and the norm is per point, then averaged.)
#
# ## (2) Smoothness, eq. 2
#
# $$
# \ell_{smooth} = \frac{1}{N} \sum_{n=1}^N \Big( \frac{1}{H}\sum_{h=1}^H
# d( \boldsymbol{o}_{p_n}, \boldsymbol{o}_{p_n^h} ) \Big)
# $$
#
# Neighbouring points should share their mask: the $L_1$ distance between a point's mask row
# and its $H$ neighbours' (kNN, $k=8$, $r=0.1$, weight 3, plus ball query, 16 points in
# $r=0.2$, weight 1). A cut through a part costs along the cut. Merging costs nothing.
#
# ## (3) Invariance, eq. 3
#
# $$
# \ell_{invariant} = \frac{1}{N}\sum_{n=1}^{N}\hat{d}\big(\boldsymbol{\hat{o}}_{v1}^{n},
# \boldsymbol{\hat{o}}_{v2}^{n} \big)
# $$
#
# Two augmented views of the same cloud should get the same masks, up to the order of the
# slots (matched by the Hungarian algorithm on IoU): $L_2$ between the matched mask rows,
# both directions. Below, view 1 always gets the true masks and view 2 gets the mask under
# test with its slots shuffled — the shuffle alone costs nothing.

# %%
perm = np.random.default_rng(0).permutation(K)
table = {}
for name, m in MASKS.items():
    table[name] = {
        "dynamic": float(losses.dynamic_loss(pc[None], m, flow[None])),
        "smooth": float(losses.smooth_loss(pc[None], m)),
        "invariance": float(losses.invariance_loss(MASKS["true"], m[..., perm])),
    }
print(f"{'mask':12s} {'dynamic':>9s} {'smooth':>9s} {'invariance':>11s}")
for name, row in table.items():
    print(f"{name:12s} {row['dynamic']:9.4f} {row['smooth']:9.4f} {row['invariance']:11.4f}")

fig, axes = plt.subplots(1, 3, figsize=(12, 3))
for ax, term in zip(axes, ["dynamic", "smooth", "invariance"]):
    ax.bar(list(table), [table[n][term] for n in table], color=["C2", "C3", "C1", "C7"])
    ax.set_title(term)
    ax.tick_params(axis="x", labelsize=8)
plt.tight_layout()
plt.show()

# %% [markdown]
# ## The effect of each weight
#
# $\ell = w_{dyn}\,\ell_{dynamic} + w_{smooth}\,\ell_{smooth}$ for each mask, as $w_{smooth}$
# grows ($w_{dyn} = 10$). Without smoothness the fragmented mask is (almost) as good as the
# truth — over-segmentation is free; with too much smoothness "one slot" wins — everything
# collapses into one object. The weight has to sit in the window between, which depends on
# how much the parts move relative to each other (the printout gives it for this pair); the
# official 0.1 is inside it here. That is also why the official schedule switches the
# smoothness on only after the first 1000 samples: the masks must first follow the motion.
# The invariance weight does not change which *single* mask is best here — its job is to
# make the network's masks agree across augmented views (notebook 8 trains and verifies the
# full objective). Note that "one slot" is also perfectly invariant: only the dynamic loss
# argues against collapsing everything into one object.

# %%
w_smooth = np.logspace(-3, 2, 60)
plt.figure(figsize=(6, 3.6))
best = []
for name, row in table.items():
    total = 10.0 * row["dynamic"] + w_smooth * row["smooth"]
    plt.loglog(w_smooth, total, label=name)
totals = np.array([[10.0 * r["dynamic"] + w * r["smooth"] for r in table.values()] for w in w_smooth])
winner = [list(table)[i] for i in totals.argmin(1)]
plt.axvline(0.1, color="k", ls=":", lw=1)
plt.xlabel(r"$w_{smooth}$")
plt.ylabel("weighted loss")
plt.legend(fontsize=8)
plt.show()
inside = w_smooth[np.array(winner) == "true"]
print(f"the true mask has the lowest loss for w_smooth in [{inside.min():.3f}, {inside.max():.3f}]")
for w in (0.0, 0.1, 100.0):
    tot = {n: 10.0 * r["dynamic"] + w * r["smooth"] for n, r in table.items()}
    print(f"w_smooth = {w:6.1f}: lowest loss -> {min(tot, key=tot.get)}")

# %% [markdown]
# The full official objective, `losses.ogc_unsup_loss`, on the two frames of the pair (the
# true masks of both frames; with two frames there is no invariance term, which needs two
# augmented views):

# %%
m1, m2 = soft(pair["segm1"]), soft(pair["segm2"])
loss, terms = losses.ogc_unsup_loss([pc[None], pair["pc2"][None]], [m1, m2],
                                    [flow[None], pair["flow2"][None]], it=None)
print({k: round(v, 4) for k, v in terms.items()})

# %% [markdown]
# ## Verification
#
# **Live PyTorch**: the three losses written in torch from the equations above — per-slot
# weighted Kabsch with `torch.linalg.svd`, the detached blend and the per-point $L_2$; the kNN
# (within $r$) and ball-query neighbourhoods and the $L_1$ over slots; the Hungarian IoU match
# and the $L_2$ both ways — on random soft masks, values and gradients (wrt the mask, and the
# flow for eq. 1) against `autograd.grad` of ogc_ref.
#
# **Golden**: the recorded official cases of the dynamic, smoothness (kNN, ball-query, both
# configs) and invariance losses. (The total-loss cases `ogc_unsup_loss_*` are checked by
# `tests/test_golden.py`; two of their gradient rows miss by 3e-7 at one point because of the
# official float32 SVD, see `docs/losses.md`.)

# %%
rng = np.random.default_rng(1)
logits = rng.standard_normal((1, len(pc), K))
M = np.exp(logits) / np.exp(logits).sum(-1, keepdims=True)
M2 = M[..., perm] * rng.uniform(0.8, 1.2, M.shape)
M2 /= M2.sum(-1, keepdims=True)
P, F = pc[None].astype(np.float64), flow[None].astype(np.float64)
ours = {
    "dynamic": float(losses.dynamic_loss(P, M, F)),
    "smooth": float(losses.smooth_loss(P, M)),
    "invariance": float(losses.invariance_loss(M, M2)),
}
g_ours = {
    "dynamic d/dmask": grad(lambda m: losses.dynamic_loss(P, m, F))(M),
    "dynamic d/dflow": grad(lambda f: losses.dynamic_loss(P, M, f))(F),
    "smooth d/dmask": grad(lambda m: losses.smooth_loss(P, m))(M),
    "invariance d/dmask1": grad(lambda m: losses.invariance_loss(m, M2))(M),
}

checks = {}
if HAVE_TORCH:
    def t_dynamic(p, m, f):
        fits = []
        for k in range(m.shape[1]):  # one weighted Kabsch per slot
            w = m[:, k].detach()
            mu1 = (w[:, None] * p).sum(0) / w.sum()
            mu2 = (w[:, None] * (p + f)).sum(0) / w.sum()
            U, s, Vh = torch.linalg.svd((p - mu1).T @ (w[:, None] * (p + f - mu2)).detach())
            d = torch.sign(torch.det(Vh.T @ U.T))
            R = Vh.T @ torch.diag(torch.stack([torch.ones_like(d), torch.ones_like(d), d])) @ U.T
            fits.append((p @ R.T + (mu2 - R @ mu1)).detach())  # T_k o p, a constant
        blend = (m[:, :, None] * torch.stack(fits, 1)).sum(1)
        return torch.linalg.norm(blend - (p + f), dim=-1).mean()

    def t_neighbours(p):
        d = torch.cdist(p, p)
        dk, knn = torch.topk(d, 8, largest=False)
        knn = torch.where(dk > 0.1, knn[:, :1], knn)  # beyond r -> the nearest (itself)
        ball = []
        for i in range(len(p)):  # first 16 in index order with d^2 < r^2, padded with the first
            hits = torch.nonzero(d[i] ** 2 < 0.2**2)[:, 0][:16]
            ball.append(torch.cat([hits, hits[:1].repeat(16 - len(hits))]))
        return knn, torch.stack(ball)

    def t_smooth(p, m):
        knn, ball = t_neighbours(p)
        l_knn = (m[:, None, :] - m[knn]).abs().sum(-1).mean()
        l_ball = (m[:, None, :] - m[ball]).abs().sum(-1).mean()
        return 3.0 * l_knn + 1.0 * l_ball

    def t_invariance(m1, m2):
        def perm_to(a, b):  # P[i, j] = 1 matches slot i of a to slot j of b (max IoU)
            ha = torch.nn.functional.one_hot(a.argmax(-1), a.shape[1]).double()
            hb = torch.nn.functional.one_hot(b.argmax(-1), b.shape[1]).double()
            inter = ha.T @ hb
            iou = inter / (ha.sum(0)[:, None] + hb.sum(0)[None] - inter).clamp(min=1e-10)
            r, c = linear_sum_assignment(iou.numpy(), maximize=True)
            Pm = torch.zeros_like(iou)
            Pm[r, c] = 1
            return Pm

        t12 = (m2 @ perm_to(m1, m2).T).detach()  # view 2 reordered into view 1's slots
        t21 = (m1 @ perm_to(m2, m1).T).detach()
        return torch.linalg.norm(m1 - t12, dim=-1).mean() + torch.linalg.norm(m2 - t21, dim=-1).mean()

    tp, tf = torch.tensor(P[0]), torch.tensor(F[0], requires_grad=True)
    tm = torch.tensor(M[0], requires_grad=True)
    val = t_dynamic(tp, tm, tf)
    val.backward()
    checks["dynamic"] = abs(val.item() - ours["dynamic"])
    checks["dynamic d/dmask"] = np.abs(tm.grad.numpy() - g_ours["dynamic d/dmask"][0]).max()
    checks["dynamic d/dflow"] = np.abs(tf.grad.numpy() - g_ours["dynamic d/dflow"][0]).max()
    tm = torch.tensor(M[0], requires_grad=True)
    val = t_smooth(tp, tm)
    val.backward()
    checks["smooth"] = abs(val.item() - ours["smooth"])
    checks["smooth d/dmask"] = np.abs(tm.grad.numpy() - g_ours["smooth d/dmask"][0]).max()
    tm = torch.tensor(M[0], requires_grad=True)
    val = t_invariance(tm, torch.tensor(M2[0]))
    val.backward()
    checks["invariance"] = abs(val.item() - ours["invariance"])
    checks["invariance d/dmask1"] = np.abs(tm.grad.numpy() - g_ours["invariance d/dmask1"][0]).max()
    for k, v in checks.items():
        print(f"live torch, max abs difference of {k:20s}: {v:.1e}")

# %%
GOLDEN = paths.tiny_data() / "golden" / "official"
manifest = gformat.load_manifest(GOLDEN)
rows = []
for case in manifest["cases"]:
    if case["op"] in {"dynamic_loss", "smooth_loss", "knn_loss", "ballq_loss", "invariance_loss"}:
        rows += gcheck.check_case(case, gformat.load_case(GOLDEN, case))
for r in rows:
    print(f"{r.case:30s} {r.key:28s} max abs err {r.max_abs:9.2e}  {'PASS' if r.ok else 'FAIL'}")

# %%
assert len(rows) >= 30 and all(r.ok for r in rows), [r for r in rows if not r.ok]
t = table
assert t["true"]["dynamic"] < 0.5 * t["merged"]["dynamic"]  # eq. 1 punishes merging two motions
assert t["fragmented"]["dynamic"] < 0.5 * t["merged"]["dynamic"]  # ... but not fragmenting a rigid part
assert t["fragmented"]["smooth"] > t["true"]["smooth"] >= t["merged"]["smooth"]  # eq. 2 punishes cuts
assert t["true"]["invariance"] < 1e-6 < t["fragmented"]["invariance"]  # slot order is free
assert winner[0] in ("true", "fragmented") and winner[-1] == "one slot"
assert inside.min() <= 0.1 <= inside.max()  # the official weight lies in the window
if HAVE_TORCH:
    assert all(v < 1e-9 for v in checks.values()), checks
print("all checks passed")
