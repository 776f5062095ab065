"""Layers of the segmentation network as pure functions, hot ones as autograd primitives.

Everything is channels-last: a point feature map is `(B, P, C)` (P points or P = M*S grouped
neighbours), a token sequence `(B, L, E)`. Float32 in, float32 out (float64 is accepted and
followed). Each primitive has its forward and its hand-written VJP side by side; the VJPs are
plain NumPy (first-order only: do not differentiate them twice).

Why primitives (Appendix A.1 network, PointNet++ + MaskFormer): autograd's generic VJPs of
`np.maximum`, `np.max`, broadcasting and reductions allocate several full-size temporaries
per op; on a SAPIEN set-abstraction branch (B=8, 256 centres x 64 neighbours) that made the
network ~15x slower than torch. The fused GroupNorm(+ReLU) below does its statistics and its
backward in a handful of passes and keeps one saved array.

Semantics follow torch: GroupNorm / LayerNorm use the biased variance and eps = 1e-5 inside
the square root; `l2_normalize` is `F.normalize` (x / max(|x|, 1e-12)); max-pool sends the
gradient to the first maximal neighbour (torch's CPU max_pool2d keeps the first maximum).
"""

from __future__ import annotations

import math

import autograd.numpy as anp
import numpy as onp
from autograd.extend import defvjp, defvjp_argnums, primitive

__all__ = [
    "relu",
    "linear",
    "group_norm",
    "conv_gn",
    "max_pool",
    "layer_norm",
    "softmax",
    "l2_normalize",
    "multi_head_attention",
]

GN_EPS = 1e-5  # torch.nn.GroupNorm default
LN_EPS = 1e-5  # torch.nn.LayerNorm default
NORMALIZE_EPS = 1e-12  # torch.nn.functional.normalize default


# --------------------------------------------------------------------------- ReLU
@primitive
def relu(x):
    """max(x, 0) elementwise; gradient 0 at x <= 0 (torch's convention at the kink)."""
    return onp.maximum(x, 0)


defvjp(relu, lambda ans, x: lambda g: g * (ans > 0))


# --------------------------------------------------------------------------- linear / 1x1 conv
@primitive
def linear(x, W, b=None):
    """Pointwise linear map (nn.Linear, or a 1x1 Conv1d/Conv2d on channels-last data).

    x: (..., Cin); W: (Cout, Cin) (torch layout); b: (Cout,) or None -> (..., Cout).
    Done as one 2-D matmul over the flattened leading axes so BLAS sees a contiguous block.
    """
    x2 = x.reshape(-1, x.shape[-1])
    y = x2 @ W.T
    if b is not None:
        y += b
    return y.reshape(x.shape[:-1] + (W.shape[0],))


def _linear_vjp(argnums, ans, args, kwargs):
    x, W = args[0], args[1]
    x2 = x.reshape(-1, x.shape[-1])

    def vjp(g):
        g2 = g.reshape(-1, g.shape[-1])
        out = []
        for a in argnums:
            if a == 0:
                out.append((g2 @ W).reshape(x.shape))
            elif a == 1:
                out.append(g2.T @ x2)
            else:
                out.append(g2.sum(axis=0))
        return tuple(out)

    return vjp


defvjp_argnums(linear, _linear_vjp)


# --------------------------------------------------------------------------- GroupNorm (+ReLU)
# The forward's centred input `d` and per-channel 1/std are needed by the backward. Recomputing
# them would cost four extra passes, so the raw forward leaves them here and the VJP maker,
# which autograd calls right after the forward inside the same primitive call, takes them
# (checking it got the array it expects; otherwise it recomputes). Untraced calls overwrite
# the slot, so it holds at most one array.
_GN_SAVED: list = [None]


def _gn_stats(x, groups, eps):
    B, P, C = x.shape
    cg = C // groups
    n = P * cg
    mu = x.sum(axis=1).reshape(B, groups, cg).sum(axis=2) / n  # (B, G)
    d = x - onp.repeat(mu, cg, axis=1)[:, None, :]
    var = onp.einsum("bpc,bpc->bc", d, d).reshape(B, groups, cg).sum(axis=2) / n
    rstd = 1.0 / onp.sqrt(var + eps)  # (B, G)
    return d, rstd.astype(x.dtype, copy=False)


