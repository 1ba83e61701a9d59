"""Camera geometry with ops that ONNX has.

ONNX has no matrix inverse or linear solve (onnxruntime's ``Inverse`` is a
contrib op of the ``com.microsoft`` domain), and the model inverts 4x4
matrices in three places: the LSS frustum (``torch.linalg.solve`` with
``img_aug`` and ``cam2img``), the SBL warp (``torch.linalg.inv`` of
``img_aug`` and ``cam2img``) and the box transform by ``inv(bda)``.  Here the
inverse is the closed-form adjugate over the determinant (2x2 minors), i.e.
elementwise products and sums only.

The frustum of :func:`frustum_voxel_index` is computed in float64, as
``LSSViewTransformer.voxel_index`` does: a BEV cell index is a ``floor`` of a
coordinate, so two float32 computations of the same point by different op
sequences (LAPACK solve in torch, an adjugate in the graph) put a few points
per sample on different sides of a cell boundary; in float64 the two agree
(the rounding is ~1e-14 m against 1.6 m cells).
"""
from __future__ import annotations

from typing import Sequence, Tuple

import torch
from torch import Tensor

from iabev_plugin.models.view_transformers.frustum import \
    feature_pixel_centers
from iabev_plugin.structures.depth_bins import DepthBins

__all__ = ['inverse_4x4', 'frustum_points_export', 'voxel_indices_export',
           'frustum_voxel_index']


# 2x2 minors of the row pairs (0, 1) ("s") and (2, 3) ("c"), columns
# (0,1) (0,2) (0,3) (1,2) (1,3) (2,3); index k of both lists.
_MINOR_COLS = ((0, 1), (0, 2), (0, 3), (1, 2), (1, 3), (2, 3))
# Adjugate entry (r, c) = sum of three sign * a[i][j] * minor terms; minors
# 0-5 are s0..s5, 6-11 are c0..c5.  (The Laplace expansion along the row
# pairs, as in MESA's gluInvertMatrix.)
_ADJUGATE = (
    ((+1, 1, 1, 11), (-1, 1, 2, 10), (+1, 1, 3, 9)),
    ((-1, 0, 1, 11), (+1, 0, 2, 10), (-1, 0, 3, 9)),
    ((+1, 3, 1, 5), (-1, 3, 2, 4), (+1, 3, 3, 3)),
    ((-1, 2, 1, 5), (+1, 2, 2, 4), (-1, 2, 3, 3)),
    ((-1, 1, 0, 11), (+1, 1, 2, 8), (-1, 1, 3, 7)),
    ((+1, 0, 0, 11), (-1, 0, 2, 8), (+1, 0, 3, 7)),
    ((-1, 3, 0, 5), (+1, 3, 2, 2), (-1, 3, 3, 1)),
    ((+1, 2, 0, 5), (-1, 2, 2, 2), (+1, 2, 3, 1)),
    ((+1, 1, 0, 10), (-1, 1, 1, 8), (+1, 1, 3, 6)),
    ((-1, 0, 0, 10), (+1, 0, 1, 8), (-1, 0, 3, 6)),
    ((+1, 3, 0, 4), (-1, 3, 1, 2), (+1, 3, 3, 0)),
    ((-1, 2, 0, 4), (+1, 2, 1, 2), (-1, 2, 3, 0)),
    ((-1, 1, 0, 9), (+1, 1, 1, 7), (-1, 1, 2, 6)),
    ((+1, 0, 0, 9), (-1, 0, 1, 7), (+1, 0, 2, 6)),
    ((-1, 3, 0, 3), (+1, 3, 1, 1), (-1, 3, 2, 0)),
    ((+1, 2, 0, 3), (-1, 2, 1, 1), (+1, 2, 2, 0)),
)
# det = s0 c5 - s1 c4 + s2 c3 + s3 c2 - s4 c1 + s5 c0
_DET_SIGNS = (1.0, -1.0, 1.0, 1.0, -1.0, 1.0)


def inverse_4x4(m: Tensor) -> Tensor:
    """Inverse of (..., 4, 4) matrices by the adjugate formula.

    Same numbers as ``torch.linalg.inv`` up to float rounding for the
    well-conditioned camera / pose matrices of the model (intrinsics,
    rigid transforms, image augmentations); no pivoting, so it is not a
    general-purpose solver.  Singular matrices give inf / nan.  Written with
    constant-index gathers, so a graph gets about a dozen nodes per call.
    """
    if m.shape[-2:] != (4, 4):
        raise ValueError(f'inverse_4x4: expected (..., 4, 4), got '
                         f'{tuple(m.shape)}')
    device = m.device
    ci = torch.tensor([i for i, _ in _MINOR_COLS], device=device)
    cj = torch.tensor([j for _, j in _MINOR_COLS], device=device)
    s = m[..., 0, ci] * m[..., 1, cj] - m[..., 1, ci] * m[..., 0, cj]
    c = m[..., 2, ci] * m[..., 3, cj] - m[..., 3, ci] * m[..., 2, cj]
    minors = torch.cat([s, c], -1)                               # (..., 12)
    det = (s * c.flip(-1) * torch.tensor(_DET_SIGNS, dtype=m.dtype,
                                         device=device)).sum(-1)
    sign = torch.tensor([[t[0] for t in e] for e in _ADJUGATE],
                        dtype=m.dtype, device=device)            # (16, 3)
    entry = torch.tensor([[t[1] * 4 + t[2] for t in e] for e in _ADJUGATE],
                         device=device)
    minor = torch.tensor([[t[3] for t in e] for e in _ADJUGATE],
                         device=device)
    flat = m.flatten(-2)                                         # (..., 16)
    adj = (flat[..., entry] * minors[..., minor] * sign).sum(-1)  # (..., 16)
    return (adj / det[..., None]).unflatten(-1, (4, 4))


