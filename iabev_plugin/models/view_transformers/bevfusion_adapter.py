"""Our depth net and lift behind the mmdet3d / BEVFusion view-transform interface.

BEVFusion (``projects/BEVFusion`` of mmdetection3d) calls its view transform as
``forward(x, points, lidar2image, camera_intrinsics, camera2lidar,
img_aug_matrix, lidar_aug_matrix, metas)`` and expects a BEV map back.
:class:`BEVFusionViewTransform` has that signature and runs, in pure PyTorch:
our camera-aware depth net (:class:`DepthNet`, or IA-BEV's
:class:`StructuralPriorsDepthNet` with the objects of an
:class:`InstanceParser`), then the Lift-Splat of :func:`ops.bev_pool`.

Matrices -> our geometry bundle (docs/architecture.md), one frame:

==================  ==========  ============================================
BEVFusion           ours        meaning
==================  ==========  ============================================
camera_intrinsics   cam2img     camera -> original image, (x, y, z, 1) -> (uz, vz, z, 1)
img_aug_matrix      img_aug     original pixel (u, v, d, 1) -> augmented (u', v', d, 1)
camera2lidar        cam2lidar   camera -> LiDAR frame
lidar_aug_matrix    bda         LiDAR frame -> augmented LiDAR (BEV) frame
==================  ==========  ============================================

``lidar2image`` (= ``cam2img @ inv(cam2lidar)``) and ``points`` are accepted and
not used: the depth comes from the camera features alone.

Conventions converted exactly (so the lifted points are BEVFusion's own):

* **depth**: BEVFusion lifts at ``torch.arange(*dbound)``, i.e. at the bin
  *starts* ``d_k = start + k step``.  Our bins ``[start, stop, step]`` are
  lifted at their *centres*.  The adapter's ``depth_bins`` are
  ``(start - step/2, start - step/2 + D step, step)``: their centres are
  exactly BEVFusion's ``d_k``, and the depth losses built on them (bin k
  covers ``[d_k - step/2, d_k + step/2)``) supervise the depth that bin k is
  lifted at.
* **pixels**: BEVFusion's frustum puts feature column j at
  ``u_j = j (iW - 1) / (fW - 1)`` (``linspace(0, iW - 1, fW)``; rows alike);
  ours puts it at the cell centre ``(j + 0.5) s - 0.5``.
  ``pixel_convention='bevfusion'`` (the default, a drop-in replacement) uses
  BEVFusion's positions; ``'centers'`` uses ours.  Pixel centres are at
  integer coordinates in both.
* **BEV layout**: BEVFusion returns ``(B, Z*C, X, Y)``: dim 2 runs along +x,
  dim 3 along +y, the Z height slices stacked as channels (slice-major,
  channel ``z * C + c``).  Ours is ``(B, C, Y, X)``.  Cell ``(ix, iy, iz)``
  covers ``[min + i step, min + (i+1) step)`` on each axis (floor).
  BEVFusion's ``.long()`` truncates towards zero and so also puts points of
  the strip ``[min - step, min)`` of every axis into cell 0; the adapter
  does not.

Depth supervision: a BEVFusion detector's ``loss`` only sees the BEV map, so
the last forward's depth outputs stay on the module (:attr:`depth_outputs`)
and :meth:`loss` turns them into our depth BCE and instance depth losses::

    bev = self.view_transform(x, points, ...)            # as BEVFusion does
    losses.update(self.view_transform.loss(gt_depth, gt_depth_box))
"""
from __future__ import annotations

import inspect
import types
from typing import Dict, List, Mapping, Optional, Sequence, Tuple, Union

import torch
import torch.nn as nn
from mmengine.model import BaseModule

from iabev_plugin.ops import bev_pool
from iabev_plugin.registry import MODELS, build_model
from ..depth.camera_params import build_mlp_input
from .frustum import feature_pixel_centers, frustum_points

PIXEL_CONVENTIONS = ('bevfusion', 'centers')


def dbound_to_depth_bins(dbound: Sequence[float]
                         ) -> Tuple[float, float, float]:
    """BEVFusion's ``dbound`` (lift at ``arange(start, stop, step)``) -> our
    ``depth_bins`` whose D bin centres are those depths.

    ``D = len(torch.arange(*dbound))`` as BEVFusion counts it (the last
    depth is below ``stop``).
    """
    if len(dbound) != 3 or float(dbound[2]) <= 0 or \
            float(dbound[1]) <= float(dbound[0]):
        raise ValueError(f'dbound: expected [start, stop, step] with start < '
                         f'stop and step > 0, got {list(dbound)}')
    start, _, step = (float(v) for v in dbound)
    num = torch.arange(*(float(v) for v in dbound), dtype=torch.float32).numel()
    low = start - step / 2
    return (low, low + num * step, step)


