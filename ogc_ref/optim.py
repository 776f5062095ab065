"""Adam with its state as a plain pytree, and the official step learning-rate schedule.

Appendix A.4: Adam, lr 1e-3. The official training loop (train_seg.py) multiplies the lr by
`lr_decay` (0.7) every `decay_step` *samples* (iteration x batch size), never below `lr_clip` (1e-5).

The update follows torch.optim.Adam (amsgrad=False, maximize=False) exactly:
    g <- g + weight_decay * p                      (L2 penalty, torch's `weight_decay`)
    m <- b1 m + (1 - b1) g ;  v <- b2 v + (1 - b2) g^2
    p <- p - lr / (1 - b1^t) * m / (sqrt(v) / sqrt(1 - b2^t) + eps)
State is `{"step": int, "m": tree, "v": tree}` with the parameters' structure, so it can be
saved to .npz next to the parameters and restored bit for bit.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = [
    "adam_init", "adam_update", "lr_at", "tree_map", "tree_flatten", "tree_unflatten", "tree_all_finite",
]


def tree_map(fn, *trees):
    """Apply `fn` leafwise over nested dicts/lists/tuples of arrays with the same structure."""
    t0 = trees[0]
    if isinstance(t0, dict):
        return {k: tree_map(fn, *(t[k] for t in trees)) for k in t0}
    if isinstance(t0, list | tuple):
        return type(t0)(tree_map(fn, *(t[i] for t in trees)) for i in range(len(t0)))
    return fn(*trees)


def tree_flatten(tree, prefix=""):
    """Nested dicts/lists -> flat {"a/b/0": array} (keys joined by '/'), for .npz files."""
    out = {}
    if isinstance(tree, dict):
        for k, v in tree.items():
            out.update(tree_flatten(v, f"{prefix}{k}/"))
    elif isinstance(tree, list | tuple):
        for i, v in enumerate(tree):
            out.update(tree_flatten(v, f"{prefix}{i}/"))
    else:
        out[prefix[:-1]] = tree
    return out


def tree_unflatten(like, flat, prefix=""):
    """Inverse of tree_flatten, taking the structure from `like`."""
    if isinstance(like, dict):
        return {k: tree_unflatten(v, flat, f"{prefix}{k}/") for k, v in like.items()}
    if isinstance(like, list | tuple):
        return type(like)(tree_unflatten(v, flat, f"{prefix}{i}/") for i, v in enumerate(like))
    key = prefix[:-1]
    if key not in flat:
        raise ValueError(f"missing array {key!r} in the saved state")
    return np.asarray(flat[key])


def tree_all_finite(tree) -> bool:
    """True when every leaf is finite (a step with a NaN/inf gradient is skipped, like the official loop)."""
    return all(bool(np.all(np.isfinite(v))) for v in tree_flatten(tree).values())


def adam_init(params) -> dict:
    """Zero moments with the parameters' structure and dtype; step 0."""
    zeros = lambda p: np.zeros_like(np.asarray(p))  # noqa: E731
    return {"step": 0, "m": tree_map(zeros, params), "v": tree_map(zeros, params)}


def adam_update(params, grads, state, lr, *, betas=(0.9, 0.999), eps=1e-8, weight_decay=0.0):
    """One Adam step (torch formula). Returns (new_params, new_state); inputs are not modified.

    params, grads: pytrees of arrays with the same structure; state from adam_init / a previous call.
    """
    b1, b2 = betas
    t = state["step"] + 1
    bc1 = 1.0 - b1**t
    bc2_sqrt = math.sqrt(1.0 - b2**t)
    step_size = lr / bc1

    fp, fg = tree_flatten(params), tree_flatten(grads)
    fm, fv = tree_flatten(state["m"]), tree_flatten(state["v"])
    new_p, new_m, new_v = {}, {}, {}
    for k, p in fp.items():
        p = np.asarray(p)
        g = np.asarray(fg[k], dtype=p.dtype)
        if weight_decay:
            g = g + weight_decay * p
        m = (b1 * fm[k] + (1.0 - b1) * g).astype(p.dtype)
        v = (b2 * fv[k] + (1.0 - b2) * (g * g)).astype(p.dtype)
        new_p[k] = (p - step_size * m / (np.sqrt(v) / bc2_sqrt + eps)).astype(p.dtype)
        new_m[k], new_v[k] = m, v
    return (
        tree_unflatten(params, new_p),
        {"step": t, "m": tree_unflatten(params, new_m), "v": tree_unflatten(params, new_v)},
    )


def lr_at(samples_seen: int, *, lr=1e-3, lr_decay=0.7, decay_step=200000, lr_clip=1e-5) -> float:
    """Learning rate after `samples_seen` training samples (official lr_curve: step decay, floored).

    samples_seen = iteration * batch_size, as in train_seg.py (`int(it * batch_size / decay_step)`).
    """
    if decay_step <= 0:
        return float(lr)
    return float(lr * max(lr_decay ** int(samples_seen / decay_step), lr_clip / lr))