def frustum_points_export(pixels: Tensor, depths: Tensor, cam2img: Tensor,
                          img_aug: Tensor, cam2bev: Tensor) -> Tensor:
    """:func:`~iabev_plugin.models.view_transformers.frustum.frustum_points`
    with :func:`inverse_4x4` instead of ``torch.linalg.solve``.

    Args:
        pixels: (H, W, 2) augmented-image pixel coordinates (u', v').
        depths: (D,) depths along the optical axis (m).
        cam2img, img_aug, cam2bev: (M, 4, 4) per camera image.

    Returns:
        (M, D, H, W, 3) points in the BEV frame, in the dtype of the inputs.
    """
    h, w, _ = pixels.shape
    num_d = depths.shape[0]
    uv = pixels.reshape(1, h * w, 2).expand(num_d, -1, -1)
    d = depths.view(num_d, 1, 1).expand(-1, h * w, 1)
    pts = torch.cat([uv, d, torch.ones_like(d)], -1).reshape(-1, 4).t()
    orig = inverse_4x4(img_aug) @ pts                        # (M, 4, D*HW)
    depth = orig[:, 2:3]
    homog = torch.cat([orig[:, :2] * depth, depth, orig[:, 3:]], 1)
    cam = inverse_4x4(cam2img) @ homog
    bev = cam2bev @ cam
    return bev[:, :3].transpose(1, 2).reshape(-1, num_d, h, w, 3)


def voxel_indices_export(points: Tensor, bev_x: Sequence[float],
                         bev_y: Sequence[float], bev_z: Sequence[float]
                         ) -> Tensor:
    """:func:`~iabev_plugin.models.view_transformers.frustum.voxel_indices`
    (flat cell ``iy * X + ix`` of points (..., 3), -1 outside) with the grid
    bounds as tensors of the points' dtype.

    With Python floats, ``torch.export`` records ``points - (-51.2)`` as a
    float32 scalar tensor cast to the points' float64, so the ONNX graph
    divided by 0.800000011920929 instead of 0.8: a point within ~2e-7 cells
    of a boundary then fell into the neighbouring cell in onnxruntime (1 of
    473088 frustum points in a frame of the R50 nuScenes config, 3.6e-2 on
    its head outputs with random weights).  Tensors made here in float64
    hold the same doubles eager's Python floats do, and the subtraction /
    division / floor are the same IEEE operations in torch and onnxruntime.
    """
    def bound(value: float) -> Tensor:
        return torch.tensor(value, dtype=points.dtype, device=points.device)

    nx = int(round((bev_x[1] - bev_x[0]) / bev_x[2]))
    ny = int(round((bev_y[1] - bev_y[0]) / bev_y[2]))
    ix = torch.floor((points[..., 0] - bound(bev_x[0]))
                     / bound(bev_x[2])).long()
    iy = torch.floor((points[..., 1] - bound(bev_y[0]))
                     / bound(bev_y[2])).long()
    z = points[..., 2]
    valid = ((ix >= 0) & (ix < nx) & (iy >= 0) & (iy < ny)
             & (z >= bound(bev_z[0])) & (z < bound(bev_z[1])))
    return torch.where(valid, iy * nx + ix, torch.full_like(ix, -1))


def frustum_voxel_index(feat_hw: Tuple[int, int], feat_stride: int,
                        depth_bins: Sequence[float],
                        bev: dict, cam2img: Tensor, img_aug: Tensor,
                        cam2bev: Tensor) -> Tensor:
    """``LSSViewTransformer.voxel_index`` for export: (B, N, D, H, W) int64
    flat BEV cell of every lifted point with the batch offset
    (``b * Y * X + iy * X + ix``), -1 outside the grid; float64 geometry.

    Args:
        feat_hw: (H, W) of the depth grid.
        feat_stride: its stride in augmented-image pixels.
        depth_bins: ``[start, stop, step]``.
        bev: the transformer's grid ``dict(x=(min, max, cell), y=..., z=...)``.
        cam2img, img_aug, cam2bev: (B, N, 4, 4).
    """
    dtype = torch.float64
    device = cam2img.device
    batch, num_cams = cam2img.shape[:2]
    pixels = feature_pixel_centers(feat_hw, feat_stride, device, dtype)
    depths = DepthBins.of(depth_bins).centers(device, dtype)
    pts = frustum_points_export(pixels, depths,
                                cam2img.to(dtype).reshape(-1, 4, 4),
                                img_aug.to(dtype).reshape(-1, 4, 4),
                                cam2bev.to(dtype).reshape(-1, 4, 4))
    idx = voxel_indices_export(pts, bev['x'], bev['y'], bev['z'])
    idx = idx.reshape(batch, num_cams, *idx.shape[1:])
    num_x = int(round((bev['x'][1] - bev['x'][0]) / bev['x'][2]))
    num_y = int(round((bev['y'][1] - bev['y'][0]) / bev['y'][2]))
    offset = torch.arange(batch, device=device).view(-1, 1, 1, 1, 1) \
        * (num_x * num_y)
    return torch.where(idx >= 0, idx + offset, idx)
