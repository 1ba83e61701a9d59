"""Warping of depth hypotheses from frame T to frame T-1 (plane-sweep
"homography") and bilinear sampling of ragged point sets.

Frames and matrices follow ``docs/architecture.md`` (camera-geometry bundle):
``cam2img`` maps a camera point ``(x, y, z, 1)`` to ``(u z, v z, z, 1)`` in the
original image, ``img_aug`` maps ``(u, v, d, 1)`` to the augmented image
``(u', v', d, 1)`` (it acts after the perspective division, keeps ``d`` and
its (u, v) rows do not depend on ``d``),
``cur2prev_cam`` maps camera n at T to camera n at T-1.  An augmented pixel
``(u', v')`` of frame T at depth ``d`` therefore lands in frame T-1 at::

    (u, v)       = inv(img_aug_T) (u', v')          original pixel of T
    (x, y, z, 1) = M (u d, v d, d, 1)               original image of T-1,
                   M = cam2img_T-1 @ cur2prev @ inv(cam2img_T)
    (u_p', v_p') = img_aug_T-1 (x / z, y / z, z)    augmented pixel of T-1

``M (u d, v d, d, 1) = d * M[:3, :3] (u, v, 1) + M[:3, 3]`` is affine in ``d``:
per pixel two 3-vectors give the whole hypothesis ray (what plane-sweep stereo
calls the homography of the fronto-parallel plane at depth ``d``).

Feature maps of stride ``s`` have cell ``(i, j)`` centred at augmented pixel
``((j + 0.5) s - 0.5, (i + 0.5) s - 0.5)`` (the view transformer's
``feature_pixel_centers``), so a pixel ``u`` is at cell coordinate
``(u + 0.5) / s - 0.5``; :func:`bilinear_sample` is ``F.grid_sample(...,
mode='bilinear', padding_mode='zeros', align_corners=False)`` at those
coordinates, for points of different images in one call.
"""
from __future__ import annotations

from typing import Tuple

import torch
from torch import Tensor
from torch.autograd.function import once_differentiable

__all__ = ['cur_to_prev_matrix', 'unaugment_pixels', 'augment_pixels',
           'warp_depth_hypotheses',
           'pixels_to_cells', 'bilinear_sample']

# Points closer than this (m) to the T-1 camera plane, or behind it, have no
# valid projection; they sample zeros.
MIN_PREV_DEPTH = 1e-3


def cur_to_prev_matrix(cam2img_cur: Tensor, cur2prev_cam: Tensor,
                       cam2img_prev: Tensor) -> Tensor:
    """(..., 4, 4) ``cam2img_prev @ cur2prev_cam @ inv(cam2img_cur)``: original
    image T homogeneous ``(u d, v d, d, 1)`` -> original image T-1
    ``(u_p z, v_p z, z, 1)``."""
    return cam2img_prev @ cur2prev_cam @ torch.linalg.inv(cam2img_cur)


def unaugment_pixels(uv: Tensor, img_aug: Tensor) -> Tensor:
    """Augmented pixels (..., P, 2) -> original pixels (..., P, 2) with
    ``inv(img_aug)`` (..., 4, 4) (which keeps ``d``, so any ``d`` will do)."""
    inv = torch.linalg.inv(img_aug)
    return uv @ inv[..., :2, :2].transpose(-1, -2) + inv[..., None, :2, 3]


def augment_pixels(uv: Tensor, img_aug: Tensor) -> Tensor:
    """Original pixels (..., P, 2) -> augmented pixels with ``img_aug``."""
    return (uv @ img_aug[..., :2, :2].transpose(-1, -2)
            + img_aug[..., None, :2, 3])


def warp_depth_hypotheses(uv: Tensor, depth: Tensor, image_index: Tensor,
                          cam2img_cur: Tensor, img_aug_cur: Tensor,
                          cur2prev_cam: Tensor, cam2img_prev: Tensor,
                          img_aug_prev: Tensor) -> Tuple[Tensor, Tensor]:
    """Where pixels of frame T at depth hypotheses appear in frame T-1.

    Args:
        uv: (P, 2) augmented-image pixels ``(u', v')`` of frame T.
        depth: (P, L) depth hypotheses (camera z of frame T, m).
        image_index: (P,) int64 image ``b * N + n`` of every pixel.
        cam2img_cur, img_aug_cur, cur2prev_cam, cam2img_prev, img_aug_prev:
            (I, 4, 4) per image (``I = B * N``).

    Returns:
        uv_prev (P, L, 2) augmented-image pixels of frame T-1 and z_prev
        (P, L) the camera depth there (<= :data:`MIN_PREV_DEPTH`: invalid,
        uv_prev is then NaN-free but meaningless).
    """
    if uv.dim() != 2 or uv.shape[-1] != 2:
        raise ValueError(f'warp_depth_hypotheses: uv expected (P, 2), got '
                         f'{tuple(uv.shape)}')
    if depth.dim() != 2 or depth.shape[0] != uv.shape[0]:
        raise ValueError(f'warp_depth_hypotheses: depth expected '
                         f'({uv.shape[0]}, L), got {tuple(depth.shape)}')
    mat = cur_to_prev_matrix(cam2img_cur, cur2prev_cam, cam2img_prev)
    # per image: original pixel = A uv' + a; ray(d) = d * (R (u, v, 1)) + t
    inv_aug = torch.linalg.inv(img_aug_cur)
    aff = inv_aug[image_index]                                   # (P, 4, 4)
    u0 = (aff[:, :2, :2] @ uv.unsqueeze(-1)).squeeze(-1) + aff[:, :2, 3]
    m = mat[image_index]                                         # (P, 4, 4)
    ray = (m[:, :3, :2] @ u0.unsqueeze(-1)).squeeze(-1) + m[:, :3, 2]
    xyz = depth.unsqueeze(-1) * ray.unsqueeze(1) + m[:, None, :3, 3]
    z = xyz[..., 2]
    safe_z = torch.where(z > MIN_PREV_DEPTH, z, torch.ones_like(z))
    uv_orig = xyz[..., :2] / safe_z.unsqueeze(-1)                # (P, L, 2)
    aug = img_aug_prev[image_index]                              # (P, 4, 4)
    uv_prev = uv_orig @ aug[:, :2, :2].transpose(-1, -2) \
        + (aug[:, None, :2, 2] * z.unsqueeze(-1) + aug[:, None, :2, 3])
    return uv_prev, z