@primitive
def group_norm(x, gamma, beta, groups=4, eps=GN_EPS, relu=False):
    """torch.nn.GroupNorm(groups, C) on channels-last data, optionally followed by ReLU.

    x: (B, P, C), statistics per sample b and channel group over all P positions;
    gamma, beta: (C,). Channel c is in group c // (C / groups), as in torch.
    Returns (B, P, C) with the dtype of x.
    """
    B, P, C = x.shape
    if C % groups:
        raise ValueError(f"group_norm: {C} channels are not divisible by {groups} groups")
    d, rstd = _gn_stats(x, groups, eps)
    rstd_c = onp.repeat(rstd, C // groups, axis=1)  # (B, C)
    y = onp.multiply(d, (gamma * rstd_c)[:, None, :])
    y += beta
    if relu:
        onp.maximum(y, 0, out=y)
    _GN_SAVED[0] = (y, d, rstd_c)
    return y


def _group_norm_vjp(argnums, ans, args, kwargs):
    x, gamma = args[0], args[1]
    groups = kwargs.get("groups", args[3] if len(args) > 3 else 4)
    eps = kwargs.get("eps", args[4] if len(args) > 4 else GN_EPS)
    do_relu = kwargs.get("relu", args[5] if len(args) > 5 else False)
    saved, _GN_SAVED[0] = _GN_SAVED[0], None
    if saved is not None and saved[0] is ans:
        d, rstd_c = saved[1], saved[2]
    else:  # not produced by the call just made (should not happen): recompute
        d, rstd = _gn_stats(x, groups, eps)
        rstd_c = onp.repeat(rstd, x.shape[2] // groups, axis=1)
    B, P, C = x.shape
    cg = C // groups
    n = P * cg

    def vjp(g):
        gu = g * (ans > 0) if do_relu else g
        s_g = gu.sum(axis=1)  # (B, C)
        s_gd = onp.einsum("bpc,bpc->bc", gu, d)  # (B, C)
        out = []
        for a in argnums:
            if a == 0:
                rstd_g = rstd_c[:, ::cg]  # (B, G)
                m1 = (s_g * gamma).reshape(B, groups, cg).sum(axis=2) / n
                m2 = (s_gd * gamma * rstd_c).reshape(B, groups, cg).sum(axis=2) / n
                coef_d = onp.repeat(-(rstd_g * rstd_g) * m2, cg, axis=1)
                const = onp.repeat(-rstd_g * m1, cg, axis=1)
                gx = onp.multiply(gu, (rstd_c * gamma)[:, None, :])
                tmp = onp.multiply(d, coef_d[:, None, :], out=gu if gu is not g else None)
                gx += tmp
                gx += const[:, None, :]
                out.append(gx)
            elif a == 1:
                out.append((s_gd * rstd_c).sum(axis=0))
            elif a == 2:
                out.append(s_g.sum(axis=0))
            else:
                raise NotImplementedError("group_norm has no gradient wrt groups/eps/relu")
        return tuple(out)

    return vjp


defvjp_argnums(group_norm, _group_norm_vjp)


def conv_gn(x, W, gamma, beta, groups=4, relu=True):
    """1x1 conv (no bias) + GroupNorm + optional ReLU: the official `Conv2d/Conv1d(bn=GroupNorm)`.

    x: (B, P, Cin); W: (Cout, Cin); gamma, beta: (Cout,) -> (B, P, Cout).
    """
    return group_norm(linear(x, W), gamma, beta, groups=groups, relu=relu)


# --------------------------------------------------------------------------- max over neighbours
@primitive
def max_pool(x):
    """Max over the neighbour axis: x (R, S, C) -> (R, C) (F.max_pool2d over nsample).

    The gradient goes to one neighbour per (r, c), the first maximal one, as in torch.
    Keep S in the middle so each row block (S, C) stays contiguous.
    """
    return x.max(axis=1)


def _max_pool_vjp(ans, x):
    def vjp(g):
        R, S, C = x.shape
        idx = x.argmax(axis=1)  # (R, C), first maximum
        gx = onp.zeros(x.shape, dtype=g.dtype)
        flat = (onp.arange(R)[:, None] * S + idx) * C + onp.arange(C)[None, :]
        gx.reshape(-1)[flat.reshape(-1)] = g.reshape(-1)
        return gx

    return vjp


defvjp(max_pool, _max_pool_vjp)


# --------------------------------------------------------------------------- LayerNorm
@primitive
def layer_norm(x, gamma, beta, eps=LN_EPS):
    """torch.nn.LayerNorm over the last axis. x: (..., E); gamma, beta: (E,)."""
    mu = x.mean(axis=-1, keepdims=True)
    d = x - mu
    rstd = 1.0 / onp.sqrt((d * d).mean(axis=-1, keepdims=True) + eps)
    return (d * rstd) * gamma + beta


def _layer_norm_vjp(argnums, ans, args, kwargs):
    x, gamma = args[0], args[1]
    eps = kwargs.get("eps", args[3] if len(args) > 3 else LN_EPS)

    def vjp(g):
        mu = x.mean(axis=-1, keepdims=True)
        d = x - mu
        rstd = 1.0 / onp.sqrt((d * d).mean(axis=-1, keepdims=True) + eps)
        xhat = d * rstd
        lead = tuple(range(x.ndim - 1))
        out = []
        for a in argnums:
            if a == 0:
                gh = g * gamma
                gx = rstd * (
                    gh - gh.mean(axis=-1, keepdims=True) - xhat * (gh * xhat).mean(axis=-1, keepdims=True)
                )
                out.append(gx)
            elif a == 1:
                out.append((g * xhat).sum(axis=lead))
            elif a == 2:
                out.append(g.sum(axis=lead))
            else:
                raise NotImplementedError("layer_norm has no gradient wrt eps")
        return tuple(out)

    return vjp


defvjp_argnums(layer_norm, _layer_norm_vjp)


# --------------------------------------------------------------------------- softmax
@primitive
def softmax(x, axis=-1):
    """exp(x - max) / sum over `axis` (torch.softmax)."""
    e = onp.exp(x - x.max(axis=axis, keepdims=True))
    e /= e.sum(axis=axis, keepdims=True)
    return e


defvjp(softmax, lambda ans, x, axis=-1: lambda g: ans * (g - (g * ans).sum(axis=axis, keepdims=True)))


# --------------------------------------------------------------------------- L2 normalise
@primitive
def l2_normalize(x, axis=-1, eps=NORMALIZE_EPS):
    """F.normalize: x / max(||x||_2, eps) along `axis`."""
    n = onp.sqrt((x * x).sum(axis=axis, keepdims=True))
    return x / onp.maximum(n, eps)


def _l2_normalize_vjp(ans, x, axis=-1, eps=NORMALIZE_EPS):
    def vjp(g):
        n = onp.sqrt((x * x).sum(axis=axis, keepdims=True))
        denom = onp.maximum(n, eps)
        # below eps the map is x / eps (the clamped norm is constant), above it the projection
        radial = onp.where(n > eps, (g * ans).sum(axis=axis, keepdims=True), 0)
        return (g - ans * radial) / denom

    return vjp


defvjp(l2_normalize, _l2_normalize_vjp)


# --------------------------------------------------------------------------- attention
def multi_head_attention(query, key, value, p, n_head=8):
    """torch.nn.MultiheadAttention(E, n_head, batch_first=True)(query, key, value)[0].

    query: (B, L, E); key, value: (B, S, E); p: dict with the torch names
    `in_proj_weight` (3E, E) (rows: q, k, v), `in_proj_bias` (3E,), `out_proj.weight` (E, E),
    `out_proj.bias` (E,). No mask, no dropout. Scores are (q / sqrt(E/h)) k^T as in torch.
    Returns (B, L, E).
    """
    B, L, E = query.shape
    S = key.shape[1]
    dh = E // n_head
    w, b = p["in_proj_weight"], p["in_proj_bias"]
    if query is key and key is value:  # self-attention: one packed projection
        qkv = linear(query, w, b)
        q, k, v = qkv[..., :E], qkv[..., E : 2 * E], qkv[..., 2 * E :]
    else:
        q = linear(query, w[:E], b[:E])
        if key is value:
            kv = linear(key, w[E:], b[E:])
            k, v = kv[..., :E], kv[..., E:]
        else:
            k = linear(key, w[E : 2 * E], b[E : 2 * E])
            v = linear(value, w[2 * E :], b[2 * E :])
    q = anp.transpose(anp.reshape(q, (B, L, n_head, dh)), (0, 2, 1, 3)) * (1.0 / math.sqrt(dh))
    k = anp.transpose(anp.reshape(k, (B, S, n_head, dh)), (0, 2, 3, 1))
    v = anp.transpose(anp.reshape(v, (B, S, n_head, dh)), (0, 2, 1, 3))
    attn = softmax(anp.matmul(q, k), axis=-1)  # (B, h, L, S)
    o = anp.reshape(anp.transpose(anp.matmul(attn, v), (0, 2, 1, 3)), (B, L, E))
    return linear(o, p["out_proj.weight"], p["out_proj.bias"])
