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
# # 4 · The segmentation network
#
# "Given a single point cloud $\boldsymbol{P}^t$ with $N$ points as input, the object segmentation
# network extracts per-point features and directly reasons a set of object masks, denoted as
# $\boldsymbol{O}^t\in \mathbb{R}^{N\times K}$ ... we firstly adopt PointNet++ to extract the
# per-point local features. Then we employ Transformer decoders to attend to the point features
# and yield all object masks in parallel." (Section 3.1). Appendix A.1: "we obtain each (soft)
# binary mask $\boldsymbol{O}^t_k$ via a dot product between the $k^{th}$ object embedding and
# per-point embeddings. For each point, a softmax activation function is applied":
#
# $$
# \boldsymbol{O}_{nk} = \frac{\exp\big(\langle \hat e_n, \hat s_k\rangle / T\big)}{\sum_{k'}
# \exp\big(\langle \hat e_n, \hat s_{k'}\rangle / T\big)},\qquad
# \hat e_n = \frac{e_n}{\|e_n\|},\ \hat s_k = \frac{s_k}{\|s_k\|},\ T = 0.05
# $$
#
# with $e_n$ the per-point embedding (PointNet++ FP output) and $s_k$ the $k$-th object
# embedding (Transformer decoder + MLP). This notebook traces the shapes through every stage of
# `ogc_ref.segnet`, then shows the masks of an untrained and of a briefly trained network.

# %%
import dataclasses

import matplotlib.pyplot as plt
import numpy as np
from autograd import grad
from threadpoolctl import threadpool_limits

from ogc_ref import config, inference, nn, paths, segnet, train
from ogc_ref.data import open_dataset
from ogc_ref.golden import check as gcheck
from ogc_ref.golden import format as gformat
from ogc_ref.viz import notebook_setup

# %% tags=["parameters"]
FAST, HAVE_TORCH = notebook_setup(torch_threads=1)  # OGC_REF_FAST, OGC_REF_NO_TORCH
N_OBJECTS = 2 if FAST else 6  # training objects (3 view pairs each) for the brief training
EPOCHS = 8 if FAST else 25
threadpool_limits(1)  # one BLAS thread: faster for these thin matmuls on 2 cores (docs/train.md)
if HAVE_TORCH:
    import torch

# %% [markdown]
# ## Shapes through every stage
#
# The paper's SAPIEN network (`segnet.CONFIGS["sapien"]`): two set-abstraction (SA) levels
# (256 centres with two grouping scales, then 128 centres), two feature-propagation (FP) levels
# back to all 512 points, a 2-layer Transformer decoder with $K = 8$ learnt queries reading the
# last SA level's features, an MLP on the object embeddings, and the cosine-softmax above.
# `apply(..., return_intermediates=True)` returns every stage.

# %%
ds = open_dataset("sapien_tiny")
frame = ds.frames("test")[0]
cfg = segnet.CONFIGS["sapien"]
params = segnet.init(np.random.default_rng(0), cfg)
n_par = sum(v.size for v in params.values())
mask, inter = segnet.apply(params, frame["pc"][None], cfg, return_intermediates=True)
print(f"parameters: {n_par:,}   input: {frame['pc'][None].shape}   output mask: {mask.shape}")
for k, v in inter.items():
    if not k.endswith(("fps_idx",)) and "group_idx" not in k:
        print(f"  {k:40s} {tuple(np.shape(v))}")
print("rows sum to 1:", np.allclose(mask.sum(-1), 1, atol=1e-5))

# %% [markdown]
# ## Untrained vs briefly trained
#
# Training is the subject of notebook 8; here a smaller network (`"lite"`: half the widths, one
# decoder layer, $E = 64$) is fitted for a few epochs on the ground-truth flow of a few objects
# with the OGC losses (dynamic + smoothness, official weights), and evaluated on the same
# objects' frames — enough to see the masks go from noise to parts.

