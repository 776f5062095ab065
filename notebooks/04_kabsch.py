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
# # 2 · Weighted Kabsch and its gradient
#
# The dynamic loss (paper eq. 1) fits one rigid motion per object mask: "we feed the tuple
# $\{\boldsymbol{P}^t, \boldsymbol{P}^{t}+\boldsymbol{M}^t, \boldsymbol{O}^t_k\}$ into the
# differentiable weighted-Kabsch algorithm, estimating its transformation matrix
# $\boldsymbol{T}_k$". Object-aware ICP (Appendix A.2) does the same in every iteration.
#
# With weights $m_n$ (the soft mask of one object) and $w = \sum_n m_n$:
#
# $$
# \mu_1 = \tfrac{1}{w}\textstyle\sum_n m_n x_{1,n},\quad \mu_2 = \tfrac{1}{w}\sum_n m_n x_{2,n},\qquad
# S = \textstyle\sum_n m_n (x_{1,n}-\mu_1)(x_{2,n}-\mu_2)^\top = U\Sigma V^\top
# $$
# $$
# R = V\,\mathrm{diag}(1, 1, \det(VU^\top))\,U^\top, \qquad t = \mu_2 - R\mu_1 .
# $$
#
# In words: centre both clouds on their weighted means, find the rotation that best lines up
# the centred clouds (it maximises $\mathrm{tr}(RS)$; the determinant sign forbids a mirror),
# then the translation that moves the mean. This is `ogc_ref.kabsch.weighted_kabsch`.

# %%
import matplotlib.pyplot as plt
import numpy as np
from autograd import grad

from ogc_ref import kabsch, paths
from ogc_ref.data import open_dataset
from ogc_ref.golden import check as gcheck
from ogc_ref.golden import format as gformat
from ogc_ref.viz import notebook_setup

# %% tags=["parameters"]
FAST, HAVE_TORCH = notebook_setup(torch_threads=2)  # OGC_REF_FAST, OGC_REF_NO_TORCH
N_EPS = 12 if FAST else 25  # points of the near-isotropic sweep
if HAVE_TORCH:
    import torch

# %% [markdown]
# ## One part's motion in a real pair
#
# Take a pair of frames of a SAPIEN-like object with its ground-truth flow and fit the motion
# of each part, weighting by the true part mask. Each part moves rigidly, so the fit explains
# its flow almost exactly, and a fit on *all* points (uniform weights) does not.

# %%
ds = open_dataset("sapien_tiny")
pair = ds.pairs("train", flow="gt")[3]
pc1, flow, segm = pair["pc1"], pair["flow1"], pair["segm1"]
P1, P2 = pc1[None], (pc1 + flow)[None]
for part in np.unique(segm):
    m = (segm == part).astype(np.float32)[None]
    R, t = kabsch.weighted_kabsch(P1, P2, m)
    res = np.linalg.norm(kabsch.apply_transform(R, t, P1) - P2, axis=-1)[0][segm == part]
    angle = np.degrees(np.arccos(np.clip((np.trace(R[0]) - 1) / 2, -1, 1)))
    print(f"part {part}: {int(m.sum()):3d} points, rotation {angle:5.2f} deg, |t| {np.linalg.norm(t):.3f}, "
          f"max residual {res.max():.2e}")
R_all, t_all = kabsch.weighted_kabsch(P1, P2, None)
res_all = np.linalg.norm(kabsch.apply_transform(R_all, t_all, P1) - P2, axis=-1)[0]
print(f"one motion for the whole object: mean residual {res_all.mean():.3f}")

