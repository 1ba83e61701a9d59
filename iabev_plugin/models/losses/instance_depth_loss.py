"""IA-BEV's Instance-Aware Supervision (paper, "Structural Priors Mining").

For every parsed object i (an :class:`~iabev_plugin.structures.ObjectPixels`
object of frame T) with pixels j:

* prediction: ``D̂_i[j] = sum_k d[k] softmax(logits)[k]`` with the bin centres
  ``d[k] = start + (k + 0.5) step`` (:func:`depth_bins_to_centers`);
* ground truth ``D_gt_i[j]``: the LiDAR depths of points inside GT 3D boxes
  (``gt_depth_box >= 0``; with ``match_gt_box`` and a known ``gt_index``
  only points of the object's own box) that fall on the object's pixels.  On
  the feature grid a cell takes the *nearest* such point of its
  ``stride x stride`` patch (the dense BEVDepth target's min-pool,
  :func:`downsample_depth_min`, on the masked patches of the object cells).
  Cells whose depth lies outside ``[start, stop)`` cannot be scattered into a
  bin and are left out, as the dense loss leaves them out;
* ``M'_i`` = cells of object i with a GT depth; objects with ``M'_i = 0`` are
  excluded, N' objects remain;
* target ``d_gt_i``: the GT depths are scattered into the depth bins and only
  those of the bin with the most votes are averaged (ties: the nearer bin),
  which discards calibration outliers;
* ``L_abs = 1/N' sum_i 1/M'_i sum_j (d_gt_i - D̂_i[j])^2`` and
  ``L_rel = 1/N' sum_i 1/M'_i sum_j ((d_gt_i - D̂_i[j]) - (d_gt_i - D_gt_i[j]))^2``
  (algebraically ``(D_gt_i[j] - D̂_i[j])^2``; computed as written).

Everything is a scatter/segment op over the flat object ids; the math runs in
float32 (float64 inputs stay float64) even inside ``torch.autocast``.
N' = 0 gives zero losses that still reach ``depth_logits`` with zero, finite
gradients.
"""
from __future__ import annotations

from typing import Dict, List, Optional, Sequence, Tuple, Union

import torch
from mmengine.model import BaseModule

from iabev_plugin.registry import MODELS
from iabev_plugin.structures.depth_bins import (DEFAULT_DEPTH_BINS,
                                                depth_bins_to_centers,
                                                depth_to_bin_index,
                                                num_depth_bins)
from iabev_plugin.structures.object_pixels import ObjectPixels
from .depth_loss import downsample_depth_min

# paper, "Implementation Details": lambda_3 (abs) and lambda_4 (rel)
DEFAULT_ABS_WEIGHT = 0.5
DEFAULT_REL_WEIGHT = 2.0
# readings of L_rel and of the loss unit (docs/readings.md)
REL_READINGS = ('as_printed', 'instance_offset')
# the unit of the errors: metres (as printed), depth-bin steps, relative
# ((d_hat - d) / d_gt: a 1 m error at 50 m weighs what 0.1 m weighs at 5 m)
# or log depth (log d_hat - log d)
UNITS = ('metre', 'bin', 'relative', 'log')
# the penalty of an error r: r^2 (as printed), Huber (quadratic below
# ``huber_delta``, linear above) or |r|
PENALTIES = ('square', 'huber', 'l1')
# floor of a predicted depth before its log (m; bin centres start >= 0.5 m)
_LOG_MIN_DEPTH = 1e-3


def _flat_maps(objects: ObjectPixels, gt_depth: torch.Tensor,
               gt_depth_box: torch.Tensor
               ) -> Tuple[torch.Tensor, torch.Tensor]:
    """Validate and flatten (B, N, H, W) maps to (B*N, H, W)."""
    expected = (objects.num_images,) + objects.img_hw
    maps = []
    for name, t in (('gt_depth', gt_depth), ('gt_depth_box', gt_depth_box)):
        if t.dim() == 4:
            t = t.flatten(0, 1)
        if tuple(t.shape) != expected:
            raise ValueError(f'{name}: expected {expected} (objects: '
                             f'{objects.num_images} images, grid '
                             f'{objects.feat_hw} x stride {objects.stride}), '
                             f'got {tuple(t.shape)}')
        maps.append(t)
    if maps[1].is_floating_point() or maps[1].dtype == torch.bool:
        raise ValueError(f'gt_depth_box: expected integer box indices, got '
                         f'{maps[1].dtype}')
    return maps[0], maps[1]


