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
# # 0 · The data: objects, views, parts, flow
#
# OGC (Song & Yang, NeurIPS 2022) learns to cut a *single* point cloud into its objects — here,
# the rigid parts of an articulated object — without a single label. What it learns from is
# motion: the same object seen twice, with its parts in other positions, and the **scene flow**
# that says where each point went. This notebook shows what those data are, before any method
# touches them.
#
# The course, in the order each thing is needed:
#
# | | notebook | what |
# |---|---|---|
# | 0 | **the data** | objects, views, parts, flow; the official layout on disk |
# | 1 | metrics | how a segmentation and a flow are scored |
# | 2 | point operations | furthest point sampling, kNN, ball query, interpolation |
# | 3 | scene flow | the flow the method learns from, estimated without labels |
# | 4 | weighted Kabsch | the rigid motion that best explains a mask's flow |
# | 5 | the losses | $\ell_{dynamic}$, $\ell_{smooth}$, $\ell_{invariant}$ |
# | 6 | the network | PointNet++ and a Transformer decoder: one cloud in, $K$ soft masks out |
# | 7 | object-aware ICP | the masks correct the flow |
# | 8 | the whole method | Algorithm 1: train, refine the flow, train again |
# | 9 | ablations | what each loss prevents (the paper's Table 4) |
# | 10 | rooms | whole objects instead of parts: OGC on OGC-DR-like rooms |

# %%
import json

import matplotlib.pyplot as plt
import numpy as np
from scipy.spatial import cKDTree

from ogc_ref import baselines, paths, viz
from ogc_ref.data import FLOW_PRED_VIEW_SEL, TEST_VIEW_SEL, TRAIN_VIEW_SEL, open_dataset, segm_to_mask
from ogc_ref.golden import check as gcheck
from ogc_ref.golden import format as gformat

# %% tags=["parameters"]
FAST, HAVE_TORCH = viz.notebook_setup()  # FAST: a shorter run of the same notebook
OBJECT = 37  # the train object shown (a box with two lids)
print(viz.setting_line(FAST))

# %% [markdown]
# ## A dataset of articulated objects
#
# The paper's first benchmark is SAPIEN (Xiang et al. 2020), in the version of MultiBodySync:
# articulated objects (cabinets, laptops, lamps, boxes...) made of a **base** and one or more
# **moving parts** on hinges or sliders, each scanned from four camera positions while its joints
# move. `ogc_ref` bundles `sapien_tiny`, a small *synthetic* set written in the same files and
# layout, so that everything here runs on a laptop: train, validation and test objects, 512
# points per view.

# %%
ds = open_dataset("sapien_tiny")
n_parts = {
    s: [len(np.unique(ds.load_item(it)["segm"][0])) for it in ds.items(s)] for s in ("train", "val", "test")
}
for split, counts in n_parts.items():
    hist = ", ".join(f"{c} with {p} parts" for p, c in enumerate(np.bincount(counts)) if c)
    print(f"{split:5s}: {len(counts):2d} objects ({hist})")

# %% [markdown]
# ## One object, four views
#
# Each object is seen from four camera positions (**views** 0-3), and between views its joints
# move. A **frame** is one view's point cloud $\boldsymbol{P} \in \mathbb{R}^{N\times 3}$, here
# $N = 512$ points with coordinates only — no colour, no normals. The ground truth gives each
# point its **part** (base or moving part); the method never sees it, we use it only to score
# and to draw. Each view's points are sampled independently, and each view is stored in its own
# camera's coordinates.

# %%
def show_views(data):
    """The four views of an object side by side, coloured by part."""
    xy = viz.principal_plane(data["pc"].reshape(-1, 3)).reshape(4, -1, 2)  # one 2-D view for all four
    fig, axes = plt.subplots(1, 4, figsize=(12, 3.2), sharex=True, sharey=True)
    for v, ax in enumerate(axes):
        ax.scatter(*xy[v].T, c=viz.label_colors(data["segm"][v] - 1), s=6, linewidths=0)
        ax.set_title(f"view {v}: {np.bincount(data['segm'][v])[1:].tolist()} points per part", fontsize=9)
        ax.set_aspect("equal")
        ax.set_xticks([])
        ax.set_yticks([])
    plt.tight_layout()
    plt.show()


obj = ds.items("train")[OBJECT]
data = ds.load_item(obj)  # pc (4, 512, 3), segm (4, 512) raw part ids 1..P, camera and part poses
show_views(data)

