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
# # 7 · Self-supervised scene flow
#
# OGC learns its masks from scene flow that nobody labelled: "we feed [the two frames] into the
# auxiliary self-supervised scene flow network, obtaining satisfactory motion vectors for every
# point in the first point cloud frame, denoted as $\boldsymbol{M}^t \in \mathbb{R}^{N\times 3}$"
# (Section 3.1). The paper uses FlowStep3D, trained with its own self-supervised objective: a
# two-sided Chamfer distance between the warped frame $\boldsymbol{P}^t + \boldsymbol{M}^t$ and
# $\boldsymbol{P}^{t+1}$, plus a smoothness term on the flow (official weights 0.75 and 0.25):
#
# $$
# \ell_{chamfer} = \frac{1}{N}\sum_{i} \min_{j} \big\| p_i + m_i - q_j \big\|_2
# + \frac{1}{M}\sum_{j} \min_{i} \big\| q_j - (p_i + m_i) \big\|_2,
# \qquad
# \ell_{smooth} = \frac{1}{NH}\sum_{i}\sum_{h} \big\| m_i - m_{i,h} \big\|_1 ,
# $$
#
# $\ell_{flow} = 0.75\,\ell_{chamfer} + 0.25\,\ell_{smooth}$ (the smoothness uses kNN $k=4$,
# $r=0.05$ with weight 3 and ball query $k=8$, $r=0.1$ with weight 1). In words: move the first
# frame so that it lies on the second, and let neighbouring points move alike.
#
# **Where ogc-ref differs.** FlowStep3D is a recurrent network far too big to train on a CPU.
# `ogc_ref.flow.estimate` instead fits the structure the data has — a few rigid parts — by
# multi-motion point-to-plane ICP, with no labels and no training (see its docstring). This
# notebook shows why: minimising the objective above directly, per pair, snaps points to the
# nearest *samples* of the next frame (the frames are sampled independently) and lands
# barely better than no flow at all.

# %%
import matplotlib.pyplot as plt
import numpy as np
from autograd import value_and_grad

from ogc_ref import flow, losses, paths
from ogc_ref.data import open_dataset
from ogc_ref.golden import check as gcheck
from ogc_ref.golden import format as gformat
from ogc_ref.metrics import eval_flow
from ogc_ref.viz import notebook_setup

# %% tags=["parameters"]
FAST, HAVE_TORCH = notebook_setup(torch_threads=2)  # OGC_REF_FAST, OGC_REF_NO_TORCH
N_PAIRS = 2 if FAST else 8  # pairs to estimate
GD_STEPS = 60 if FAST else 200  # gradient steps on the self-supervised objective
PRESET = "fast" if FAST else "default"  # ogc_ref.flow preset
if HAVE_TORCH:
    import torch

# %% [markdown]
# ## The objective on one pair
#
# The objective at zero flow, at the ground-truth flow, and along plain gradient descent on a
# free per-point flow (Adam-like normalised steps, from zero).

# %%
ds = open_dataset("sapien_tiny")
pairs = ds.pairs("val", flow="gt")
pair = pairs[0]
P1, P2, GT = pair["pc1"][None], pair["pc2"][None], pair["flow1"][None]


def objective(f):
    return 0.75 * losses.chamfer_loss(P1, P2, f) + 0.25 * losses.flow_smooth_loss(P1, f)


vg = value_and_grad(objective)
f = np.zeros_like(P1)
m, v = np.zeros_like(f), np.zeros_like(f)
hist_loss, hist_epe = [], []
for step in range(1, GD_STEPS + 1):  # Adam, lr 2e-3
    loss, g = vg(f)
    m, v = 0.9 * m + 0.1 * g, 0.999 * v + 0.001 * g * g
    f = f - 2e-3 * (m / (1 - 0.9**step)) / (np.sqrt(v / (1 - 0.999**step)) + 1e-8)
    hist_loss.append(float(loss))
    hist_epe.append(eval_flow(GT, f)["EPE3D"])
