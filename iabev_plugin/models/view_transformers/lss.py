"""Lift-Splat view transformer on :func:`iabev_plugin.ops.bev_pool`."""
from __future__ import annotations

from typing import Dict, Optional, Sequence

import torch
from mmengine.model import BaseModule

from iabev_plugin.ops import bev_pool
from iabev_plugin.registry import MODELS
from iabev_plugin.structures.depth_bins import DEFAULT_DEPTH_BINS, DepthBins
from .frustum import feature_pixel_centers, frustum_points, voxel_indices
from .official import (CONVENTIONS, official_depth_values,
                       official_frustum_pixels, official_frustum_points,
                       official_grid_size, official_voxel_indices)


@MODELS.register_module()
class LSSViewTransformer(BaseModule):
    """Lift per-pixel depth distributions times context into a BEV grid.

    Args:
        bev: grid ``dict(x=[min, max, cell], y=[...], z=[min, max, cell])`` in
            the BEV (augmented key-frame LiDAR) frame; z is collapsed.
        depth_bins: ``[start, stop, step]``; points are lifted at bin centres
            (lower edges with ``conventions='bevdepth_official'``).
        feat_stride: stride of the image features w.r.t. the augmented image.
        conventions: ``'iabev'`` (ours: bin centres, feature-cell-centre
            pixels, floored cells) or ``'bevdepth_official'`` (BEVDepth's own
            lift for its converted checkpoints: bin lower edges,
            ``linspace(0, W - 1, fW)`` pixels, its ``ida`` convention,
            truncated cells; :mod:`.official`, ``docs/official_recipe.md``).
    """

    def __init__(self,
                 bev: Dict[str, Sequence[float]],
                 depth_bins: Sequence[float] = DEFAULT_DEPTH_BINS,
                 feat_stride: int = 16,
                 conventions: str = 'iabev',
                 init_cfg: Optional[dict] = None) -> None:
        super().__init__(init_cfg=init_cfg)
        if conventions not in CONVENTIONS:
            raise ValueError(f'LSSViewTransformer.conventions: expected one of '
                             f'{CONVENTIONS}, got {conventions!r}')
        self.conventions = conventions
        self.bev = {k: tuple(float(x) for x in v) for k, v in bev.items()}
        for axis in ('x', 'y', 'z'):
            if axis not in self.bev or len(self.bev[axis]) != 3:
                raise ValueError(
                    f'LSSViewTransformer.bev[{axis!r}]: expected [min, max, '
                    f'cell], got {bev.get(axis)!r}')
        self.bins = DepthBins.of(depth_bins)
        self.depth_bins = self.bins.as_tuple()
        self.feat_stride = int(feat_stride)
        self.num_x = int(round((self.bev['x'][1] - self.bev['x'][0]) / self.bev['x'][2]))
        self.num_y = int(round((self.bev['y'][1] - self.bev['y'][0]) / self.bev['y'][2]))
        if conventions == 'bevdepth_official':
            nx, ny, _ = official_grid_size(self.bev['x'], self.bev['y'],
                                           self.bev['z'])
            if (nx, ny) != (self.num_x, self.num_y):
                raise ValueError(
                    f'LSSViewTransformer: BEVDepth truncates the grid size to '
                    f'{(nx, ny)} cells, not {(self.num_x, self.num_y)}; pick '
                    f'a grid whose extent is a whole number of cells')

    @property
    def num_depth_bins(self) -> int:
        return self.bins.count

    def voxel_index(self, feat_hw, cam2img: torch.Tensor, img_aug: torch.Tensor,
                    cam2bev: torch.Tensor) -> torch.Tensor:
        """(B, N, D, H, W) flat BEV cell of every lifted point, batch offset
        included (``b * Y * X + iy * X + ix``), -1 outside the grid.

        The geometry of our conventions is float64: a cell index is a
        ``floor``, and float32 rounding puts a few points per sample on the
        other side of a cell boundary than the exact geometry (about 4 in
        2.4M entries on 20 demo-world samples), so any other computation of
        the same points (the ONNX graph, ``iabev_plugin.deploy``) would
        disagree there."""
        device = cam2img.device
        if self.conventions == 'bevdepth_official':
            pixels = official_frustum_pixels(feat_hw, self.feat_stride, device)
            depths = official_depth_values(self.depth_bins, device)
            pts = official_frustum_points(pixels, depths, cam2img, img_aug,
                                          cam2bev)
            idx = official_voxel_indices(pts, self.bev['x'], self.bev['y'],
                                         self.bev['z'])
        else:
            dtype = torch.float64
            pixels = feature_pixel_centers(feat_hw, self.feat_stride, device,
                                           dtype)
            depths = self.bins.centers(device, dtype)
            pts = frustum_points(pixels, depths, cam2img.to(dtype),
                                 img_aug.to(dtype), cam2bev.to(dtype))
            idx = voxel_indices(pts, self.bev['x'], self.bev['y'],
                                self.bev['z'])
        batch = cam2img.shape[0]
        offset = torch.arange(batch, device=device).view(-1, 1, 1, 1, 1) \
            * (self.num_x * self.num_y)
        return torch.where(idx >= 0, idx + offset, idx)

    def forward(self, depth: torch.Tensor, context: torch.Tensor,
                cam2img: torch.Tensor, img_aug: torch.Tensor,
                cam2bev: torch.Tensor) -> torch.Tensor:
        """Lift and splat one frame.

        Args:
            depth: (B*N, D, H, W) depth distribution (softmax over D).
            context: (B*N, C, H, W) image context features.
            cam2img, img_aug, cam2bev: (B, N, 4, 4) camera geometry.

        Returns:
            (B, C, Y, X) BEV features.
        """
        batch, num_cams = cam2img.shape[:2]
        bn, num_d, h, w = depth.shape
        if bn != batch * num_cams or num_d != self.num_depth_bins:
            raise ValueError(
                f'LSSViewTransformer: depth has shape {tuple(depth.shape)}, '
                f'expected ({batch * num_cams}, {self.num_depth_bins}, H, W)')
        if context.shape[0] != bn or context.shape[2:] != depth.shape[2:]:
            raise ValueError(
                f'LSSViewTransformer: context has shape {tuple(context.shape)}, '
                f'expected ({bn}, C, {h}, {w})')
        idx = self.voxel_index((h, w), cam2img, img_aug, cam2bev)
        channels = context.shape[1]
        # (B*N, D, H, W) -> (P, D) with P = B*N*H*W pixels.
        depth_p = depth.permute(0, 2, 3, 1).reshape(-1, num_d)
        ctx_p = context.permute(0, 2, 3, 1).reshape(-1, channels)
        idx_p = idx.reshape(bn, num_d, h, w).permute(0, 2, 3, 1).reshape(-1, num_d)
        bev = bev_pool(depth_p, ctx_p, idx_p, batch * self.num_y * self.num_x)
        return bev.view(batch, self.num_y, self.num_x, channels).permute(0, 3, 1, 2)