def object_cell_depth(objects: ObjectPixels, gt_depth: torch.Tensor,
                      gt_depth_box: torch.Tensor, match_gt_box: bool = True
                      ) -> torch.Tensor:
    """GT depth ``D_gt`` of every object pixel (before the range check).

    Args:
        objects: object pixel sets of frame T (P pixels).
        gt_depth: (B*N, H, W) or (B, N, H, W) LiDAR depth, 0 = no point.
        gt_depth_box: same shape, int, GT box index of the pixel's point, -1.
        match_gt_box: an object with ``gt_index >= 0`` only takes points of
            its own box; others take points of any box.

    Returns:
        (P,) float32 nearest in-box point depth of each pixel's cell, 0 where
        the cell has none.
    """
    depth, box = _flat_maps(objects, gt_depth, gt_depth_box)
    s = objects.stride
    h, w = objects.feat_hw
    # the s x s patch of every object cell only (P, s, s): no dense pass
    img = objects.pixel_image()
    y, x = objects.pixel_yx()
    depth = depth.reshape(-1, h, s, w, s)[img, y, :, x, :]
    box = box.reshape(-1, h, s, w, s)[img, y, :, x, :]
    if match_gt_box:
        want = objects.gt_index[objects.object_id][:, None, None]
        in_box = torch.where(want >= 0, box == want, box >= 0)
    else:
        in_box = box >= 0
    masked = torch.where(in_box, depth, torch.zeros_like(depth))
    return downsample_depth_min(masked, s).view(-1)


def max_vote_depth(depth: torch.Tensor, object_id: torch.Tensor,
                   valid: torch.Tensor, num_objects: int,
                   depth_bins: Sequence[float] = DEFAULT_DEPTH_BINS
                   ) -> Tuple[torch.Tensor, torch.Tensor]:
    """The paper's per-object target: mean depth of the most-voted bin.

    Args:
        depth: (P,) GT depth of every pixel.
        object_id: (P,) int64 object of every pixel.
        valid: (P,) bool, pixels that vote (depth in ``[start, stop)``).
        num_objects: O.
        depth_bins: ``[start, stop, step]``; bin k covers
            ``[start + k step, start + (k + 1) step)``.

    Returns:
        ``target`` (O,) (0 for objects without votes) and ``count`` (O,)
        int64 number of votes ``M'_i``.  Ties between bins go to the nearer
        (lower) bin.
    """
    num_bins = num_depth_bins(depth_bins)
    index, in_range = depth_to_bin_index(depth, depth_bins)
    valid = valid & in_range
    slot = (object_id * num_bins + index)[valid]
    votes = torch.zeros(num_objects * num_bins, dtype=torch.int64,
                        device=depth.device)
    votes.index_add_(0, slot, torch.ones_like(slot))
    sums = torch.zeros(num_objects * num_bins, dtype=depth.dtype,
                       device=depth.device)
    sums.index_add_(0, slot, depth[valid])
    votes = votes.view(num_objects, num_bins)
    sums = sums.view(num_objects, num_bins)
    # unique maximum: more votes first, then the lower bin
    nearer = torch.arange(num_bins - 1, -1, -1, device=depth.device)
    best = (votes * num_bins + nearer).argmax(dim=1, keepdim=True) \
        if num_objects else torch.zeros(0, 1, dtype=torch.int64,
                                        device=depth.device)
    best_votes = votes.gather(1, best)[:, 0]
    target = sums.gather(1, best)[:, 0] / best_votes.clamp(min=1).to(sums)
    return target, votes.sum(dim=1)


