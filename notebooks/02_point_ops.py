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
# # 1 · Point operations: FPS, kNN, ball query, three-NN interpolation
#
# OGC's segmentation network is a PointNet++ backbone (paper Section 3.1, Appendix A.1) and its
# smoothness loss (eq. 2) compares each point with its neighbours. Both rest on four point
# operations. This notebook shows what each one picks on a SAPIEN-like object, then checks
# `ogc_ref.ops` against PyTorch (live) and against the official CUDA semantics (golden cases).
#
# The paper's backbone table (Appendix A.1, SAPIEN column):
#
# | level | $s$ | $k$ | $r$ | $c$ |
# |---|---|---|---|---|
# | SA 1-1 | 1/2 | 64 | 0.1 | {3,64,64,64} |
# | SA 1-2 | 1/2 | 64 | 0.2 | {3,64,64,128} |
# | SA 2 | 1/4 | 64 | 0.4 | {192,128,128,256} |
#
# "$s$ denotes the point cloud downsampling/upsampling rate. $k$ controls the $K$ nearest
# neighbors selected within a ball with radius $r$." The downsampling is furthest point
# sampling, the neighbourhoods are kNN or ball queries, the upsampling is three-NN
# interpolation.

# %%
import matplotlib.pyplot as plt
import numpy as np
from autograd import grad

from ogc_ref import ops, paths
from ogc_ref.data import open_dataset
from ogc_ref.golden import check as gcheck
from ogc_ref.golden import format as gformat
from ogc_ref.viz import notebook_setup

# %% tags=["parameters"]
# Parameters. The test suite runs every notebook with OGC_REF_FAST=1 (and once more with
# OGC_REF_NO_TORCH=1 to force the golden-only verification path).
FAST, HAVE_TORCH = notebook_setup(torch_threads=2)  # OGC_REF_FAST, OGC_REF_NO_TORCH
N_SAMPLE = 64  # FPS centres to show
K = 16  # neighbours per centre
if HAVE_TORCH:
    import torch

# %% [markdown]
# ## A SAPIEN-like object
#
# `tiny_data/sapien_tiny` is a bundled synthetic set in the official SAPIEN layout: a base plus
# 1-4 parts on revolute or prismatic joints, 512 points per view.

# %%
ds = open_dataset("sapien_tiny")
frames = ds.frames("test")
frame = max(frames, key=lambda f: len(np.unique(f["segm"])))  # the object with most parts
pc, segm = frame["pc"], frame["segm"]
xyz = pc[None]  # (1, N, 3): every op is batched
print(frame["name"], pc.shape, pc.dtype, "parts:", np.unique(segm))


def scatter3(ax, p, **kw):
    ax.scatter(p[:, 0], p[:, 2], p[:, 1], **kw)  # y up
    ax.set_xticks([])
    ax.set_yticks([])
    ax.set_zticks([])


# %% [markdown]
# ## Furthest point sampling
#
# $$ i_1 = 0, \qquad i_{m+1} = \arg\max_{n} \; \min_{j \le m} \; \lVert p_n - p_{i_j} \rVert^2 $$
#
# In words: start at point 0, then repeatedly take the point farthest from everything taken so
# far. The centres spread evenly over the surface, whatever the sampling density. The official
# CUDA kernel breaks exact ties in a peculiar (bit-reversed thread) order; `ops.furthest_point_sample`
# reproduces it.

# %%
fps_idx = ops.furthest_point_sample(xyz, N_SAMPLE)[0]
print("first FPS indices:", fps_idx[:10])
rand_idx = np.random.default_rng(0).choice(len(pc), N_SAMPLE, replace=False)


def spread(idx):
    """Mean distance of every point to its closest sample (lower = better coverage)."""
    d, _ = ops.knn(1, xyz, pc[idx][None])
    return float(d.mean())


print(f"coverage (mean distance to closest sample): FPS {spread(fps_idx):.4f}, random {spread(rand_idx):.4f}")
fig = plt.figure(figsize=(9, 4))
for k, (idx, name) in enumerate([(fps_idx, "FPS"), (rand_idx, "random")]):
    ax = fig.add_subplot(1, 2, k + 1, projection="3d")
    scatter3(ax, pc, s=2, c="0.75")
    scatter3(ax, pc[idx], s=18, c="C3")
    ax.set_title(f"{N_SAMPLE} {name} samples")
plt.show()

# %% [markdown]
# ## Neighbourhoods: kNN and ball query
#
# The smoothness loss (eq. 2) looks at $H$ neighbours $p_n^h$ of each point, "using either KNN or
# spherical querying methods":
#
# $$
# \ell_{smooth} = \frac{1}{N} \sum_{n=1}^N \Big( \frac{1}{H}\sum_{h=1}^H
# d( \boldsymbol{o}_{p_n}, \boldsymbol{o}_{p_n^h} ) \Big)
# $$
#
# * **kNN**: the $k$ closest points, sorted by distance (ties by index). `ops.knn` returns
#   Euclidean distances and indices.
# * **ball query**: the *first* `nsample` points in index order with $d^2 < r^2$, padded with the
#   first hit. It is not the nearest points: with more than `nsample` points in the ball, which
#   ones are kept depends on the storage order.
# * The SA layers (and the kNN smoothness term) use a third rule, `knn_within_radius`: the kNN,
#   with every neighbour farther than $r$ replaced by the nearest one.