# %%
tr_cfg = dataclasses.replace(
    config.preset("tiny").train, epochs=EPOCHS, batch_size=4, lr=3e-3, n_points=128, start_steps=[0, 24, 0],
    weights=[10.0, 0.1, 0.1], knn_radius=0.1, ball_q_radius=0.2,  # the official smoothness loss
)
pairs = list(ds.pairs("train", flow="gt", max_objects=N_OBJECTS))
frames = [{"pc": p["pc1"], "segm": p["segm1"]} for p in pairs]
net_cfg = config.net_config(tr_cfg)
untrained = segnet.init(np.random.default_rng(tr_cfg.seed), net_cfg)
res = train.train_model(pairs, None, tr_cfg, invariance=False, show_progress=False)
scores = {
    "untrained": inference.evaluate_model(untrained, net_cfg, frames, n_points=tr_cfg.n_points),
    "trained": inference.evaluate_model(res.params, res.net_cfg, frames, n_points=tr_cfg.n_points),
}
hist = [h["train_loss"] for h in res.history]
print(f"{len(pairs)} pairs, {EPOCHS} epochs, {res.seconds:.1f} s; train loss {hist[0]:.3f} -> {hist[-1]:.3f}")
for k, v in scores.items():
    print(f"{k:10s} F1 {v['F1']:5.1f}  mIoU {v['mIoU']:5.1f}  RI {v['RI']:5.1f}")

show = frames[0]
m_un = inference.segment(untrained, net_cfg, show["pc"][None], n_points=tr_cfg.n_points)[0]
m_tr = inference.segment(res.params, res.net_cfg, show["pc"][None], n_points=tr_cfg.n_points)[0]
fig = plt.figure(figsize=(14, 3.8))
for i, (title, lab) in enumerate([("ground truth", show["segm"]), ("untrained (argmax)", m_un.argmax(-1)),
                                  ("trained (argmax)", m_tr.argmax(-1))]):
    ax = fig.add_subplot(1, 4, i + 1, projection="3d")
    p = show["pc"]
    ax.scatter(p[:, 0], p[:, 2], p[:, 1], c=lab, cmap="tab10", vmin=0, vmax=9, s=4)
    ax.set_xticks([])
    ax.set_yticks([])
    ax.set_zticks([])
    ax.set_title(title)
ax = fig.add_subplot(1, 4, 4)
ax.plot(range(1, EPOCHS + 1), hist, "o-")
ax.set_xlabel("epoch")
ax.set_title("training loss")
plt.show()

# %% [markdown]
# ## Verification
#
# **Live PyTorch**: the network's building blocks against `torch.nn` on the same inputs and
# parameters, values and gradients (wrt input and parameters): the 1×1 convolution + GroupNorm
# (4 groups) + ReLU of every PointNet++ layer, LayerNorm, multi-head attention (8 heads, packed
# q/k/v projection, as `torch.nn.MultiheadAttention`), and the cosine-softmax mask head of
# the equation above.
#
# **Golden**: the whole official `MaskFormer3D` (SAPIEN: forward, every intermediate, the
# gradient of every parameter; OGC-DR: forward and intermediates), through `ogc_ref.golden`.

