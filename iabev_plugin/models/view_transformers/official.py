"""BEVDepth's own frustum conventions, for running official checkpoints.

Our lift (:mod:`.frustum`) is self-consistent in the pixel-centre convention
of ``docs/architecture.md``.  The official BEVDepth code
(``bevdepth/layers/backbones/base_lss_fpn.py``) differs in four numerical
conventions; ``LSSViewTransformer(conventions='bevdepth_official')`` uses
these functions to reproduce them exactly (``docs/official_recipe.md``,
"Geometry conventions"):

1. depth at the bin *lower edges* ``arange(start, stop, step)``
   (2.0 ... 57.5; ``create_frustum``, base_lss_fpn.py:409), ours at centres;
2. frustum pixels ``linspace(0, W_in - 1, fW)`` and ``linspace(0, H_in - 1,
   fH)`` of the augmented input (base_lss_fpn.py:413-417), ours at feature
   cell centres ``(j + 0.5) * stride - 0.5``;
3. the image-augmentation matrix (``ida_mat`` of
   ``bevdepth/datasets/nusc_det_dataset.py:49-77``) written for pixel
   *indices* as if they were continuous coordinates with the image edge at 0
   (``u' = s u - crop``), where ours maps pixel centres
   (``u' = s (u + 0.5) - 0.5 - crop``).  Both are built from the same resize /
   crop / flip / rotation, so ``ida = T(+0.5) @ img_aug @ T(-0.5)`` with
   ``T(a)`` the shift of (u, v) by ``a`` (:func:`official_ida`);
4. voxel indices truncated toward zero, ``((p - lower) / cell).int()``
   (base_lss_fpn.py:524-525, with ``lower = (min + cell / 2) - cell / 2``
   in float32, base_lss_fpn.py:355-363), ours floored: points up to one cell
   below a grid minimum fall into cell 0 there, including along z (the
   official z range is ``(-13, 3)`` m for ``z_bound = [-5, 3, 8]``).

The fifth difference, the BEV frame (official: the key frame's ego frame,
ours: the LiDAR frame), is a matter of the geometry handed to the view
transformer: :class:`iabev_plugin.datasets.transforms.BEVDepthEgoFrame`.
"""
from __future__ import annotations

from typing import Sequence, Tuple

import torch

CONVENTIONS = ('iabev', 'bevdepth_official')


def official_depth_values(depth_bins: Sequence[float], device=None
                          ) -> torch.Tensor:
    """``torch.arange(*d_bound)`` in float32: the D bin lower edges, (D,)."""
    start, stop, step = (float(v) for v in depth_bins)
    return torch.arange(start, stop, step, dtype=torch.float32, device=device)


def official_frustum_pixels(feat_hw: Tuple[int, int], stride: int,
                            device=None) -> torch.Tensor:
    """(H, W, 2) augmented-image ``(u, v)`` of the official frustum.

    ``u = linspace(0, W * stride - 1, W)``, ``v = linspace(0, H * stride - 1,
    H)`` in float32 (the input is ``feat * stride`` pixels, as in BEVDepth's
    ``final_dim // downsample_factor``).
    """
    h, w = feat_hw
    u = torch.linspace(0, w * stride - 1, w, dtype=torch.float32, device=device)
    v = torch.linspace(0, h * stride - 1, h, dtype=torch.float32, device=device)
    vv, uu = torch.meshgrid(v, u, indexing='ij')
    return torch.stack([uu, vv], -1)


def official_ida(img_aug: torch.Tensor) -> torch.Tensor:
    """BEVDepth's ``ida_mat`` from our ``img_aug`` (..., 4, 4).

    Our matrix is ``T(-0.5) @ M @ T(+0.5)`` of BEVDepth's ``M`` (the same
    resize, crop, flip and rotation in continuous coordinates), so
    ``M = T(+0.5) @ img_aug @ T(-0.5)``.  Exact when the resized size
    ``W * resize`` is an integer (BEVDepth's matrix uses the drawn resize,
    ours the integer resized size): at test time for 256x704, 512x1408 and
    640x1600 inputs of 1600x900 images.
    """
    shift = torch.eye(4, dtype=img_aug.dtype, device=img_aug.device)
    plus, minus = shift.clone(), shift.clone()
    plus[0, 3] = plus[1, 3] = 0.5
    minus[0, 3] = minus[1, 3] = -0.5
    return plus @ img_aug @ minus


