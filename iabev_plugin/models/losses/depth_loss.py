"""BEVDepth's depth supervision: binary cross-entropy over depth bins.

Targets: the LiDAR depth map of the augmented image (B*N, H, W), 0 where no
point projects, is reduced to the feature grid by taking, in every
``stride x stride`` patch, the *nearest* valid depth (min over non-zero
pixels; the nearest surface occludes the rest).  A cell whose depth ``d``
satisfies ``start <= d < stop`` gets the one-hot target of bin
``floor((d - start) / step)`` (bin k covers ``[start + k step,
start + (k+1) step)``); cells without depth or outside the range are
ignored.  The loss is the BCE summed over bins and averaged over supervised
cells, computed in float32 even inside ``torch.autocast``.
"""
from __future__ import annotations

from typing import Sequence, Tuple

import torch
import torch.nn as nn
import torch.nn.functional as F

from iabev_plugin.registry import MODELS
from iabev_plugin.structures.depth_bins import (DEFAULT_DEPTH_BINS,
                                                depth_bins_to_centers,
                                                depth_to_bin_index,
                                                num_depth_bins)

# largest probability below 1 that float32 resolves well: keeps log(1 - p) and
# its gradient finite when the softmax saturates
PROB_EPS = 1e-7
_PRED_TYPES = ('logits', 'probs')