# %% [markdown]
# **Figure.** The same box in its four views, coloured by part (blue: the base; orange and
# green: two lids): the lids open and close from view to view, and no two views have the same
# points — each is a fresh sample of the surface.
#
# ## Real meshes: `arms_tiny`
#
# `sapien_tiny`'s objects are boxes, plates and cylinders drawn by `ogc_ref`. SAPIEN's are
# PartNet-Mobility CAD models, rendered as **depth scans**: a camera sees the near side of the
# object only, at the density of its pixels. `arms_tiny` is rendered that way from three real
# robot arms that `pybullet` ships (kuka iiwa, franka panda, xarm6; `ogc-ref data render-sapien`,
# docs/data.md): each object is one arm with 1-3 of its joints moving over the four scans, the
# others held at a random angle, and every link belongs to the part of its nearest moving joint,
# so the base is the arm's foot and everything up to the first moving joint.

# %%
arms = open_dataset("arms_tiny")
arm = arms.load_item(arms.items("train")[1])
show_views(arm)
arm_parts = [int(np.unique(arms.load_item(it)["segm"][0]).size) for it in arms.items("test")]
print("arms_tiny test objects by number of parts:", {p: arm_parts.count(p) for p in sorted(set(arm_parts))})

# %% [markdown]
# **Figure.** A franka arm in its four scans: only the side facing the camera has points, and a
# link can hide another as the arm turns. The number of moving joints is drawn with the paper's
# statistics of SAPIEN's test frames (71 % of them have two parts, 25 % three, 4 % four); of
# the 24 test objects here, 20 have two parts, 2 three and 2 four.
#
# ## A pair and its flow
#
# A **pair** is two frames of one object, views $i$ and $j$, and the **scene flow**
# $\boldsymbol{M} \in \mathbb{R}^{N\times 3}$: for every point of frame 1, the displacement that
# takes it to where that bit of surface is in frame 2. Every part moves rigidly: for a point
# $x$ of part $p$, with $C_v$ the camera pose of view $v$ and $T_{p,v}$ the pose of part $p$ in
# view $v$ (both camera- or part-to-world, $4\times 4$),
#
# $$ m(x) = C_j^{-1}\, T_{p,j}\, T_{p,i}^{-1}\, C_i\, x \;-\; x . $$
#
# Read from right to left: from view $i$'s camera to the world, from the world into the part's
# own frame at view $i$, out again at the part's pose of view $j$, and into view $j$'s camera.
# Because the camera moves too, the base has a flow as well: *every* point moves, and what tells
# the parts apart is that each part moves *differently*.

# %%
pairs = ds.pairs("train", flow="gt")  # item-major: object k, view pair v at k * 3 + v
pair = pairs[3 * OBJECT]
print({k: (v.shape, v.dtype.name) if hasattr(v, "shape") else v for k, v in pair.items()})
speed = np.linalg.norm(pair["flow1"], axis=1)
for part in np.unique(pair["segm1"]):
    s = speed[pair["segm1"] == part]
    print(
        f"part {part}: {len(s):3d} points, |flow| from {s.min():.3f} to {s.max():.3f} (mean {s.mean():.3f})"
    )

# %%
both = viz.principal_plane(np.concatenate([pair["pc1"], pair["pc1"] + pair["flow1"], pair["pc2"]]))
start, end, frame2 = np.split(both, 3)
fig, ax = plt.subplots(figsize=(6.5, 4.6))
ax.scatter(*frame2.T, c="0.75", s=6, linewidths=0, label="frame 2")
ax.quiver(
    *start.T,
    *(end - start).T,
    color=viz.label_colors(pair["segm1"]),
    angles="xy",
    scale_units="xy",
    scale=1,
    width=0.0035,
    label="flow of frame 1's points",
)
ax.set_aspect("equal")
ax.set_xticks([])
ax.set_yticks([])
ax.legend(loc="lower right", fontsize=8)
ax.set_title(f"object {pair['name']}, views {pair['view_sel']}", fontsize=9)
plt.show()

# %% [markdown]
# **Figure.** Each arrow starts at a point of frame 1 and ends where the flow sends it, on frame
# 2 (grey); arrows are coloured by part. Within a part the arrows form one rigid motion; the
# lids' motions differ from the base's, which moves with the camera.
#
# The flow sends frame 1's points onto the *surface* of frame 2, not onto its points: frame 2 is
# another sample. How far does a moved point land from the nearest point of frame 2, compared
# with the distance between neighbouring points of frame 2 itself?

# %%
tree = cKDTree(pair["pc2"])
landing = tree.query(pair["pc1"] + pair["flow1"])[0]  # moved point -> nearest point of frame 2
spacing = tree.query(pair["pc2"], k=2)[0][:, 1]  # point of frame 2 -> its nearest other point
print(f"moved frame-1 point -> nearest frame-2 point: median {np.median(landing):.4f}")
print(f"frame-2 point -> its nearest neighbour:       median {np.median(spacing):.4f}")