def official_frustum_points(pixels: torch.Tensor, depths: torch.Tensor,
                            cam2img: torch.Tensor, img_aug: torch.Tensor,
                            cam2bev: torch.Tensor) -> torch.Tensor:
    """BEVDepth's ``get_geometry`` (base_lss_fpn.py:424-459) in float32.

    ``points = bda @ sensor2ego @ inv(intrin) @ [(u d, v d, d, 1) of
    inv(ida) @ (u', v', d, 1)]`` with ``ida = official_ida(img_aug)`` and
    ``cam2bev = bda @ sensor2ego``; matrices are inverted with
    ``torch.inverse`` as in BEVDepth, so the float32 results agree with the
    official ones to rounding (~1e-5 m).

    Args:
        pixels: (H, W, 2) from :func:`official_frustum_pixels`.
        depths: (D,) from :func:`official_depth_values`.
        cam2img, img_aug, cam2bev: (..., 4, 4).

    Returns:
        (..., D, H, W, 3) points in the BEV frame.
    """
    h, w, _ = pixels.shape
    num_d = depths.shape[0]
    batch_shape = cam2img.shape[:-2]
    frustum = torch.cat([
        pixels.view(1, h, w, 2).expand(num_d, h, w, 2),
        depths.view(num_d, 1, 1, 1).expand(num_d, h, w, 1),
        torch.ones(num_d, h, w, 1, dtype=pixels.dtype, device=pixels.device),
    ], -1)                                                    # (D, H, W, 4)
    flat = lambda m: m.reshape(-1, 1, 1, 1, 4, 4).float()  # noqa: E731
    ida = official_ida(img_aug.float())
    pts = flat(ida).inverse().matmul(frustum.unsqueeze(-1))   # (B', D, H, W, 4, 1)
    pts = torch.cat([pts[..., :2, :] * pts[..., 2:3, :], pts[..., 2:, :]], -2)
    # cam2bev = bda @ sensor2ego: BEVDepth computes
    # bda @ ((sensor2ego @ inv(intrin)) @ p), here (cam2bev @ inv(intrin)) @ p
    # (the same product up to float32 rounding).
    combine = flat(cam2bev).matmul(torch.inverse(flat(cam2img)))
    pts = combine.matmul(pts).squeeze(-1)
    return pts[..., :3].reshape(*batch_shape, num_d, h, w, 3)


def official_grid_size(bev_x: Sequence[float], bev_y: Sequence[float],
                       bev_z: Sequence[float]) -> Tuple[int, int, int]:
    """``torch.LongTensor([(max - min) / cell])`` (truncated), (nx, ny, nz)."""
    return tuple(int((float(b[1]) - float(b[0])) / float(b[2]))
                 for b in (bev_x, bev_y, bev_z))


def official_voxel_indices(points: torch.Tensor, bev_x: Sequence[float],
                           bev_y: Sequence[float], bev_z: Sequence[float]
                           ) -> torch.Tensor:
    """Flat BEV cell ``iy * X + ix`` of BEVDepth's voxel pooling, -1 outside.

    ``idx = ((p - lower) / cell).int()`` (truncation toward zero) with
    ``lower = (min + cell / 2) - cell / 2`` in float32, kept where
    ``0 <= idx < num`` on x, y and z (``voxel_pooling_train_forward_cuda.cu:37-39``).

    Args:
        points: (..., 3) float32 points in the BEV frame.

    Returns:
        (...) int64.
    """
    size = torch.tensor([b[2] for b in (bev_x, bev_y, bev_z)],
                        dtype=torch.float32, device=points.device)
    coord = torch.tensor([b[0] + b[2] / 2.0 for b in (bev_x, bev_y, bev_z)],
                         dtype=torch.float32, device=points.device)
    idx = ((points.float() - (coord - size / 2.0)) / size).int().long()
    nx, ny, nz = official_grid_size(bev_x, bev_y, bev_z)
    ix, iy, iz = idx[..., 0], idx[..., 1], idx[..., 2]
    valid = ((ix >= 0) & (ix < nx) & (iy >= 0) & (iy < ny)
             & (iz >= 0) & (iz < nz))
    return torch.where(valid, iy * nx + ix, torch.full_like(ix, -1))