def downsample_depth_min(gt_depth: torch.Tensor, stride: int) -> torch.Tensor:
    """Nearest valid depth of every ``stride x stride`` patch.

    Args:
        gt_depth: (M, H, W) depth in metres, values <= 0 mean "no point".
        stride: patch size; H and W must be multiples of it.

    Returns:
        (M, H / stride, W / stride), 0 where the patch has no valid depth.
    """
    if gt_depth.dim() != 3:
        raise ValueError(f'gt_depth: expected (M, H, W), got '
                         f'{tuple(gt_depth.shape)}')
    m, h, w = gt_depth.shape
    if h % stride or w % stride:
        raise ValueError(f'gt_depth: size {h}x{w} is not a multiple of the '
                         f'downsample stride {stride}')
    depth = gt_depth.float()
    depth = torch.where(depth > 0, depth, torch.full_like(depth, float('inf')))
    depth = depth.view(m, h // stride, stride, w // stride, stride)
    depth = depth.amin(dim=(2, 4))
    return torch.where(torch.isinf(depth), torch.zeros_like(depth), depth)


def depth_bin_targets(gt_depth: torch.Tensor,
                      depth_bins: Sequence[float] = DEFAULT_DEPTH_BINS,
                      downsample: int = 16
                      ) -> Tuple[torch.Tensor, torch.Tensor]:
    """One-hot bin targets of the feature grid.

    Args:
        gt_depth: (M, H, W) or (B, N, H, W) LiDAR depth of the augmented
            images, 0 = no point.
        depth_bins: ``[start, stop, step]``.
        downsample: feature stride.

    Returns:
        ``target`` (M, D, h, w) float32 one-hot (all zeros where ignored) and
        ``valid`` (M, h, w) bool, with h = H / downsample, w = W / downsample.
    """
    if gt_depth.dim() == 4:
        gt_depth = gt_depth.flatten(0, 1)
    depth = downsample_depth_min(gt_depth, downsample)
    index, valid = depth_to_bin_index(depth, depth_bins)
    target = torch.zeros(depth.shape[0], num_depth_bins(depth_bins),
                         *depth.shape[1:], device=depth.device)
    target.scatter_(1, index.unsqueeze(1), valid.unsqueeze(1).float())
    return target, valid


def depth_bce_loss(depth_pred: torch.Tensor,
                   gt_depth: torch.Tensor,
                   depth_bins: Sequence[float] = DEFAULT_DEPTH_BINS,
                   downsample: int = 16,
                   pred_type: str = 'logits') -> torch.Tensor:
    """Unweighted BEVDepth depth loss (float32 scalar).

    Args:
        depth_pred: (M, D, h, w) depth logits (softmax over D is taken here)
            or, with ``pred_type='probs'``, the per-bin probabilities.
        gt_depth: (M, H, W) or (B, N, H, W) LiDAR depth, 0 = no point, with
            ``H = h * downsample``, ``W = w * downsample``.
        depth_bins: ``[start, stop, step]``; D must match.
        downsample: feature stride.
        pred_type: ``'logits'`` or ``'probs'``.

    Returns:
        ``sum_{cells, bins} BCE / max(1, #supervised cells)``.  The probs path
        is ``F.binary_cross_entropy`` (BEVDepth's exact loss, logs clamped at
        -100).  The logits path takes ``log p`` from ``log_softmax`` (exact
        where ``p`` underflows) and ``log(1 - p)`` with ``p`` clamped below
        ``1 - PROB_EPS`` so that a saturated softmax keeps finite gradients.
    """
    if pred_type not in _PRED_TYPES:
        raise ValueError(f'pred_type: expected one of {_PRED_TYPES}, got '
                         f'{pred_type!r}')
    if depth_pred.dim() != 4:
        raise ValueError(f'depth_pred: expected (M, D, h, w), got '
                         f'{tuple(depth_pred.shape)}')
    if gt_depth.dim() == 4:
        gt_depth = gt_depth.flatten(0, 1)
    m, d, h, w = depth_pred.shape
    expected = (m, h * downsample, w * downsample)
    if tuple(gt_depth.shape) != expected:
        raise ValueError(f'gt_depth: expected {expected} for depth_pred '
                         f'{tuple(depth_pred.shape)} and downsample '
                         f'{downsample}, got {tuple(gt_depth.shape)}')
    if d != num_depth_bins(depth_bins):
        raise ValueError(f'depth_pred: {d} bins, but depth_bins '
                         f'{list(depth_bins)} give {num_depth_bins(depth_bins)}')
    # float32 regardless of an enclosing autocast: the BCE sums over 112 bins
    # and log(1 - p) of a near-one probability is lost in half precision.
    with torch.autocast(device_type=depth_pred.device.type, enabled=False):
        target, valid = depth_bin_targets(gt_depth, depth_bins, downsample)
        pred = depth_pred.float()
        if pred_type == 'logits':
            log_p = torch.log_softmax(pred, dim=1)
            prob = log_p.exp().clamp(max=1.0 - PROB_EPS)
            bce = -(target * log_p + (1.0 - target) * torch.log1p(-prob))
        else:
            bce = F.binary_cross_entropy(pred, target, reduction='none')
        # mask instead of boolean indexing: no host sync, empty case stays 0
        mask = valid.unsqueeze(1).to(bce.dtype)
        return (bce * mask).sum() / valid.sum().clamp(min=1).to(bce.dtype)


@MODELS.register_module()
class DepthBCELoss(nn.Module):
    """Registered wrapper of :func:`depth_bce_loss` times ``loss_weight``.

    Args:
        loss_weight: BEVDepth uses 3.0.
        depth_bins: ``[start, stop, step]``.
        downsample: feature stride of the depth prediction.
        pred_type: ``'logits'`` (default; DepthNet's ``depth_logits``) or
            ``'probs'`` (softmax already applied).

    ``forward(depth_pred (M, D, h, w), gt_depth (M, H, W) | (B, N, H, W))``
    -> float32 scalar.
    """

    def __init__(self, loss_weight: float = 3.0,
                 depth_bins: Sequence[float] = DEFAULT_DEPTH_BINS,
                 downsample: int = 16, pred_type: str = 'logits') -> None:
        super().__init__()
        if pred_type not in _PRED_TYPES:
            raise ValueError(f'DepthBCELoss.pred_type: expected one of '
                             f'{_PRED_TYPES}, got {pred_type!r}')
        self.loss_weight = float(loss_weight)
        self.depth_bins = tuple(float(v) for v in depth_bins)
        self.num_bins = num_depth_bins(self.depth_bins)
        self.downsample = int(downsample)
        self.pred_type = pred_type

    def forward(self, depth_pred: torch.Tensor,
                gt_depth: torch.Tensor) -> torch.Tensor:
        return self.loss_weight * depth_bce_loss(
            depth_pred, gt_depth, self.depth_bins, self.downsample,
            self.pred_type)

    def extra_repr(self) -> str:
        return (f'loss_weight={self.loss_weight}, depth_bins={self.depth_bins}, '
                f'downsample={self.downsample}, pred_type={self.pred_type!r}')