# %% [markdown]
# The two are of the same size: even the exact flow does not put a point *on* a point of the
# next frame. Keep this in mind — it is why a flow cannot be learnt by snapping points to their
# nearest neighbours (notebook 3), and why object-aware ICP uses soft correspondences
# (notebook 7).
#
# ## Parts and slots
#
# The network (notebook 6) does not name parts; it outputs $K$ soft **masks**
# $\boldsymbol{O} \in \mathbb{R}^{N\times K}$ (here $K = 8$ **slots**, each row sums to 1), and a
# point's segment is its most likely slot. Slots come in no particular order: a network that
# puts the base in slot 5 and a lid in slot 2 has found the same parts as one that uses slots 0
# and 1. Every comparison with the ground truth therefore *matches* slots to parts first (the
# Hungarian algorithm on their overlap, notebook 1), and every figure of this course colours a
# segment with the colour of the part it is matched to (`viz.match_labels`). The ground truth
# itself, written as masks, is the one-hot `segm_to_mask` (slot $k$ = part $k$).

# %%
segm = pair["segm1"]
onehot = segm_to_mask(segm, 8)  # (N, 8): slot k holds part k
slots = np.array([5, 2, 7])[segm]  # the same parts in other slots
panels = {
    "ground-truth parts": segm,
    "slots 5, 2, 7 (raw colours)": slots,
    "slots matched to the parts": viz.match_labels(segm, slots),
}
fig, axes = plt.subplots(1, 3, figsize=(11, 3.3), sharex=True, sharey=True)
for ax, (title, lab) in zip(axes, panels.items()):
    ax.scatter(*start.T, c=viz.label_colors(lab), s=6, linewidths=0)
    ax.set_title(title, fontsize=9)
    ax.set_aspect("equal")
    ax.set_xticks([])
    ax.set_yticks([])
plt.tight_layout()
plt.show()
print("one-hot ground truth:", onehot.shape, "points per slot", onehot.sum(0).astype(int).tolist())

# %% [markdown]
# **Figure.** Left and right are the same segmentation; the middle one is too, drawn with its raw
# slot numbers. Matching slots to parts makes the colours agree.
#
# ## Pairs for training, frames for testing
#
# Training reads **pairs** of consecutive views, both directions of each: the pairs
# `TRAIN_VIEW_SEL` carry `flow1` ($i \to j$) and `flow2` ($j \to i$). A flow estimated once for
# the whole set is stored per object as six rows, `FLOW_PRED_VIEW_SEL`. Testing reads single
# **frames** — OGC segments one point cloud, without any flow — every view once (frame 1 of the
# official test pairs `TEST_VIEW_SEL`).

# %%
print("training pairs (i, j):", TRAIN_VIEW_SEL, "->", len(ds.pairs("train")), "pairs")
print("flow rows per object: ", FLOW_PRED_VIEW_SEL)
print("test pairs (frame 1 is scored):", TEST_VIEW_SEL, "->", len(ds.frames("test")), "test frames")

# %% [markdown]
# ## How much is the base?
#
# Two numbers to remember for everything that follows: how many parts an object has, and how
# much of it is base. The largest part of a frame, usually its base, often holds more than half
# of the points — so a "segmentation" that puts *every* point in one segment already finds one
# object per frame (notebook 1 scores it).

# %%
test = list(ds.frames("test"))
share = np.array([np.bincount(f["segm"]).max() / len(f["segm"]) for f in test])
fig, axes = plt.subplots(1, 2, figsize=(9, 3))
axes[0].bar(range(2, 6), np.bincount(n_parts["test"], minlength=6)[2:], color="C0")
axes[0].set_xlabel("parts per object (base included)")
axes[0].set_ylabel("test objects")
axes[1].hist(share, bins=np.linspace(0, 1, 21), color="C0")
axes[1].axvline(0.5, color="k", ls=":", lw=1)
axes[1].set_xlabel("share of the points in the largest part")
axes[1].set_ylabel("test frames")
plt.tight_layout()
plt.show()
one = baselines.evaluate("one_segment", test)
print(
    f"largest part > half of the frame in {100 * np.mean(share > 0.5):.0f} % of the test frames; "
    f"every point in one segment scores F1 {100 * one['F1']:.1f} %"
)

