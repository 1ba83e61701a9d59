"""Frustum geometry of Lift-Splat: where every (pixel, depth bin) lands in BEV.

Frames and matrices follow docs/architecture.md ("Camera geometry"):
a feature cell centre ``(u', v')`` of the *augmented* image at depth ``d`` is
taken back through ``inv(img_aug)`` to original pixels, un-projected with
``inv(cam2img)``, moved to the frame's LiDAR frame by ``cam2lidar``, to the key
frame's LiDAR frame by ``frame2key`` (identity for frame T, ``prev2cur`` for
T-1) and into the model's BEV frame by ``bda``.
"""
from __future__ import annotations

from typing import Sequence, Tuple

import torch


def feature_pixel_centers(feat_hw: Tuple[int, int], stride: int,
                          device=None, dtype=torch.float32) -> torch.Tensor:
    """Augmented-image pixel coordinates of feature cell centres, (H, W, 2) as (u, v).

    Cell ``(i, j)`` covers image pixels ``[j*s, (j+1)*s)``; with pixel centres
    at integer coordinates its centre is ``(j + 0.5) * s - 0.5``.
    """
    h, w = feat_hw
    v = (torch.arange(h, device=device, dtype=dtype) + 0.5) * stride - 0.5
    u = (torch.arange(w, device=device, dtype=dtype) + 0.5) * stride - 0.5
    vv, uu = torch.meshgrid(v, u, indexing='ij')
    return torch.stack([uu, vv], -1)


def frustum_points(pixels: torch.Tensor, depths: torch.Tensor,
                   cam2img: torch.Tensor, img_aug: torch.Tensor,
                   cam2bev: torch.Tensor) -> torch.Tensor:
    """3D points of every (camera, pixel, depth) in the BEV frame.

    Args:
        pixels: (H, W, 2) augmented-image pixel coordinates (u', v').
        depths: (D,) depths along the optical axis in metres.
        cam2img: (..., 4, 4) camera -> original image.
        img_aug: (..., 4, 4) original -> augmented image.
        cam2bev: (..., 4, 4) camera -> BEV frame (bda @ frame2key @ cam2lidar).

    Returns:
        (..., D, H, W, 3) points in the BEV frame.
    """
    h, w, _ = pixels.shape
    num_d = depths.shape[0]
    batch_shape = cam2img.shape[:-2]
    uv = pixels.reshape(1, h * w, 2).expand(num_d, -1, -1)
    d = depths.view(num_d, 1, 1).expand(-1, h * w, 1)
    pts = torch.cat([uv, d, torch.ones_like(d)], -1)             # (D, HW, 4)
    pts = pts.reshape(-1, 4).t()                                 # (4, D*HW)
    flat = lambda m: m.reshape(-1, 4, 4)  # noqa: E731
    orig = torch.linalg.solve(flat(img_aug), pts.unsqueeze(0))   # (B', 4, DHW)
    depth = orig[:, 2:3]
    homog = torch.cat([orig[:, :2] * depth, depth, orig[:, 3:]], 1)
    cam = torch.linalg.solve(flat(cam2img), homog)
    bev = flat(cam2bev) @ cam
    return bev[:, :3].transpose(1, 2).reshape(*batch_shape, num_d, h, w, 3)


def voxel_indices(points: torch.Tensor, bev_x: Sequence[float],
                  bev_y: Sequence[float], bev_z: Sequence[float]) -> torch.Tensor:
    """Flat BEV cell index ``iy * X + ix`` of points, -1 outside the grid.

    Args:
        points: (..., 3) points in the BEV frame.
        bev_x, bev_y: ``[min, max, cell]`` of the grid along x / y.
        bev_z: ``[min, max, cell]``; the z range is collapsed into one cell.

    Returns:
        (...) int64.
    """
    nx = int(round((bev_x[1] - bev_x[0]) / bev_x[2]))
    ny = int(round((bev_y[1] - bev_y[0]) / bev_y[2]))
    ix = torch.floor((points[..., 0] - bev_x[0]) / bev_x[2]).long()
    iy = torch.floor((points[..., 1] - bev_y[0]) / bev_y[2]).long()
    z = points[..., 2]
    valid = ((ix >= 0) & (ix < nx) & (iy >= 0) & (iy < ny)
             & (z >= bev_z[0]) & (z < bev_z[1]))
    return torch.where(valid, iy * nx + ix, torch.full_like(ix, -1))