# %%
centre = int(fps_idx[5])
c = xyz[:, [centre]]
d_knn, i_knn = ops.knn(K, c, xyz)
i_ball = ops.ball_query(0.2, K, xyz, c)
i_rad = ops.knn_within_radius(K, 0.05, c, xyz)
print("kNN distances      :", np.round(d_knn[0, 0], 3))
print("ball-query indices :", i_ball[0, 0])
print("ball-query distances:", np.round(np.linalg.norm(pc[i_ball[0, 0]] - pc[centre], axis=1), 3))
print("kNN within r=0.05  :", i_rad[0, 0], "(repeats = far neighbours replaced by the nearest)")
fig = plt.figure(figsize=(13, 4))
for k, (idx, name) in enumerate([(i_knn, f"kNN, k={K}"), (i_ball, f"ball query r=0.2, first {K}"),
                                 (i_rad, "kNN within r=0.05")]):
    ax = fig.add_subplot(1, 3, k + 1, projection="3d")
    scatter3(ax, pc, s=2, c="0.8")
    scatter3(ax, pc[np.unique(idx[0, 0])], s=25, c="C0")
    scatter3(ax, pc[[centre]], s=60, c="C3", marker="*")
    ax.set_title(name)
plt.show()

# %% [markdown]
# ## Three-NN interpolation (feature propagation)
#
# The FP layers bring features of the $M$ FPS centres back to all $N$ points: each point takes
# its three nearest centres $j$ with weights $w_j \propto 1/(d_j + 10^{-8})$, normalised to sum 1,
#
# $$ f(p_n) = \sum_{j=1}^{3} w_j f_{i_j}, \qquad w_j = \frac{1/(d_j+10^{-8})}{\sum_{l} 1/(d_l+10^{-8})}. $$
#
# Below: a feature known only at the 64 centres (here the height $y$) interpolated to all 512
# points, and the interpolation error.

# %%
known = pc[fps_idx][None]
feat = known[..., 1:2]  # (1, M, 1): the y coordinate of each centre
interp = ops.interpolate_features(xyz, known, feat)[0, :, 0]
err = np.abs(interp - pc[:, 1])
print(f"max |interpolated y - y| = {err.max():.4f}, mean {err.mean():.4f}")
fig = plt.figure(figsize=(9, 4))
ax = fig.add_subplot(1, 2, 1, projection="3d")
scatter3(ax, pc, s=4, c=interp, cmap="viridis")
ax.set_title("y interpolated from 64 centres")
ax = fig.add_subplot(1, 2, 2)
ax.hist(err, bins=30)
ax.set_xlabel("|error|")
ax.set_title("interpolation error")
plt.show()

# %% [markdown]
# ## Verification
#
# **Live PyTorch** (when torch is installed): the same four operations written from the
# definitions above in a few lines of torch, on the same inputs. Index outputs must agree
# exactly; the differentiable ones (`gather`, `three_interpolate`, `query_and_group`) must agree
# in value and in gradient, ogc_ref's through `autograd.grad`, torch's through `backward()`.
# Squared distances are summed as $(d_x^2 + d_y^2) + d_z^2$, the order of the CUDA kernels.
#
# **Golden** (always): the recorded cases of the official code (`tiny_data/golden/official`),
# through `ogc_ref.golden`, which runs ogc_ref on the stored inputs and compares every stored
# output and gradient with its tolerance.