def pixels_to_cells(uv: Tensor, stride: float) -> Tensor:
    """Augmented pixels -> continuous cell coordinates of a stride-``s``
    feature map (cell ``j`` centred at ``(j + 0.5) s - 0.5``)."""
    return (uv + 0.5) / stride - 0.5


def _corners(cells: Tensor, image_index: Tensor, hw: Tuple[int, int]):
    """The four bilinear corners of every point: yields (image (Q, 1), cell
    ``y * W + x`` (Q, 1), weight (Q, 1)) with ``Q = P * L``, zero weight for
    corners outside the map."""
    h, w = hw
    p, num_l, _ = cells.shape
    x, y = cells[..., 0], cells[..., 1]
    x0, y0 = torch.floor(x), torch.floor(y)
    fx, fy = x - x0, y - y0
    x0, y0 = x0.long(), y0.long()
    img = image_index.view(p, 1).expand(p, num_l).reshape(-1, 1)
    for dy, wy in ((0, 1 - fy), (1, fy)):
        for dx, wx in ((0, 1 - fx), (1, fx)):
            xi, yi = x0 + dx, y0 + dy
            inside = (xi >= 0) & (xi < w) & (yi >= 0) & (yi < h)
            cell = yi.clamp(0, h - 1) * w + xi.clamp(0, w - 1)
            yield img, cell.reshape(-1, 1), (wx * wy * inside).reshape(-1, 1)


class _BilinearSample(torch.autograd.Function):
    """Forward: sum of four weighted corner gathers; backward: one
    index_put-accumulate per corner into a single gradient buffer.  Saves
    only the (P, L, 2) coordinates (the corners are recomputed)."""

    @staticmethod
    def forward(ctx, features: Tensor, image_index: Tensor,
                cells: Tensor) -> Tensor:
        num_img, c, h, w = features.shape
        p, num_l, _ = cells.shape
        flat = features.reshape(num_img, c, h * w)
        chan = torch.arange(c, device=features.device).view(1, c)
        out = None
        for img, cell, weight in _corners(cells, image_index, (h, w)):
            term = flat[img, chan, cell]                         # (Q, C)
            term.mul_(weight.to(features.dtype))
            out = term if out is None else out.add_(term)
        ctx.save_for_backward(image_index, cells)
        ctx.shape = features.shape
        return out.view(p, num_l, c)

    @staticmethod
    @once_differentiable
    def backward(ctx, grad_out: Tensor):
        image_index, cells = ctx.saved_tensors
        num_img, c, h, w = ctx.shape
        grad = grad_out.new_zeros((num_img, c, h * w))
        g = grad_out.reshape(-1, c)
        chan = torch.arange(c, device=grad.device).view(1, c)
        for img, cell, weight in _corners(cells, image_index, (h, w)):
            grad.index_put_((img, chan, cell), g * weight.to(g.dtype),
                            accumulate=True)
        return grad.view(num_img, c, h, w), None, None


def bilinear_sample(features: Tensor, image_index: Tensor,
                    cells: Tensor) -> Tensor:
    """Bilinear samples of per-image feature maps at ragged points.

    Same numbers as ``F.grid_sample(features[i:i+1], grid, mode='bilinear',
    padding_mode='zeros', align_corners=False)`` with ``grid`` the normalised
    ``cells``, for points of different images at once.  The four corners are
    gathered straight from the (I, C, H, W) map (no channels-last copy) and
    accumulated one at a time; autograd keeps only the coordinates, and the
    backward pass writes one feature-sized gradient.  Differentiable in
    ``features`` only (the coordinates are constants: depth hypotheses are).

    Args:
        features: (I, C, H, W).
        image_index: (P,) int64 image of every point group.
        cells: (P, L, 2) continuous ``(x, y)`` cell coordinates (see
            :func:`pixels_to_cells`); out-of-map corners contribute zero.

    Returns:
        (P, L, C).
    """
    if features.dim() != 4:
        raise ValueError(f'bilinear_sample: features expected (I, C, H, W), '
                         f'got {tuple(features.shape)}')
    if cells.dim() != 3 or cells.shape[-1] != 2 or \
            cells.shape[0] != image_index.shape[0]:
        raise ValueError(f'bilinear_sample: cells expected '
                         f'({image_index.shape[0]}, L, 2), got '
                         f'{tuple(cells.shape)}')
    if cells.shape[0] * cells.shape[1] == 0:
        return features.new_zeros(cells.shape[:2] + (features.shape[1],)) \
            + 0 * features.sum()
    return _BilinearSample.apply(features, image_index, cells.detach())