# %% [markdown]
# ## The gradient, derived
#
# **Why not differentiate the SVD.** The gradients of $U$ and $V$ contain
# $1/(\sigma_i^2-\sigma_j^2)$. When two singular values of $S$ coincide (an isotropic cloud,
# e.g. points spread evenly on a sphere) this is $0/0$, and near it, huge — though $R$ itself is
# perfectly smooth there. So ogc_ref differentiates $R$ directly.
#
# **Signed polar factor.** $RS = VD\Sigma V^\top =: V\Lambda V^\top$ is symmetric, with
# $\Lambda = \mathrm{diag}(\sigma_1, \sigma_2, d\sigma_3)$, $d = \det(VU^\top)$. Perturbing $S$
# by $dS$ keeps $R$ a rotation, so $dR = \Omega R$ with $\Omega$ skew. Differentiating the
# symmetry of $RS$ gives $\Omega P + P\Omega = A^\top - A$ with $P = RS$, $A = R\,dS$; in the
# eigenbasis of $P$ ($\tilde\Omega = V^\top\Omega V$, $\tilde A = V^\top A V$) it decouples:
#
# $$ \tilde\Omega_{ij}\,(\lambda_i + \lambda_j) = \tilde A_{ji} - \tilde A_{ij}. $$
#
# **Reverse mode.** For a cotangent $G_R$, with $M = V^\top G_R U D$:
#
# $$ \tilde G = (M^\top - M) \circ \frac{1}{\lambda_i + \lambda_j}, \qquad G_S = U D \tilde G V^\top . $$
#
# Only the *sums* $\lambda_i + \lambda_j$ appear, never differences, and they vanish only where
# $R$ really is not unique (rank $S \le 1$, or a reflection with $\sigma_2 = \sigma_3$). The
# translation and the means add $G_R \mathrel{+}= -G_t\mu_1^\top$, $G_{\mu_1} = -R^\top G_t$,
# $G_{\mu_2} = G_t$, and the per-point chain rule through $S$ and the means gives the gradients
# wrt $x_1$, $x_2$ and $m$ (`docs/kabsch_icp.md` has every line).
#
# ## A finite-difference check
#
# Central differences $\big(L(x+h e) - L(x-h e)\big)/2h$ of $L = \langle W_1, R\rangle +
# \langle W_2, t\rangle$ along a random direction $e$, against the analytic directional
# derivative, in float64. The error falls like $h^2$ (truncation) until rounding, which grows
# like $1/h$, takes over: the classic V.

# %%
rng = np.random.default_rng(0)
x1 = rng.standard_normal((1, 40, 3))
Rt = np.linalg.qr(rng.standard_normal((3, 3)))[0]
Rt *= np.sign(np.linalg.det(Rt))
x2 = x1 @ Rt.T + 0.3 + 0.01 * rng.standard_normal((1, 40, 3))
mw = rng.uniform(0.1, 1.0, (1, 40))
W1, W2 = rng.standard_normal((1, 3, 3)), rng.standard_normal((1, 3))


def L(p1, p2, m):
    R, t = kabsch.weighted_kabsch(p1, p2, m)
    return np.sum(W1 * R) + np.sum(W2 * t)


g1, g2, gm = grad(L, (0, 1, 2))(x1, x2, mw)
e1, e2, em = rng.standard_normal(x1.shape), rng.standard_normal(x2.shape), rng.standard_normal(mw.shape)
analytic = np.sum(g1 * e1) + np.sum(g2 * e2) + np.sum(gm * em)
hs = np.logspace(-10, -1, 19)
fd_err = []
for h in hs:
    fd = (L(x1 + h * e1, x2 + h * e2, mw + h * em) - L(x1 - h * e1, x2 - h * e2, mw - h * em)) / (2 * h)
    fd_err.append(abs(fd - analytic) / abs(analytic))
fd_err = np.array(fd_err)
print(f"best relative error {fd_err.min():.1e} at h = {hs[fd_err.argmin()]:.0e}")
plt.figure(figsize=(5, 3.5))
plt.loglog(hs, fd_err, "o-")
plt.xlabel("step h")
plt.ylabel("relative error")
plt.title("central differences vs the analytic VJP")
plt.grid(True, which="both", alpha=0.3)
plt.show()

