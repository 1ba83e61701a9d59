"""Direct supervision of SBL's matching distribution (issue 20, lever a).

The paper trains the stereo matcher only through the fused depth (the depth
BCE on ``softmax(mono + log stereo)``).  There the matcher's gradient is
small and mixed with the mono one: on the demo world the trained matcher
ended with constant scores (median sigma = the spread of a uniform
distribution over its hypotheses).  Multi-view-stereo networks supervise
their cost volume itself; this loss does that for every round of SBL:

for every round r and every object pixel p of that round whose in-box LiDAR
depth ``d`` (the instance losses' ``D_gt``, :func:`object_cell_depth`) lies
inside the round's hypotheses ``h_0 < ... < h_{L-1}``, the target is the
two-hot distribution of ``d`` over its neighbours,
``t_j = (h_{j+1} - d) / (h_{j+1} - h_j)``, ``t_{j+1} = 1 - t_j`` (its
expectation is exactly ``d``), and the loss is the cross-entropy
``-sum_l t_l log S_r[p, l]``.  The loss of a round is the mean over its
supervised pixels; the rounds' losses are summed (as cascade MVS sums its
stages).  Pixels outside a round's range (a later round that lost the
depth) and pixels without LiDAR give no term; a round without supervised
pixels gives 0.

The gradient reaches the matching logits, hence the matcher and both frames'
stereo features; the hypotheses, the pixel selection and ``d`` are constants.
"""
from __future__ import annotations

from typing import Dict, List, Optional, Sequence, Union

import torch
from mmengine.model import BaseModule
from torch import Tensor

from iabev_plugin.registry import MODELS
from iabev_plugin.structures.depth_bins import DEFAULT_DEPTH_BINS, DepthBins
from iabev_plugin.structures.object_pixels import ObjectPixels
from .instance_depth_loss import object_cell_depth

__all__ = ['two_hot_targets', 'stereo_matching_loss', 'StereoMatchingLoss']


def two_hot_targets(depth: Tensor, hyps: Tensor):
    """Soft labels of ``depth`` over increasing hypotheses.

    Args:
        depth: (P,) target depth of every pixel.
        hyps: (P, L) strictly increasing hypotheses of every pixel.

    Returns:
        ``target`` (P, L), two-hot weights summing to 1 with
        ``(target * hyps).sum(1) == depth`` where ``inside``; and ``inside``
        (P,) bool, ``hyps[:, 0] <= depth <= hyps[:, -1]`` (rows outside are
        all zero).
    """
    num_l = hyps.shape[1]
    inside = (depth >= hyps[:, 0]) & (depth <= hyps[:, -1])
    j1 = torch.searchsorted(hyps.contiguous(), depth[:, None].contiguous()
                            ).clamp(1, num_l - 1)
    j0 = j1 - 1
    h0, h1 = hyps.gather(1, j0), hyps.gather(1, j1)
    w1 = ((depth[:, None] - h0) / (h1 - h0)).clamp(0, 1)
    target = torch.zeros_like(hyps)
    target.scatter_(1, j0, 1 - w1)
    target.scatter_add_(1, j1, w1)
    return target * inside[:, None].to(target.dtype), inside


def stereo_matching_loss(record: Sequence[dict], depth: Tensor,
                         valid: Tensor) -> Tensor:
    """Sum over rounds of the mean two-hot cross-entropy (module doc).

    Args:
        record: SBL's per-round records (``object_pixel`` (P_r,),
            ``hypotheses`` (P_r, L_r), ``log_prob`` (P_r, L_r) with graph).
        depth: (P,) GT depth of every object pixel.
        valid: (P,) bool, pixels with a usable GT depth.

    Returns:
        A scalar (zero, still connected to every ``log_prob``, when nothing
        is supervised).
    """
    total = depth.new_zeros(())
    for rec in record:
        log_prob = rec['log_prob']
        idx = rec['object_pixel']
        d = depth[idx].to(log_prob.dtype)
        target, inside = two_hot_targets(d, rec['hypotheses'].to(
            log_prob.dtype))
        use = inside & valid[idx]
        ce = -(target * log_prob).sum(1)
        n = use.sum()
        total = total + torch.where(use, ce, torch.zeros_like(ce)).sum() / \
            n.clamp(min=1).to(ce.dtype)
    return total


@MODELS.register_module()
class StereoMatchingLoss(BaseModule):
    """Cross-entropy of every SBL round's matching distribution against the
    LiDAR depth of the object pixels (module docstring).

    Args:
        depth_bins: ``[start, stop, step]``: a LiDAR depth outside
            ``[start, stop)`` gives no term (as in the depth losses).
        loss_weight: lambda of the term.
        match_gt_box: see :func:`object_cell_depth`.
        init_cfg: mmengine init config (no weights).

    ``forward(stereo (SBL's output dict), objects, gt_depth (B*N, H*s, W*s),
    gt_depth_box (B*N, H*s, W*s)) -> dict(loss_stereo=...)``.
    """

    def __init__(self, depth_bins: Sequence[float] = DEFAULT_DEPTH_BINS,
                 loss_weight: float = 1.0, match_gt_box: bool = True,
                 init_cfg: Optional[Union[dict, List[dict]]] = None) -> None:
        super().__init__(init_cfg=init_cfg)
        if not loss_weight >= 0:
            raise ValueError(f'StereoMatchingLoss.loss_weight: expected >= 0, '
                             f'got {loss_weight}')
        self.bins = DepthBins.of(depth_bins)
        self.loss_weight = float(loss_weight)
        self.match_gt_box = bool(match_gt_box)

    def forward(self, stereo: Dict, objects: ObjectPixels, gt_depth: Tensor,
                gt_depth_box: Tensor) -> Dict[str, Tensor]:
        record = stereo.get('record') or []
        logits = stereo['stereo_logits']
        if not record:
            # no round ran (no pixel, no baseline): a zero still connected
            return dict(loss_stereo=logits.sum() * 0.0)
        with torch.no_grad():
            d = object_cell_depth(objects, gt_depth, gt_depth_box,
                                  self.match_gt_box).to(logits.device)
            _, valid = self.bins.index(d)
        loss = stereo_matching_loss(record, d.to(logits.dtype), valid)
        return dict(loss_stereo=self.loss_weight * loss)

    def extra_repr(self) -> str:
        return (f'loss_weight={self.loss_weight}, '
                f'match_gt_box={self.match_gt_box}')