gd_flow = f
est = flow.estimate(pair["pc1"], pair["pc2"], preset=PRESET)[None]
table = {
    "zero flow": np.zeros_like(GT), "ground truth": GT, "gradient descent on l_flow": gd_flow,
    f"ogc_ref.flow.estimate ({PRESET})": est,
}
print(f"{'':34s} {'l_flow':>7s} {'EPE3D':>7s} {'AccS %':>7s}")
for k, fl in table.items():
    e = eval_flow(GT, fl)
    print(f"{k:34s} {float(objective(fl)):7.4f} {e['EPE3D']:7.4f} {100 * e['AccS']:7.1f}")

fig, axes = plt.subplots(1, 2, figsize=(10, 3.2))
axes[0].plot(hist_loss)
axes[0].axhline(float(objective(GT)), color="C2", ls="--", label="at the ground truth")
axes[0].set_title("objective along gradient descent")
axes[0].legend()
axes[1].plot(hist_epe, label="gradient descent")
axes[1].axhline(eval_flow(GT, est)["EPE3D"], color="C3", ls="--", label="flow.estimate")
axes[1].axhline(eval_flow(GT, 0 * GT)["EPE3D"], color="0.5", ls=":", label="zero flow")
axes[1].set_title("EPE3D")
axes[1].legend()
plt.show()

# %% [markdown]
# The objective goes *below* its value at the ground truth: with independently sampled
# frames, the true flow does not put points exactly on samples of the next frame, and snapping
# to them is cheaper. That is the weakness FlowStep3D's network (a prior learnt over many
# pairs) and the piecewise-rigid estimator (a prior by construction) avoid.
#
# ## The estimator on a few pairs
#
# Frame 1 coloured by the end-point error of `flow.estimate` (clipped at 0.05), and the EPE
# of the estimate against zero flow on `N_PAIRS` validation pairs. Honest caveat: the estimator
# is far from FlowStep3D's quality, and it can pick a wrong motion for a whole part — with the
# `fast` preset (the fast setting) some pairs end worse than zero flow (`docs/flow.md` and
# `docs/train.md` have its numbers on the whole set).

# %%
rows_epe = []
for p in [pairs[i] for i in range(N_PAIRS)]:
    e = flow.estimate(p["pc1"], p["pc2"], preset=PRESET)
    rows_epe.append((eval_flow(p["flow1"][None], e[None])["EPE3D"],
                     eval_flow(p["flow1"][None], 0 * e[None])["EPE3D"]))
rows_epe = np.array(rows_epe)
print("EPE3D estimate:", np.round(rows_epe[:, 0], 4), " zero flow:", np.round(rows_epe[:, 1], 4))
err = np.linalg.norm(est[0] - GT[0], axis=-1)
fig = plt.figure(figsize=(11, 3.8))
ax = fig.add_subplot(1, 2, 1, projection="3d")
ax.scatter(P1[0, :, 0], P1[0, :, 2], P1[0, :, 1], c=np.minimum(err, 0.05), cmap="magma_r", vmin=0, vmax=0.05,
           s=5)
ax.set_title(f"end-point error of flow.estimate, mean {err.mean():.4f}")
ax = fig.add_subplot(1, 2, 2)
ax.bar(np.arange(N_PAIRS) - 0.2, rows_epe[:, 1], 0.4, label="zero flow", color="0.6")
ax.bar(np.arange(N_PAIRS) + 0.2, rows_epe[:, 0], 0.4, label="flow.estimate", color="C3")
ax.set_xlabel("validation pair")
ax.set_ylabel("EPE3D")
ax.legend()
plt.show()