def bevfusion_pixels(image_size: Sequence[int], feature_size: Sequence[int],
                     device=None, dtype=torch.float32) -> torch.Tensor:
    """BEVFusion's frustum pixels, (fH, fW, 2) as (u, v):
    ``u = linspace(0, iW - 1, fW)``, ``v = linspace(0, iH - 1, fH)``."""
    (ih, iw), (fh, fw) = image_size, feature_size
    v = torch.linspace(0, ih - 1, fh, device=device, dtype=dtype)
    u = torch.linspace(0, iw - 1, fw, device=device, dtype=dtype)
    vv, uu = torch.meshgrid(v, u, indexing='ij')
    return torch.stack([uu, vv], -1)


def _as_4x4(mat: torch.Tensor, name: str) -> torch.Tensor:
    if not torch.is_tensor(mat) or mat.shape[-2:] not in ((3, 3), (4, 4)):
        shape = tuple(mat.shape) if torch.is_tensor(mat) else type(mat).__name__
        raise ValueError(f'{name}: expected (..., 4, 4) or (..., 3, 3), got '
                         f'{shape}')
    if mat.shape[-2:] == (4, 4):
        return mat
    out = torch.zeros(*mat.shape[:-2], 4, 4, dtype=mat.dtype, device=mat.device)
    out[..., :3, :3] = mat
    out[..., 3, 3] = 1
    return out


def bevfusion_geometry(camera_intrinsics: torch.Tensor,
                       camera2lidar: torch.Tensor,
                       img_aug_matrix: torch.Tensor,
                       lidar_aug_matrix: torch.Tensor
                       ) -> Dict[str, torch.Tensor]:
    """BEVFusion's matrices -> one frame of our geometry bundle.

    Args:
        camera_intrinsics: (B, N, 4, 4) or (B, N, 3, 3).
        camera2lidar, img_aug_matrix: (B, N, 4, 4).
        lidar_aug_matrix: (B, 4, 4).

    Returns:
        float32 ``cam2img``, ``img_aug``, ``cam2lidar``, ``cam2bev``
        (B, N, 4, 4) and ``bda`` (B, 4, 4); ``cam2bev = bda @ cam2lidar``.
    """
    cam2img = _as_4x4(camera_intrinsics, 'camera_intrinsics').float()
    cam2lidar = _as_4x4(camera2lidar, 'camera2lidar').float()
    img_aug = _as_4x4(img_aug_matrix, 'img_aug_matrix').float()
    bda = _as_4x4(lidar_aug_matrix, 'lidar_aug_matrix').float()
    if cam2img.dim() != 4:
        raise ValueError(f'camera_intrinsics: expected (B, N, 4, 4), got '
                         f'{tuple(camera_intrinsics.shape)}')
    for name, mat in (('camera2lidar', cam2lidar), ('img_aug_matrix', img_aug)):
        if mat.shape != cam2img.shape:
            raise ValueError(f'{name}: expected {tuple(cam2img.shape)} like '
                             f'camera_intrinsics, got {tuple(mat.shape)}')
    if bda.shape != (cam2img.shape[0], 4, 4):
        raise ValueError(f'lidar_aug_matrix: expected ({cam2img.shape[0]}, 4, '
                         f'4), got {tuple(lidar_aug_matrix.shape)}')
    return dict(cam2img=cam2img, img_aug=img_aug, cam2lidar=cam2lidar,
                bda=bda, cam2bev=bda[:, None] @ cam2lidar)