def instance_depth_loss(depth_logits: torch.Tensor, objects: ObjectPixels,
                        gt_depth: torch.Tensor, gt_depth_box: torch.Tensor,
                        depth_bins: Sequence[float] = DEFAULT_DEPTH_BINS,
                        match_gt_box: bool = True,
                        rel_reading: str = 'as_printed',
                        unit: str = 'metre', penalty: str = 'square',
                        huber_delta: float = 1.0
                        ) -> Tuple[torch.Tensor, torch.Tensor]:
    """Unweighted ``(L_abs, L_rel)`` (module docstring).

    Args:
        depth_logits: (B*N, D, H, W) depth logits on the objects' grid.
        objects: :class:`ObjectPixels` of frame T (P pixels, O objects).
        gt_depth: (B*N, H*s, W*s) (or (B, N, ...)) LiDAR depth, 0 = none.
        gt_depth_box: same shape, int64 GT box index, -1 none.
        depth_bins: ``[start, stop, step]``; D must match.
        match_gt_box: see :func:`object_cell_depth`.
        rel_reading: ``'as_printed'``, the paper's formula
            ``((d_gt_i - D̂_j) - (d_gt_i - D_gt_j))^2``, which reduces to the
            per-pixel ``(D_gt_j - D̂_j)^2``; or ``'instance_offset'``,
            ``((d̂_i - D̂_j) - (d_gt_i - D_gt_j))^2`` with ``d̂_i`` the mean
            predicted depth of object i's supervised pixels: depths relative
            to the instance (``docs/readings.md``, "L_rel").
        unit: ``'metre'`` (errors in metres), ``'bin'`` (in depth-bin
            steps: every depth divided by the bin step), ``'relative'``
            (both residuals divided by the object's target ``d_gt_i``: the
            error ``(d_gt_i - D̂_j) / d_gt_i``, so far objects do not
            dominate) or ``'log'`` (every depth replaced by its log: the
            error ``log d_gt_i - log D̂_j``; L_rel's offsets in log depth).
        penalty: ``'square'`` (r^2, as printed), ``'huber'`` (Huber with
            ``huber_delta`` in the unit of ``unit``: r^2 / 2 below it, linear
            above; bounded gradient) or ``'l1'`` (|r|).

    Returns:
        Two scalars of dtype ``promote(depth_logits.dtype, float32)``.
    """
    if depth_logits.dim() != 4:
        raise ValueError(f'depth_logits: expected (B*N, D, H, W), got '
                         f'{tuple(depth_logits.shape)}')
    m, d, h, w = depth_logits.shape
    if m != objects.num_images or (h, w) != tuple(objects.feat_hw):
        raise ValueError(f'depth_logits: expected ({objects.num_images}, D, '
                         f'{objects.feat_hw[0]}, {objects.feat_hw[1]}) for '
                         f'the objects, got {tuple(depth_logits.shape)}')
    if d != num_depth_bins(depth_bins):
        raise ValueError(f'depth_logits: {d} bins, but depth_bins '
                         f'{list(depth_bins)} give {num_depth_bins(depth_bins)}')
    if rel_reading not in REL_READINGS:
        raise ValueError(f'instance_depth_loss.rel_reading: expected one of '
                         f'{REL_READINGS}, got {rel_reading!r}')
    if unit not in UNITS:
        raise ValueError(f'instance_depth_loss.unit: expected one of {UNITS}, '
                         f'got {unit!r}')
    if penalty not in PENALTIES:
        raise ValueError(f'instance_depth_loss.penalty: expected one of '
                         f'{PENALTIES}, got {penalty!r}')
    if not huber_delta > 0:
        raise ValueError(f'instance_depth_loss.huber_delta: expected > 0, got '
                         f'{huber_delta}')
    dtype = torch.promote_types(depth_logits.dtype, torch.float32)
    with torch.autocast(device_type=depth_logits.device.type, enabled=False):
        with torch.no_grad():
            gt = object_cell_depth(objects, gt_depth, gt_depth_box,
                                   match_gt_box).to(dtype)
            _, valid = depth_to_bin_index(gt, depth_bins)
            target, count = max_vote_depth(gt, objects.object_id, valid,
                                           objects.num_objects, depth_bins)
        # (P, D) logits of the object pixels without copying the whole map
        cell = objects.pixel_index % (h * w)
        logits = depth_logits.flatten(2)[objects.pixel_image(), :, cell]
        prob = torch.softmax(logits.to(dtype), dim=1)
        centers = depth_bins_to_centers(depth_bins, device=prob.device,
                                        dtype=dtype)
        pred = prob @ centers                                          # D̂ (P,)
        d_gt = target[objects.object_id]
        scale = None
        if unit == 'bin':
            step = float(depth_bins[2])
            pred, gt, d_gt = pred / step, gt / step, d_gt / step
        elif unit == 'log':
            # invalid pixels (gt 0, object target 0) are masked below
            pred = pred.clamp_min(_LOG_MIN_DEPTH).log()
            gt = gt.clamp_min(_LOG_MIN_DEPTH).log()
            d_gt = d_gt.clamp_min(_LOG_MIN_DEPTH).log()
        elif unit == 'relative':
            scale = d_gt.clamp_min(_LOG_MIN_DEPTH)

        def cost(r):
            if scale is not None:
                r = r / scale
            if penalty == 'square':
                return r ** 2
            if penalty == 'l1':
                return r.abs()
            return torch.nn.functional.huber_loss(
                r, torch.zeros_like(r), reduction='none', delta=huber_delta)

        zero = torch.zeros_like(pred)
        denom = count.clamp(min=1).to(dtype)
        abs_term = torch.where(valid, cost(d_gt - pred), zero)
        if rel_reading == 'as_printed':
            rel_term = torch.where(valid, cost((d_gt - pred) - (d_gt - gt)),
                                   zero)
        else:
            inst_pred = torch.zeros(objects.num_objects, dtype=dtype,
                                    device=pred.device).index_add(
                0, objects.object_id, torch.where(valid, pred, zero)) / denom
            rel_term = torch.where(
                valid, cost((inst_pred[objects.object_id] - pred)
                            - (d_gt - gt)), zero)
        used = (count > 0).to(dtype)                                  # O'
        num_used = used.sum().clamp(min=1)
        losses = []
        for term in (abs_term, rel_term):
            per_obj = torch.zeros(objects.num_objects, dtype=dtype,
                                  device=pred.device)
            per_obj = per_obj.index_add(0, objects.object_id, term)
            losses.append((per_obj / denom * used).sum() / num_used)
    return losses[0], losses[1]