# %%
checks = {}
if HAVE_TORCH:
    rng = np.random.default_rng(0)
    x = rng.standard_normal((2, 50, 12))
    W, gam, bet = rng.standard_normal((16, 12)), rng.uniform(0.5, 1.5, 16), rng.standard_normal(16) * 0.1
    Wout = rng.standard_normal((2, 50, 16))

    def f_gn(x, W, gam, bet):
        return np.sum(Wout * nn.conv_gn(x, W, gam, bet, groups=4, relu=True))

    g_ours = grad(f_gn, (0, 1, 2, 3))(x, W, gam, bet)
    tx, tW, tg, tb = (torch.tensor(a, requires_grad=True) for a in (x, W, gam, bet))
    F = torch.nn.functional
    y = torch.relu(F.group_norm((tx @ tW.T).transpose(1, 2), 4, tg, tb, eps=1e-5)).transpose(1, 2)
    (torch.tensor(Wout) * y).sum().backward()
    checks["conv+GroupNorm+ReLU value"] = np.abs(y.detach().numpy() - nn.conv_gn(x, W, gam, bet)).max()
    for name, t, g in zip(["x", "W", "gamma", "beta"], (tx, tW, tg, tb), g_ours):
        checks[f"conv+GroupNorm+ReLU d/d{name}"] = np.abs(t.grad.numpy() - g).max()

    E, H = 16, 8
    q_in, kv_in = rng.standard_normal((2, 5, E)), rng.standard_normal((2, 30, E))
    p = {"in_proj_weight": rng.standard_normal((3 * E, E)) * 0.3,
         "in_proj_bias": rng.standard_normal(3 * E) * 0.1,
         "out_proj.weight": rng.standard_normal((E, E)) * 0.3,
         "out_proj.bias": rng.standard_normal(E) * 0.1}
    Wa = rng.standard_normal((2, 5, E))
    def f_att(a, b):
        return np.sum(Wa * nn.multi_head_attention(a, b, b, p, n_head=H))

    g_q, g_kv = grad(f_att, (0, 1))(q_in, kv_in)
    mha = torch.nn.MultiheadAttention(E, H, batch_first=True, dtype=torch.float64)
    with torch.no_grad():
        mha.in_proj_weight.copy_(torch.tensor(p["in_proj_weight"]))
        mha.in_proj_bias.copy_(torch.tensor(p["in_proj_bias"]))
        mha.out_proj.weight.copy_(torch.tensor(p["out_proj.weight"]))
        mha.out_proj.bias.copy_(torch.tensor(p["out_proj.bias"]))
    tq, tkv = torch.tensor(q_in, requires_grad=True), torch.tensor(kv_in, requires_grad=True)
    out = mha(tq, tkv, tkv, need_weights=False)[0]
    (torch.tensor(Wa) * out).sum().backward()
    ours_att = nn.multi_head_attention(q_in, kv_in, kv_in, p, H)
    checks["attention value"] = np.abs(out.detach().numpy() - ours_att).max()
    checks["attention d/dquery"] = np.abs(tq.grad.numpy() - g_q).max()
    checks["attention d/dkey,value"] = np.abs(tkv.grad.numpy() - g_kv).max()

    lg, lb = rng.uniform(0.5, 1.5, E), rng.standard_normal(E) * 0.1
    g_ln = grad(lambda a: np.sum(Wa * nn.layer_norm(a, lg, lb)))(q_in)
    tq = torch.tensor(q_in, requires_grad=True)
    out = torch.nn.functional.layer_norm(tq, (E,), torch.tensor(lg), torch.tensor(lb), eps=1e-5)
    (torch.tensor(Wa) * out).sum().backward()
    checks["LayerNorm d/dx"] = np.abs(tq.grad.numpy() - g_ln).max()

    emb, slots = rng.standard_normal((2, 50, E)), rng.standard_normal((2, 8, E))
    Wm = rng.standard_normal((2, 50, 8))

    def head(e, s):  # the equation at the top
        logits = nn.l2_normalize(e) @ np.transpose(nn.l2_normalize(s), (0, 2, 1))
        return nn.softmax(logits / 0.05, axis=-1)

    g_e, g_s = grad(lambda e, s: np.sum(Wm * head(e, s)), (0, 1))(emb, slots)
    te, ts = torch.tensor(emb, requires_grad=True), torch.tensor(slots, requires_grad=True)
    out = torch.softmax(F.normalize(te, dim=-1) @ F.normalize(ts, dim=-1).transpose(1, 2) / 0.05, -1)
    (torch.tensor(Wm) * out).sum().backward()
    checks["mask head d/dpoint emb"] = np.abs(te.grad.numpy() - g_e).max()
    checks["mask head d/dslot emb"] = np.abs(ts.grad.numpy() - g_s).max()
    for k, v in checks.items():
        print(f"live torch, max abs difference of {k:32s}: {v:.1e}")

# %%
GOLDEN = paths.tiny_data() / "golden" / "official"
manifest = gformat.load_manifest(GOLDEN)
rows = []
for case in manifest["cases"]:
    if case["op"] == "segnet":
        rows += gcheck.check_case(case, gformat.load_case(GOLDEN, case))
worst = sorted(rows, key=lambda r: -r.max_abs / max(r.atol, 1e-30))[:8]
print(f"{len(rows)} golden rows (official MaskFormer3D), {sum(r.ok for r in rows)} pass; nearest the tol.:")
for r in worst:
    res_txt = "PASS" if r.ok else "FAIL"
    print(f"  {r.case:10s} {r.key:52s} max abs err {r.max_abs:9.2e} (atol {r.atol:.0e})  {res_txt}")

# %%
assert len(rows) >= 100 and all(r.ok for r in rows), [r for r in rows if not r.ok]
assert mask.shape == (1, 512, 8) and np.allclose(mask.sum(-1), 1, atol=1e-5)
assert hist[-1] < hist[0]  # the loss goes down
assert scores["trained"]["F1"] > scores["untrained"]["F1"]  # and the masks get better
if HAVE_TORCH:
    assert all(v < 1e-9 for v in checks.values()), checks
print("all checks passed")