# %%
checks = {}
if HAVE_TORCH:
    P = torch.from_numpy(pc)

    def t_sqdist(a, b):  # (n, 3), (m, 3) -> (n, m)
        d = a[:, None, :] - b[None, :, :]
        return (d[..., 0] * d[..., 0] + d[..., 1] * d[..., 1]) + d[..., 2] * d[..., 2]

    def t_fps(p, m):
        idx = [0]
        temp = torch.full((len(p),), 1e10)
        for _ in range(m - 1):
            temp = torch.minimum(temp, t_sqdist(p, p[idx[-1]][None])[:, 0])
            idx.append(int(torch.argmax(temp)))
        return np.array(idx)

    def t_knn(k, q, p):
        d2 = t_sqdist(q, p)
        val, idx = torch.topk(d2, k, dim=1, largest=False, sorted=True)
        return val.sqrt().numpy(), idx.numpy()

    def t_ball(r, ns, p, q):
        inside = t_sqdist(q, p) < torch.tensor(r, dtype=torch.float32) ** 2
        out = np.zeros((len(q), ns), np.int64)
        for i in range(len(q)):
            hits = torch.nonzero(inside[i])[:, 0][:ns].numpy()
            if len(hits):
                out[i] = hits[0]
                out[i, : len(hits)] = hits
        return out

    checks["fps"] = np.array_equal(t_fps(P, N_SAMPLE), fps_idx)
    Q = P[fps_idx]
    td, ti = t_knn(K, Q, P)
    od, oi = ops.knn(K, known, xyz)
    checks["knn idx"] = np.array_equal(ti, oi[0])
    checks["knn dist"] = np.allclose(td, od[0], rtol=1e-6, atol=1e-7)
    checks["ball query"] = np.array_equal(t_ball(0.2, 32, P, Q), ops.ball_query(0.2, 32, xyz, known)[0])

    # three-point interpolation: value and gradient wrt the features, against torch autograd
    rng = np.random.default_rng(1)
    F = rng.standard_normal((1, N_SAMPLE, 5)).astype(np.float32)
    W = rng.standard_normal((1, len(pc), 5)).astype(np.float32)  # a random linear functional
    d3, i3 = ops.three_nn(xyz, known)
    w3 = 1.0 / (d3 + 1e-8)
    w3 = (w3 / w3.sum(-1, keepdims=True)).astype(np.float32)
    ours = ops.three_interpolate(F, i3, w3)
    g_ours = grad(lambda f: (ops.three_interpolate(f, i3, w3) * W).sum())(F)
    Ft = torch.from_numpy(F[0]).requires_grad_()
    theirs = (torch.from_numpy(w3[0])[..., None] * Ft[torch.from_numpy(i3[0])]).sum(1)
    (theirs * torch.from_numpy(W[0])).sum().backward()
    checks["three_interpolate value"] = np.allclose(ours[0], theirs.detach().numpy(), rtol=1e-5, atol=1e-6)
    checks["three_interpolate grad"] = np.allclose(g_ours[0], Ft.grad.numpy(), rtol=1e-5, atol=1e-5)

    # query_and_group: kNN(nsample) + radius replacement, relative xyz first, grads wrt xyz and features
    feats = rng.standard_normal((1, len(pc), 4)).astype(np.float32)
    Wg = rng.standard_normal((1, N_SAMPLE, K, 7)).astype(np.float32)

    def ours_qg(p, f):
        return (ops.query_and_group(0.1, K, p, ops.gather(p, fps_idx[None]), f) * Wg).sum()

    gp, gf = grad(ours_qg, (0, 1))(xyz, feats)
    Pt = torch.from_numpy(pc).requires_grad_()
    Ftq = torch.from_numpy(feats[0]).requires_grad_()
    ctr = Pt[fps_idx]
    dist, nb = t_knn(K, ctr.detach(), Pt.detach())
    nb = np.where(dist > 0.1, nb[:, :1], nb)  # neighbours beyond r -> the nearest one
    grouped = torch.cat([Pt[nb] - ctr[:, None, :], Ftq[nb]], dim=-1)
    (grouped * torch.from_numpy(Wg[0])).sum().backward()
    checks["query_and_group grad xyz"] = np.allclose(gp[0], Pt.grad.numpy(), rtol=1e-5, atol=1e-5)
    checks["query_and_group grad features"] = np.allclose(gf[0], Ftq.grad.numpy(), rtol=1e-5, atol=1e-5)
    print("live torch checks:", checks)

# %%
GOLDEN = paths.tiny_data() / "golden" / "official"
manifest = gformat.load_manifest(GOLDEN)
OPS = {"furthest_point_sample", "knn", "three_nn", "ball_query", "gather_operation", "grouping_operation",
       "three_interpolate", "query_and_group"}
rows = []
for case in manifest["cases"]:
    if case["op"] in OPS:
        rows += gcheck.check_case(case, gformat.load_case(GOLDEN, case))
for r in rows:
    print(f"{r.case:28s} {r.key:22s} max abs err {r.max_abs:9.2e}  {'PASS' if r.ok else 'FAIL'}")

# %% [markdown]
# A direct look at one golden case: FPS on a 4×4×4 lattice, where every step is an exact tie
# and "first maximum" would give another sequence.

# %%
case = next(c for c in manifest["cases"] if c["name"] == "fps_lattice_ties")
arr = gformat.load_case(GOLDEN, case)
ours = ops.furthest_point_sample(arr["in/xyz"], case["params"]["npoint"])
print("official:", arr["out/idx"][0, :8], " ogc_ref:", ours[0, :8])

# %%
assert len(rows) >= 15 and all(r.ok for r in rows), [r for r in rows if not r.ok]
assert np.array_equal(ours, arr["out/idx"])
assert spread(fps_idx) < spread(rand_idx)  # FPS covers the object better than random samples
if HAVE_TORCH:
    assert all(checks.values()), checks
print("all checks passed")