# %% [markdown]
# ## Both directions from one solution
#
# A view pair needs two flows (frame 1 -> 2 and frame 2 -> 1; the official `flow_preds` rows
# `[i, j]` and `[j, i]`). The estimator labels *both* frames with the same rigid motions, so
# `flow.estimate_pair` returns both: frame 1's points follow their label's motion $T_k$,
# frame 2's points its inverse $T_k^{-1}$. With `both_ways` (default and `fast`) the pair is
# solved from each frame and the solution with the lower two-frame energy is kept (the two
# solves start from different seed regions and fail on different pairs; `docs/flow.md`).
# Below: the backward flow of the same validation pairs, from one solve and from both.

# %%
rows_pair = []
for p in [pairs[i] for i in range(N_PAIRS)]:
    one = flow.estimate_pair(p["pc1"], p["pc2"], preset=PRESET, both_ways=False)
    two = flow.estimate_pair(p["pc1"], p["pc2"], preset=PRESET)
    rows_pair.append([eval_flow(p["flow2"][None], f[1][None])["EPE3D"] for f in (one, two)]
                     + [eval_flow(p["flow2"][None], 0 * p["flow2"][None])["EPE3D"]])
rows_pair = np.array(rows_pair)
print("backward EPE3D, one way / both ways / zero flow (mean):", np.round(rows_pair.mean(0), 4))
f12, f21 = flow.estimate_pair(pair["pc1"], pair["pc2"], preset=PRESET)

# %% [markdown]
# ## The base over an object's four views
#
# Registering the base (the part that moves only with the camera) between two independently
# sampled views is biased by a few millimetres: the plates are about one point spacing thick, so
# every point has matches on both faces. Two things reduce it. A small Huber scale in the ICP
# (`huber` 0.003, and 0.001 for a last re-fit of the base, `base_huber`) lets the same-face
# majority win. And the biases of different view pairs are partly independent: with 4 views there
# are 6 view pairs for 3 unknown relative motions. `flow.estimate_views` solves the chain 0-1,
# 1-2, 2-3, registers the base also for 0-2, 1-3 and 0-3 (starting from the chained motion), and
# `posegraph.average_poses` finds the 4 base poses that agree best with all 6 motions (a pose
# graph: Gauss-Newton on the residual rotation vectors and translations, rotations weighted by the
# object's radius). `estimate_dataset` does this for every object.
#
# Below: one validation object, the EPE3D on its base points for each chain pair, pair by pair
# and averaged over the views.

# %%
obj = [pairs[q] for q in range(3)]  # object 0's view pairs [0,1], [1,2], [2,3]
assert [list(map(int, o["view_sel"])) for o in obj] == [[0, 1], [1, 2], [2, 3]]
pcs = [obj[0]["pc1"], obj[1]["pc1"], obj[2]["pc1"], obj[2]["pc2"]]
chain = [(0, 1), (1, 2), (2, 3)]
base_epe = []
for mv in (False, True):
    fl = flow.estimate_views(pcs, chain, preset=PRESET, base_huber=0.001, multiview=mv)
    base_epe.append([np.linalg.norm((fl[ij] - o["flow1"])[o["segm1"] == 0], axis=1).mean()
                     for ij, o in zip(chain, obj)])
base_epe = np.array(base_epe)
print("base EPE3D of pairs 0-1, 1-2, 2-3: pair by pair", np.round(base_epe[0], 4),
      " averaged over the views", np.round(base_epe[1], 4))

# %% [markdown]
# ## Verification
#
# **Live PyTorch**: $\ell_{chamfer}$ and $\ell_{smooth}$ written in torch from the equations above
# (`torch.cdist` nearest neighbours both ways; kNN within $r$ with far neighbours replaced by
# the nearest, and the ball query's first-in-index-order neighbourhood), value and gradient
# wrt the flow (and both clouds for the Chamfer term) against `autograd.grad` of
# `ogc_ref.losses`.
#
# **Golden**: the official `ChamferLoss`, flow `SmoothLoss` and `UnsupervisedFlowStep3DLoss`
# cases through `ogc_ref.golden`.