# %% [markdown]
# **Figure.** Left: most test objects have two to four parts. Right: in most frames one part
# (usually the base) holds more than half of the points.
#
# ## The layout on disk
#
# `sapien_tiny` is written exactly as the official SAPIEN files, so the official loaders read it
# and `open_dataset` reads real SAPIEN folders:
#
# | file | content |
# |---|---|
# | `meta.json` | the object ids of each split |
# | `data/%06d.npz` | `pc` (4, 512, 3): the four views, each in its camera's frame |
# | | `segm` (4, 512): part ids 1..P |
# | | `trans`: camera poses `'cam'` (4, 4, 4) and each part's poses (4, 4, 4), a pickle |
# | `flow_preds/<name>/%06d.npy` | (6, 512, 3): an estimated flow, the six rows of `FLOW_PRED_VIEW_SEL` |
#
# A pickle can run code when it is read, so `open_dataset` refuses `trans` unless told
# (`allow_pickle=True`); the bundled sets, written by `ogc_ref`, are read with it on.

# %%
root = paths.tiny_data() / "sapien_tiny"
meta = json.loads((root / "meta.json").read_text())
print({s: f"{len(v)} ids, {v[0]}..{v[-1]}" for s, v in meta.items()})
with np.load(root / "data" / f"{obj:06d}.npz", allow_pickle=True) as z:
    raw = {k: z[k] for k in z.files}
trans = raw["trans"].item()
print(
    {k: v.shape for k, v in raw.items() if k != "trans"}, "| trans:", {k: v.shape for k, v in trans.items()}
)

# %% [markdown]
# ## Verification
#
# The flow formula above, written in NumPy from the stored poses, against the reader's
# ground-truth flow for every pair of this object; and the recorded cases of the official label
# utilities (`compress_label_id`, `segm_to_mask`) through `ogc_ref.golden`.


# %%
def flow_from_poses(pc, segm, trans, i, j):
    """m(x) = C_j^-1 T_pj T_pi^-1 C_i x - x for every point x (part ids segm) of view i."""
    cam, out = trans["cam"], np.zeros(pc.shape)
    for p in np.unique(segm):
        M = np.linalg.inv(cam[j]) @ trans[p][j] @ np.linalg.inv(trans[p][i]) @ cam[i]
        x = pc[segm == p].astype(np.float64)
        out[segm == p] = x @ M[:3, :3].T + M[:3, 3] - x
    return out


dev = 0.0
for k, (i, j) in enumerate(TRAIN_VIEW_SEL):
    p = pairs[3 * OBJECT + k]
    dev = max(
        dev,
        np.abs(flow_from_poses(raw["pc"][i], raw["segm"][i], trans, i, j) - p["flow1"]).max(),
        np.abs(flow_from_poses(raw["pc"][j], raw["segm"][j], trans, j, i) - p["flow2"]).max(),
    )
GOLDEN = paths.tiny_data() / "golden" / "official"
rows = [
    r
    for c in gformat.load_manifest(GOLDEN)["cases"]
    if c["op"] == "data_util_labels"
    for r in gcheck.check_case(c, gformat.load_case(GOLDEN, c))
]
print(
    f"flow from the poses vs the reader: max |difference| {dev:.1e}; "
    f"official label utilities: {sum(r.ok for r in rows)} of {len(rows)} outputs agree"
)

# %%
assert dev < 1e-5 and len(rows) >= 8 and all(r.ok for r in rows)
assert np.median(landing) > 0.3 * np.median(spacing)  # no point correspondence between views
assert (onehot.argmax(1) == segm).all() and np.array_equal(viz.match_labels(segm, slots), segm)
assert np.mean(share > 0.5) > 0.5  # the base holds more than half the points in most frames
assert all(min(c) >= 2 for c in n_parts.values())  # every object has a base and a moving part
assert np.mean([2 <= c <= 4 for c in n_parts["test"]]) > 0.5  # most test objects: two to four parts
assert all(np.bincount(s).argmax() == 1 for s in data["segm"])  # part 1 (blue), the base, is the largest
assert set(arm_parts) <= {2, 3, 4} and np.mean(np.array(arm_parts) == 2) > 0.5  # arms: mostly 2 parts
print("all checks passed")

# %% [markdown]
# ## Exercises
#
# 1. Draw the flow of the pair of views (2, 3) of the same object (`pairs[3 * OBJECT + 2]`).
#    Before you run it: will the base's arrows be longer or shorter than the lids'? *Hint:* the
#    base moves with the camera only; compare `speed` per part.
# 2. Set `OBJECT` to another train object with four or five parts (see the first printout) and
#    rerun. Which parts are hard to tell apart by eye in a single frame, and which only by their
#    motion?
# 3. The flow of a part is one rigid motion. Fit it with `np.linalg.lstsq` on
#    `[x, 1] -> x + m(x)` for the points of one part, and check that the residual is at
#    rounding level; then fit all points at once and see the residual grow. *Hint:* this is the
#    idea of the dynamic loss (notebook 5).