@MODELS.register_module()
class BEVFusionViewTransform(BaseModule):
    """BEVFusion's view-transform interface on our depth net and lift.

    Args:
        in_channels: channels C of the image features ``x``.
        out_channels: channels of the BEV map per height slice; must equal
            the depth net's ``context_channels``.
        image_size: (iH, iW) of the augmented images.
        feature_size: (fH, fW) of ``x``; ``iH / fH`` must be an integer
            stride ``s`` (the instance parser's and the losses' stride).
        xbound, ybound, zbound: BEVFusion's grid ``[min, max, step]`` in the
            augmented LiDAR frame; ``Z = (max - min) / step`` slices.
        dbound: BEVFusion's ``[start, stop, step]`` (lift at
            ``arange(start, stop, step)``); see :func:`dbound_to_depth_bins`.
        depth_net: config of the depth net, built in scope ``iabev``:
            :class:`DepthNet` (``forward(x, mlp_input)``), or
            :class:`StructuralPriorsDepthNet` / any net whose ``forward``
            takes ``objects`` too.  ``depth_channels`` must be D.
        instance_parser: optional :class:`InstanceParser` config; with it,
            objects are parsed from ``metas`` (frame 0) for a depth net that
            takes ``objects``.
        depth_loss: optional :class:`DepthBCELoss` config for :meth:`loss`;
            ``depth_bins`` and ``downsample`` default to this module's.
        instance_depth_loss: optional :class:`InstanceDepthLoss` config;
            ``depth_bins`` defaults to this module's.
        pixel_convention: ``'bevfusion'`` or ``'centers'`` (module doc).
        downsample: 1, or 2 for BEVFusion's option of a strided conv stack
            on the BEV map (halves X and Y).
    """

    def __init__(self,
                 in_channels: int,
                 out_channels: int,
                 image_size: Sequence[int],
                 feature_size: Sequence[int],
                 xbound: Sequence[float],
                 ybound: Sequence[float],
                 zbound: Sequence[float],
                 dbound: Sequence[float],
                 depth_net: dict,
                 instance_parser: Optional[dict] = None,
                 depth_loss: Optional[dict] = None,
                 instance_depth_loss: Optional[dict] = None,
                 pixel_convention: str = 'bevfusion',
                 downsample: int = 1,
                 init_cfg: Union[dict, List[dict], None] = None) -> None:
        super().__init__(init_cfg=init_cfg)
        if pixel_convention not in PIXEL_CONVENTIONS:
            raise ValueError(f'BEVFusionViewTransform.pixel_convention: '
                             f'expected one of {PIXEL_CONVENTIONS}, got '
                             f'{pixel_convention!r}')
        self.image_size = tuple(int(v) for v in image_size)
        self.feature_size = tuple(int(v) for v in feature_size)
        strides = {i // f for i, f in zip(self.image_size, self.feature_size)}
        if len(strides) != 1 or any(i % f for i, f in zip(
                self.image_size, self.feature_size)):
            raise ValueError(f'BEVFusionViewTransform: image_size '
                             f'{self.image_size} must be feature_size '
                             f'{self.feature_size} times one integer stride')
        self.stride = strides.pop()
        self.bounds = {}
        self.grid = {}
        for axis, bound in (('x', xbound), ('y', ybound), ('z', zbound)):
            lo, hi, step = (float(v) for v in bound)
            if step <= 0 or hi <= lo:
                raise ValueError(f'BEVFusionViewTransform.{axis}bound: '
                                 f'expected [min, max, step], got {bound}')
            self.bounds[axis] = (lo, hi, step)
            self.grid[axis] = int(round((hi - lo) / step))
        self.dbound = tuple(float(v) for v in dbound)
        self.depth_bins = dbound_to_depth_bins(self.dbound)
        self.register_buffer(
            'depths', torch.arange(*self.dbound, dtype=torch.float32),
            persistent=False)
        self.num_depth_bins = self.depths.numel()
        self.pixel_convention = pixel_convention
        self.in_channels = int(in_channels)
        self.out_channels = int(out_channels)

        self.depth_net = build_model(depth_net)
        for attr, want in (('in_channels', self.in_channels),
                           ('context_channels', self.out_channels),
                           ('depth_channels', self.num_depth_bins)):
            got = getattr(self.depth_net, attr, want)
            if got != want:
                raise ValueError(f'BEVFusionViewTransform: depth_net.{attr} '
                                 f'is {got}, expected {want}')
        self._takes_objects = 'objects' in inspect.signature(
            self.depth_net.forward).parameters
        self.instance_parser = build_model(instance_parser) \
            if instance_parser else None
        if self.instance_parser is not None and \
                self.instance_parser.stride != self.stride:
            raise ValueError(f'BEVFusionViewTransform: instance_parser.stride '
                             f'({self.instance_parser.stride}) must equal the '
                             f'feature stride ({self.stride})')
        self.depth_loss = build_model(dict(
            dict(depth_bins=self.depth_bins, downsample=self.stride),
            **depth_loss)) if depth_loss else None
        self.instance_depth_loss = build_model(dict(
            dict(depth_bins=self.depth_bins), **instance_depth_loss)) \
            if instance_depth_loss else None
        if downsample not in (1, 2):
            raise ValueError(f'BEVFusionViewTransform.downsample: expected 1 '
                             f'or 2, got {downsample}')
        self.downsample = nn.Identity() if downsample == 1 else \
            self._downsample_block(out_channels * self.grid['z'], downsample)
        self.depth_outputs: Dict[str, object] = {}

    @staticmethod
    def _downsample_block(channels: int, stride: int) -> nn.Sequential:
        """conv3x3-BN-ReLU, strided conv3x3-BN-ReLU, conv3x3-BN-ReLU."""
        layers: List[nn.Module] = []
        for s in (1, stride, 1):
            layers += [nn.Conv2d(channels, channels, 3, stride=s, padding=1,
                                 bias=False),
                       nn.BatchNorm2d(channels), nn.ReLU(inplace=True)]
        return nn.Sequential(*layers)

    # -------------------------------------------------------------- geometry
    def frustum_pixels(self, device=None) -> torch.Tensor:
        """(fH, fW, 2) augmented-image (u, v) each feature cell is lifted
        from (``pixel_convention``)."""
        if self.pixel_convention == 'bevfusion':
            return bevfusion_pixels(self.image_size, self.feature_size, device)
        return feature_pixel_centers(self.feature_size, self.stride, device)

    def lifted_points(self, geometry: Mapping[str, torch.Tensor]
                      ) -> torch.Tensor:
        """(B, N, D, fH, fW, 3) frustum points in the augmented LiDAR frame
        (what BEVFusion's ``get_geometry`` returns for the same matrices)."""
        return frustum_points(self.frustum_pixels(geometry['cam2img'].device),
                              self.depths.to(geometry['cam2img'].device),
                              geometry['cam2img'], geometry['img_aug'],
                              geometry['cam2bev'])

    def voxel_index(self, points: torch.Tensor) -> torch.Tensor:
        """Flat cell ``((b Z + iz) X + ix) Y + iy`` of points (B, ..., 3),
        -1 outside the grid (BEVFusion's (B, Z, X, Y) order)."""
        cells = []
        valid = torch.ones(points.shape[:-1], dtype=torch.bool,
                           device=points.device)
        for k, axis in enumerate('xyz'):
            lo, _, step = self.bounds[axis]
            i = torch.floor((points[..., k] - lo) / step).long()
            valid &= (i >= 0) & (i < self.grid[axis])
            cells.append(i)
        ix, iy, iz = cells
        nx, ny, nz = self.grid['x'], self.grid['y'], self.grid['z']
        batch = torch.arange(points.shape[0], device=points.device).view(
            -1, *([1] * (points.dim() - 2)))
        flat = ((batch * nz + iz) * nx + ix) * ny + iy
        return torch.where(valid, flat, torch.full_like(flat, -1))

    # --------------------------------------------------------------- objects
    def parse_objects(self, metas: Sequence, num_cams: int):
        """Objects of frame 0 from ``metas`` (data samples, or metainfo
        dicts carrying ``'instances_2d'``) with the instance parser."""
        samples = []
        for meta in metas:
            if isinstance(meta, Mapping):
                meta = types.SimpleNamespace(**({'instances_2d': meta[
                    'instances_2d']} if 'instances_2d' in meta else {}))
            samples.append(meta)
        if not any(hasattr(s, 'instances_2d') for s in samples):
            raise ValueError('BEVFusionViewTransform: an instance_parser is '
                             'configured but no entry of metas has '
                             "'instances_2d'")
        return self.instance_parser(samples, 0, num_cams, self.image_size)

    # --------------------------------------------------------------- forward
    def forward(self, x: torch.Tensor, points=None,
                lidar2image: Optional[torch.Tensor] = None,
                camera_intrinsics: Optional[torch.Tensor] = None,
                camera2lidar: Optional[torch.Tensor] = None,
                img_aug_matrix: Optional[torch.Tensor] = None,
                lidar_aug_matrix: Optional[torch.Tensor] = None,
                metas: Optional[Sequence] = None, objects=None,
                **kwargs) -> torch.Tensor:
        """Depth net, lift and splat of one frame.

        Args:
            x: (B, N, C, fH, fW) image features.
            points, lidar2image: BEVFusion's, not used.
            camera_intrinsics: (B, N, 4, 4) (or 3x3) camera -> image.
            camera2lidar: (B, N, 4, 4) camera -> LiDAR.
            img_aug_matrix: (B, N, 4, 4) original -> augmented image.
            lidar_aug_matrix: (B, 4, 4) LiDAR -> augmented LiDAR.
            metas: per-sample metainfo dicts or data samples (objects are
                parsed from their ``instances_2d`` with an instance parser).
            objects: :class:`ObjectPixels` of the B*N images, instead of
                parsing ``metas``.

        Returns:
            (B, Z * out_channels, X, Y) BEV features (halved X, Y with
            ``downsample=2``).  :attr:`depth_outputs` then holds
            ``depth_logits`` (B*N, D, fH, fW), ``context``, ``objects``
            (None without), ``object_logits`` (with SPM) and ``geometry``.
        """
        if x.dim() != 5 or tuple(x.shape[2:]) != (self.in_channels,
                                                   *self.feature_size):
            raise ValueError(f'BEVFusionViewTransform: x expected (B, N, '
                             f'{self.in_channels}, {self.feature_size[0]}, '
                             f'{self.feature_size[1]}), got {tuple(x.shape)}')
        batch, num_cams = x.shape[:2]
        geometry = bevfusion_geometry(camera_intrinsics, camera2lidar,
                                      img_aug_matrix, lidar_aug_matrix)
        if geometry['cam2img'].shape[:2] != (batch, num_cams):
            raise ValueError(f'BEVFusionViewTransform: matrices are for '
                             f'{tuple(geometry["cam2img"].shape[:2])} cameras,'
                             f' x for {(batch, num_cams)}')
        mlp_input = build_mlp_input(geometry['cam2img'], geometry['img_aug'],
                                    geometry['cam2lidar'], geometry['bda'])
        feats = x.flatten(0, 1)
        if self._takes_objects:
            if objects is None and self.instance_parser is not None:
                objects = self.parse_objects(metas or [], num_cams)
            if objects is not None:
                objects = objects.to(x.device)
            out = self.depth_net(feats, mlp_input.to(x.dtype), objects)
        else:
            out = self.depth_net(feats, mlp_input.to(x.dtype))
        logits, context = out['depth_logits'], out['context']
        idx = self.voxel_index(self.lifted_points(geometry))  # (B,N,D,fH,fW)
        num_d = self.num_depth_bins
        fh, fw = self.feature_size
        channels = context.shape[1]
        depth_p = logits.softmax(1).permute(0, 2, 3, 1).reshape(-1, num_d)
        ctx_p = context.permute(0, 2, 3, 1).reshape(-1, channels)
        # contiguous: bev_pool views its index flat
        idx_p = idx.reshape(batch * num_cams, num_d, fh, fw).permute(
            0, 2, 3, 1).reshape(-1, num_d).contiguous()
        nx, ny, nz = self.grid['x'], self.grid['y'], self.grid['z']
        bev = bev_pool(depth_p, ctx_p, idx_p, batch * nz * nx * ny)
        bev = bev.view(batch, nz, nx, ny, channels).permute(0, 1, 4, 2, 3)
        bev = bev.reshape(batch, nz * channels, nx, ny)
        self.depth_outputs = dict(depth_logits=logits, context=context,
                                  objects=objects, geometry=geometry,
                                  object_logits=out.get('object_logits'))
        return self.downsample(bev)

    # ------------------------------------------------------------------ loss
    def loss(self, gt_depth: torch.Tensor,
             gt_depth_box: Optional[torch.Tensor] = None
             ) -> Dict[str, torch.Tensor]:
        """Our depth losses on the last :meth:`forward`'s depth logits.

        Args:
            gt_depth: (B*N, iH, iW) or (B, N, iH, iW) LiDAR depth (camera z)
                of the augmented images, 0 = no point (our
                ``PointsToDepthMaps``).
            gt_depth_box: the same shape, int64 index of the GT box each
                pixel's point lies in, -1 none (for the instance losses).

        Returns:
            ``loss_depth`` (with ``depth_loss``), ``loss_abs_depth`` and
            ``loss_rel_depth`` (with ``instance_depth_loss`` and objects),
            the names :class:`IABEV` logs.
        """
        if 'depth_logits' not in self.depth_outputs:
            raise ValueError('BEVFusionViewTransform.loss: call forward first')
        out = self.depth_outputs
        if gt_depth.dim() == 4:
            gt_depth = gt_depth.flatten(0, 1)
        losses = {}
        if self.depth_loss is not None:
            losses['loss_depth'] = self.depth_loss(out['depth_logits'],
                                                   gt_depth)
        if self.instance_depth_loss is not None and \
                out['objects'] is not None:
            if gt_depth_box is None:
                raise ValueError('BEVFusionViewTransform.loss: the instance '
                                 'depth loss needs gt_depth_box')
            if gt_depth_box.dim() == 4:
                gt_depth_box = gt_depth_box.flatten(0, 1)
            inst = self.instance_depth_loss(out['depth_logits'],
                                            out['objects'], gt_depth,
                                            gt_depth_box)
            losses.update({f'{k}_depth': v for k, v in inst.items()})
        return losses
