"""Hot differentiable pieces of the losses, as autograd primitives (forward and VJP side by side).

* `pnorm(x, p)`: the p-norm over the last axis. p = 1 is the L1 of the smoothness losses
  (|a - b| with its sign VJP, sign(0) = 0 as in torch), p = 2 the per-point Euclidean norm of
  the dynamic, invariance and Chamfer losses (zero norm -> zero gradient, as torch's
  `norm_backward` masks it).
* `bce(pred, target)`: elementwise `F.binary_cross_entropy` with torch's clamps: log terms
  clamped at -100 in the forward, and the backward `g (x - t) / max(x (1 - x), 1e-12)`
  (not the derivative of the clamped forward: at x = 0 or 1 it gives ~1e12 g, as torch does).
  Differentiable wrt `pred` only (targets are always detached in OGC).
* `nuclear_norm(x)`: sum of the singular values of each (N, K) matrix of a batch; VJP U Vᵀ of
  the thin SVD (the gradient of Σσ needs no 1/(σi² − σj²) terms, so repeated singular values
  are harmless).

All work in the input dtype (float32 by default), like the official float32 code.
"""

from __future__ import annotations

import numpy as onp
from autograd.extend import defvjp, primitive

BCE_LOG_CLAMP = -100.0  # torch clamps log(x) and log(1 - x) at -100
BCE_GRAD_EPS = 1e-12  # torch's backward divides by max(x (1 - x), 1e-12)


@primitive
def pnorm(x, p):
    """p-norm over the last axis.  x: (..., C) -> (...,).  p: 1, 2 or any float >= 1."""
    if p == 1:
        return onp.abs(x).sum(-1)
    if p == 2:
        return onp.sqrt((x * x).sum(-1))
    return (onp.abs(x) ** p).sum(-1) ** (1.0 / p)


def _pnorm_vjp(ans, x, p):
    if p == 1:
        s = onp.sign(x)
        return lambda g: g[..., None] * s

    nz = ans > 0
    if p == 2:

        def vjp(g):
            scale = onp.where(nz, g / onp.where(nz, ans, 1), 0).astype(x.dtype, copy=False)
            return scale[..., None] * x

        return vjp

    def vjp_p(g):
        scale = onp.where(nz, g / onp.where(nz, ans, 1) ** (p - 1), 0).astype(x.dtype, copy=False)
        return scale[..., None] * onp.sign(x) * onp.abs(x) ** (p - 1)

    return vjp_p


defvjp(pnorm, _pnorm_vjp, None)


@primitive
def bce(pred, target):
    """Elementwise binary cross-entropy, torch semantics.  pred, target: same shape, pred in [0, 1]."""
    one = onp.ones((), pred.dtype)
    log_p = onp.maximum(_log(pred), BCE_LOG_CLAMP)
    log_q = onp.maximum(_log(one - pred), BCE_LOG_CLAMP)
    return -(target * log_p + (one - target) * log_q)


def _log(x):
    with onp.errstate(divide="ignore"):
        return onp.log(x)


def _bce_vjp(ans, pred, target):
    one = onp.ones((), pred.dtype)
    denom = onp.maximum((one - pred) * pred, onp.asarray(BCE_GRAD_EPS, pred.dtype))
    d = (pred - target) / denom
    return lambda g: g * d


defvjp(bce, _bce_vjp, None)


@primitive
def nuclear_norm(x):
    """Nuclear norm of each matrix of a batch.  x: (B, N, K) -> (B,)."""
    return onp.linalg.svd(x, compute_uv=False).sum(-1).astype(x.dtype, copy=False)


def _nuclear_norm_vjp(ans, x):
    u, _, vt = onp.linalg.svd(x, full_matrices=False)
    uv = (u @ vt).astype(x.dtype, copy=False)
    return lambda g: g[:, None, None] * uv


defvjp(nuclear_norm, _nuclear_norm_vjp)


def check_norm(name: str, p):
    """A loss_norm must be a number >= 1 (torch's `.norm(p)`; 1 and 2 are the ones OGC uses)."""
    try:
        v = float(p)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a number >= 1, got {p!r}") from None
    if not onp.isfinite(v) or v < 1:
        raise ValueError(f"{name} must be a number >= 1, got {p!r}")
    return int(v) if v in (1.0, 2.0) else v