# %%
checks = {}
if HAVE_TORCH:
    rng = np.random.default_rng(0)
    F0 = (GT + rng.normal(0, 0.01, GT.shape)).astype(np.float64)
    A, B = P1.astype(np.float64), P2.astype(np.float64)

    def t_chamfer(p1, p2, fl):
        w = p1 + fl
        d12 = torch.linalg.norm(w - p2[torch.cdist(w, p2).argmin(1)], dim=-1)
        d21 = torch.linalg.norm(p2 - w[torch.cdist(p2, w).argmin(1)], dim=-1)
        return (d12 + d21).mean()

    def t_flow_smooth(p, fl):
        d = torch.cdist(p, p)
        dk, knn = torch.topk(d, 4, largest=False)
        knn = torch.where(dk > 0.05, knn[:, :1], knn)
        ball = []
        for i in range(len(p)):
            hits = torch.nonzero(d[i] ** 2 < 0.1**2)[:, 0][:8]
            ball.append(torch.cat([hits, hits[:1].repeat(8 - len(hits))]))
        ball = torch.stack(ball)
        l_knn = (fl[:, None] - fl[knn]).abs().sum(-1).mean()
        l_ball = (fl[:, None] - fl[ball]).abs().sum(-1).mean()
        return 3.0 * l_knn + 1.0 * l_ball

    tp1, tp2, tf = (torch.tensor(a[0], requires_grad=True) for a in (A, B, F0))
    val = t_chamfer(tp1, tp2, tf)
    val.backward()
    ours_val, ours_g = value_and_grad(lambda a, b, c: losses.chamfer_loss(a, b, c), (0, 1, 2))(A, B, F0)
    checks["chamfer"] = abs(val.item() - float(ours_val))
    for name, tg, og in zip(["d/dpc1", "d/dpc2", "d/dflow"], (tp1, tp2, tf), ours_g):
        checks[f"chamfer {name}"] = np.abs(tg.grad.numpy() - og[0]).max()
    tf = torch.tensor(F0[0], requires_grad=True)
    val = t_flow_smooth(torch.tensor(A[0]), tf)
    val.backward()
    ours_val, ours_g = value_and_grad(lambda c: losses.flow_smooth_loss(A, c))(F0)
    checks["flow smooth"] = abs(val.item() - float(ours_val))
    checks["flow smooth d/dflow"] = np.abs(tf.grad.numpy() - ours_g[0]).max()
    for k, v in checks.items():
        print(f"live torch, max abs difference of {k:20s}: {v:.1e}")

# %%
GOLDEN = paths.tiny_data() / "golden" / "official"
manifest = gformat.load_manifest(GOLDEN)
rows = []
for case in manifest["cases"]:
    if case["op"] in {"flow_chamfer_loss", "flow_smooth_loss", "flowstep3d_unsup_loss"}:
        rows += gcheck.check_case(case, gformat.load_case(GOLDEN, case))
for r in rows:
    print(f"{r.case:24s} {r.key:30s} max abs err {r.max_abs:9.2e}  {'PASS' if r.ok else 'FAIL'}")

# %%
assert len(rows) >= 10 and all(r.ok for r in rows), [r for r in rows if not r.ok]
assert hist_loss[-1] < float(objective(GT))  # the objective prefers snapping to samples
assert eval_flow(GT, est)["EPE3D"] < eval_flow(GT, 0 * GT)["EPE3D"]  # the estimate beats no flow
np.testing.assert_array_equal(f12, est[0])  # estimate_pair's forward flow is estimate's
assert (rows_pair[:, 1] < rows_pair[:, 2]).mean() >= 0.5  # both ways: most backward flows beat zero
assert base_epe[1].mean() < base_epe[0].mean()  # averaging over the views lowers the base error
if HAVE_TORCH:
    assert all(v < 1e-9 for v in checks.values()), checks
print("all checks passed")