@MODELS.register_module()
class InstanceDepthLoss(BaseModule):
    """The paper's absolute and relative instance depth losses, weighted.

    Args:
        depth_bins: ``[start, stop, step]`` of the depth logits.
        loss_abs_weight: lambda_3 (0.5 in the paper).
        loss_rel_weight: lambda_4 (2.0 in the paper).
        match_gt_box: an object matched to a GT box (``gt_index >= 0``) only
            takes LiDAR points of that box; unmatched objects take points of
            any GT box.
        rel_reading: ``'as_printed'`` or ``'instance_offset'``
            (:func:`instance_depth_loss`).
        unit: ``'metre'`` (paper), ``'bin'``, ``'relative'`` or ``'log'``
            (:func:`instance_depth_loss`).  Why the last two: in metres the
            squared error of a far object dominates, and L_abs's gradient on
            the shared depth net was ~25 against ~7 for all detection losses
            (issue 20).
        penalty: ``'square'`` (paper), ``'huber'`` or ``'l1'``: a robust
            penalty bounds the gradient of the large errors of a wrong
            object depth.
        huber_delta: the Huber threshold, in the unit of ``unit``.
        init_cfg: mmengine init config (no weights).

    ``forward(depth_logits (B*N, D, H, W), objects, gt_depth (B*N, H*s, W*s),
    gt_depth_box (B*N, H*s, W*s)) -> dict(loss_abs=..., loss_rel=...)``;
    ``objects`` must be frame T's (the depth maps are frame T's).
    """

    def __init__(self,
                 depth_bins: Sequence[float] = DEFAULT_DEPTH_BINS,
                 loss_abs_weight: float = DEFAULT_ABS_WEIGHT,
                 loss_rel_weight: float = DEFAULT_REL_WEIGHT,
                 match_gt_box: bool = True,
                 rel_reading: str = 'as_printed',
                 unit: str = 'metre', penalty: str = 'square',
                 huber_delta: float = 1.0,
                 init_cfg: Optional[Union[dict, List[dict]]] = None) -> None:
        super().__init__(init_cfg=init_cfg)
        self.depth_bins = tuple(float(v) for v in depth_bins)
        self.num_bins = num_depth_bins(self.depth_bins)
        self.loss_abs_weight = float(loss_abs_weight)
        self.loss_rel_weight = float(loss_rel_weight)
        self.match_gt_box = bool(match_gt_box)
        if rel_reading not in REL_READINGS or unit not in UNITS:
            raise ValueError(f'InstanceDepthLoss: rel_reading must be one of '
                             f'{REL_READINGS} and unit one of {UNITS}, got '
                             f'{rel_reading!r} and {unit!r}')
        self.rel_reading = rel_reading
        self.unit = unit
        if penalty not in PENALTIES or not huber_delta > 0:
            raise ValueError(f'InstanceDepthLoss: penalty must be one of '
                             f'{PENALTIES} and huber_delta > 0, got '
                             f'{penalty!r} and {huber_delta}')
        self.penalty = penalty
        self.huber_delta = float(huber_delta)

    def forward(self, depth_logits: torch.Tensor, objects: ObjectPixels,
                gt_depth: torch.Tensor,
                gt_depth_box: torch.Tensor) -> Dict[str, torch.Tensor]:
        loss_abs, loss_rel = instance_depth_loss(
            depth_logits, objects, gt_depth, gt_depth_box, self.depth_bins,
            self.match_gt_box, self.rel_reading, self.unit, self.penalty,
            self.huber_delta)
        return dict(loss_abs=self.loss_abs_weight * loss_abs,
                    loss_rel=self.loss_rel_weight * loss_rel)

    def extra_repr(self) -> str:
        return (f'depth_bins={self.depth_bins}, loss_abs_weight='
                f'{self.loss_abs_weight}, loss_rel_weight='
                f'{self.loss_rel_weight}, match_gt_box={self.match_gt_box}, '
                f'rel_reading={self.rel_reading!r}, unit={self.unit!r}, '
                f'penalty={self.penalty!r}, huber_delta={self.huber_delta}')