# %% [markdown]
# ## Repeated singular values
#
# Six points $\pm e_i$, stretched by $1+2\varepsilon$ along $x$ and $1+\varepsilon$ along $y$, matched
# to a rotated copy: the singular values of $S$ are $2(1+2\varepsilon)^2, 2(1+\varepsilon)^2, 2$, all
# equal at $\varepsilon = 0$. The gradient of $R$ is perfectly well defined for every
# $\varepsilon$, including 0. Through the SVD it is a difference of two terms of size
# $1/(\sigma_i^2-\sigma_j^2) \sim 1/\varepsilon$ that cancel: in floating point the cancellation
# leaves an error of about $u/\varepsilon$ (machine precision $u$) — catastrophic in float32 —
# and at $\varepsilon = 0$ it is $0/0$ = NaN. The analytic VJP never forms those terms.
#
# The reference for the error is a central finite difference of $R$ (float64, $h = 10^{-6}$),
# which needs no gradient code at all. (Missing points of a curve are NaN.)

# %%
eps_list = np.logspace(-9, -1, N_EPS)
Rq = np.linalg.qr(np.random.default_rng(3).standard_normal((3, 3)))[0]
Rq *= np.sign(np.linalg.det(Rq))
Wq = np.random.default_rng(4).standard_normal((3, 3))
Eq = np.random.default_rng(5).standard_normal((1, 6, 3))  # direction of the directional derivative


def stretched(eps):
    base = np.concatenate([np.eye(3), -np.eye(3)])
    base[[0, 3], 0] *= 1 + 2 * eps
    base[[1, 4], 1] *= 1 + eps
    return base[None], (base @ Rq.T)[None]


def LR(p, b):
    return np.sum(Wq * kabsch.weighted_kabsch(p, b, None)[0])


def directional(eps, h=1e-6):
    a, b = stretched(eps)
    fd = (LR(a + h * Eq, b) - LR(a - h * Eq, b)) / (2 * h)
    return np.sum(grad(LR)(a, b) * Eq), fd


ours_err = np.array([abs(np.subtract(*directional(e))) for e in eps_list])
g0 = grad(LR)(*stretched(0.0))
print("exactly repeated (eps = 0): ogc_ref gradient finite:", bool(np.all(np.isfinite(g0))))
print(f"ogc_ref vs finite differences, max abs error over the sweep: {ours_err.max():.1e}")

svd_err = {}
if HAVE_TORCH:
    def torch_R_through_svd(p1, p2):
        c1, c2 = p1 - p1.mean(0), p2 - p2.mean(0)
        U, s, Vh = torch.linalg.svd(c1.T @ c2)
        V = Vh.T
        d = torch.sign(torch.det(V @ U.T))
        return V @ torch.diag(torch.stack([torch.ones_like(d), torch.ones_like(d), d])) @ U.T

    for dtype in (torch.float64, torch.float32):
        errs = []
        for eps in list(eps_list) + [0.0]:
            a, b = stretched(eps)
            pa = torch.tensor(a[0], dtype=dtype, requires_grad=True)
            R_svd = torch_R_through_svd(pa, torch.tensor(b[0], dtype=dtype))
            (torch.tensor(Wq, dtype=dtype) * R_svd).sum().backward()
            errs.append(abs(float((pa.grad.double() * torch.tensor(Eq[0])).sum()) - directional(eps)[1]))
        sweep = np.array2string(np.array(errs[:-1:4]), precision=1)
        print(f"{dtype}: error through the SVD, eps from 1e-9 up:", sweep)
        print(f"{dtype}, eps = 0: gradient through the SVD = {errs[-1]}")
        svd_err[str(dtype)] = np.array(errs[:-1])

plt.figure(figsize=(5.5, 3.8))
plt.loglog(eps_list, np.maximum(ours_err, 1e-17), "o-", label="ogc_ref analytic VJP (float64)")
for name, e in svd_err.items():
    plt.loglog(eps_list, np.maximum(e, 1e-17), "s--", label=f"through torch.linalg.svd ({name[6:]})")
