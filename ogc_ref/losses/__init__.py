"""OGC losses (paper Section 3.2, official losses/*.py), differentiable with autograd.

One idea per module: `dynamic` (eq. 1), `smooth` (eq. 2), `invariance` (eq. 3), `regularisers`
(entropy, rank), `supervised` (OGC_sup), `flow` (FlowStep3D self-supervision), `ogc` (the total
unsupervised loss), `_prims` (the hot primitives). Where the paper and the official code differ,
the code is followed; see each docstring and docs/losses.md.
"""

from .dynamic import dynamic_loss, fit_object_motions
from .flow import chamfer_loss, flow_ballq_loss, flow_knn_loss, flow_smooth_loss, flowstep3d_unsup_loss
from .invariance import invariance_loss
from .ogc import ogc_unsup_loss
from .regularisers import entropy_loss, rank_loss
from .smooth import ballq_loss, knn_loss, neighbour_mask_distance, smooth_loss
from .supervised import supervised_mask_loss, supervised_match

__all__ = [
    "ballq_loss",
    "chamfer_loss",
    "dynamic_loss",
    "entropy_loss",
    "fit_object_motions",
    "flow_ballq_loss",
    "flow_knn_loss",
    "flow_smooth_loss",
    "flowstep3d_unsup_loss",
    "invariance_loss",
    "knn_loss",
    "neighbour_mask_distance",
    "ogc_unsup_loss",
    "rank_loss",
    "smooth_loss",
    "supervised_mask_loss",
    "supervised_match",
]