if not svd_err:
    plt.loglog(eps_list, 1e-16 / eps_list, "--", label=r"$u/\varepsilon$: the SVD route in float64")
plt.xlabel(r"$\varepsilon$ (gap between singular values)")
plt.ylabel("|gradient - finite difference|")
plt.legend(fontsize=8)
plt.grid(True, which="both", alpha=0.3)
plt.show()

# %% [markdown]
# ## Verification
#
# **Live PyTorch**: the fit written in torch from the equations at the top (weighted means,
# $S$, `torch.linalg.svd`, the determinant sign) in float64, on the same generic inputs;
# values and gradients wrt $x_1$, $x_2$ and $m$ from `backward()` against ogc_ref's analytic
# VJP. Away from repeated singular values the two must agree to rounding.
#
# **Golden**: the recorded `fit_motion_svd_batch` cases of the official code (including an
# all-zero mask row, a reflection and the unweighted call), through `ogc_ref.golden`.

# %%
checks = {}
if HAVE_TORCH:
    def torch_kabsch(p1, p2, m):
        w = m.sum()
        mu1, mu2 = (m[:, None] * p1).sum(0) / w, (m[:, None] * p2).sum(0) / w
        S = (p1 - mu1).T @ (m[:, None] * (p2 - mu2))
        U, s, Vh = torch.linalg.svd(S)
        V = Vh.T
        d = torch.sign(torch.det(V @ U.T))
        R = V @ torch.diag(torch.stack([torch.ones_like(d), torch.ones_like(d), d])) @ U.T
        return R, mu2 - R @ mu1

    T1, T2, Tm = (torch.tensor(a[0], requires_grad=True) for a in (x1, x2, mw))
    Rt_, tt_ = torch_kabsch(T1, T2, Tm)
    ((torch.tensor(W1[0]) * Rt_).sum() + (torch.tensor(W2[0]) * tt_).sum()).backward()
    R_o, t_o = kabsch.weighted_kabsch(x1, x2, mw)
    checks["R"] = np.abs(R_o[0] - Rt_.detach().numpy()).max()
    checks["t"] = np.abs(t_o[0] - tt_.detach().numpy()).max()
    checks["grad pc1"] = np.abs(g1[0] - T1.grad.numpy()).max()
    checks["grad pc2"] = np.abs(g2[0] - T2.grad.numpy()).max()
    checks["grad weights"] = np.abs(gm[0] - Tm.grad.numpy()).max()
    for k, v in checks.items():
        print(f"live torch, max abs difference of {k:12s}: {v:.1e}")

# %%
GOLDEN = paths.tiny_data() / "golden" / "official"
manifest = gformat.load_manifest(GOLDEN)
rows = []
for case in manifest["cases"]:
    if case["op"] == "fit_motion_svd_batch":
        rows += gcheck.check_case(case, gformat.load_case(GOLDEN, case))
for r in rows:
    note = f" ({r.note})" if r.note else ""
    print(f"{r.case:22s} {r.key:10s} max abs err {r.max_abs:9.2e} (atol {r.atol:.0e})  "
          f"{'PASS' if r.ok else 'FAIL'}{note}")

# %%
assert len(rows) >= 20 and all(r.ok for r in rows), [r for r in rows if not r.ok]
assert fd_err.min() < 1e-8  # finite differences confirm the analytic gradient
assert np.all(np.isfinite(g0)) and ours_err.max() < 1e-8  # exact even at repeated singular values
if HAVE_TORCH:
    assert all(v < 1e-9 for v in checks.values()), checks
    # the SVD route loses the gradient near the degeneracy (NaN or O(1) errors in float32)
    assert not np.any(svd_err["torch.float32"][:3] < 1e-3), svd_err
print("all checks passed")
