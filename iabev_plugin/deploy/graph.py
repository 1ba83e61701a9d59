"""The inference graph of :class:`BEVDepth` / :class:`IABEV` on plain tensors.

:class:`ExportableDetector` wraps a built detector (sharing its weights) and
computes ``predict``'s numbers from tensors only, with ops that
``torch.onnx.export`` translates to standard ONNX.  Every part that is not
the eager module's own ``forward`` is listed here with what replaces it; the
replacements compute the same numbers up to float rounding (tested against
the eager model in ``tests/deploy/``):

==========================  ==================================================
eager                       export graph
==========================  ==================================================
``BEVDataPreprocessor``     uint8 BGR -> float, channel flip, mean / std, in
                            the graph (the same three ops)
``DeformConv2dPack``        (``DepthNet(use_dcn=True)``) the eager op itself:
                            :func:`~iabev_plugin.ops.deform_conv.
                            deform_conv2d` is ``GridSample`` (bilinear,
                            zeros) + a grouped ``MatMul`` in ONNX
``LSSViewTransformer``      :func:`~iabev_plugin.deploy.geometry.
                            frustum_voxel_index` (adjugate inverse instead of
                            ``linalg.solve``, float64 like eager) and
                            :func:`~iabev_plugin.ops.bev_pool_export.
                            bev_pool_scatter` instead of the CSR ``bev_pool``
``InstanceParser``          *outside the graph*: its output, the per-cell
                            object map with the objects' classes and boxes,
                            is an input (:func:`.inputs.instance_inputs`)
``ObjectPixels``            ``nonzero`` of the object map (pixels ascending,
                            as the parser orders them)
``StructuralPriorsDepth``   every group decoder runs on every object pixel
``Net`` (category mode)     and each pixel takes its group's result
                            (eager splits the pixels by group with a host
                            sync); G times the decoder FLOPs, same numbers
``SelfBoostingStereo``      every round runs on all P object pixels with an
                            ``active`` mask instead of shrinking the pixel
                            set; the submanifold convolutions gather their
                            3x3 neighbours through a pixel map and zero the
                            inactive ones (``where``), which is the
                            submanifold rule exactly
SBL matcher norms           eval ``BatchNorm1d`` as its affine map (the
                            functional batch norm over a data-dependent
                            number of sites makes ``torch.export`` guard)
``homography`` inverses     :func:`~iabev_plugin.deploy.geometry.inverse_4x4`
``bilinear_sample``         the same four corners in one gather, without
                            the custom autograd function
``CenterHead.predict``      raw maps, plus top-K decoding per task with a
                            ``det_valid`` mask (score threshold, centre
                            range) instead of dropping candidates; circle NMS
                            and ``inv(bda)`` run after the graph
                            (:func:`.inputs.postprocess`)
==========================  ==================================================

The F frames go through every per-image stage as one batch of F * B
samples (eager runs them one after the other; per image the numbers are the
same).

Inputs (``B`` dynamic, ``F = num_frames``, ``N`` cameras, ``H x W`` the
augmented image, ``h x w`` the depth grid ``H / s x W / s``; frame 0 = T,
1 = T-1; matrices as in ``docs/architecture.md``):

* ``imgs`` (B, F, N, 3, H, W) uint8 BGR, as ``PackTemporalInputs`` packs;
* ``cam2img``, ``img_aug``, ``cam2lidar`` (B, F, N, 4, 4) float32;
* ``bda`` (B, 4, 4); ``prev2cur`` (B, 4, 4) (two frames only);
* IA-BEV with stereo: ``cur2prev_cam`` (B, N, 4, 4);
* IA-BEV: ``object_map`` (B, F, N, h, w) int64 object of every depth-grid
  cell (-1 background), indexing ``object_labels`` (O,) int64 class
  (``NUSCENES_CLASSES``) and ``object_boxes`` (O, 4) float32
  ``(x1, y1, x2, y2)`` in augmented-image pixels; O dynamic (0 allowed).

Outputs: ``task{t}_{name}`` (B, c, Y, X) the head's raw maps (``heatmap``
logits, ``reg``, ``height``, ``dim``, ``rot``, ``vel``) and, with
``decode=True``, ``det_boxes`` (B, K, 9) (x, y, z, l, w, h, yaw, vx, vy) in
the BEV frame (augmented LiDAR(T)), ``det_scores`` (B, K), ``det_labels``
(B, K) int64 class index, ``det_valid`` (B, K) bool and ``det_index`` (B, K)
int64 flat index of the candidate in its task's heatmap (class * Y * X +
cell), tasks concatenated in order, ``K = sum_t min(max_num, C_t Y X)``,
each task's candidates by descending score.
"""
from __future__ import annotations

from typing import Dict, List, Optional, Sequence, Tuple

import torch
import torch.nn as nn
import torch.nn.functional as F
from torch import Tensor

from iabev_plugin.models.data_preprocessors import BEVDataPreprocessor
from iabev_plugin.models.depth.camera_params import build_mlp_input
from iabev_plugin.models.depth.depth_net import DepthNet
from iabev_plugin.models.depth.self_boosting_stereo import (
    _OUTSIDE_CELL, SelfBoostingStereo, hypotheses_to_bins)
from iabev_plugin.structures.camera_geometry import BatchCameraGeometry
from iabev_plugin.models.depth.spm_depth_net import StructuralPriorsDepthNet
from iabev_plugin.models.detectors import BEVDepth, IABEV
from iabev_plugin.models.view_transformers import LSSViewTransformer
from iabev_plugin.ops.bev_pool_export import bev_pool_scatter
from iabev_plugin.ops.deform_conv import DeformConv2dPack
from iabev_plugin.ops.homography import MIN_PREV_DEPTH, pixels_to_cells
from .geometry import frustum_voxel_index, inverse_4x4

__all__ = ['ExportableDetector', 'bilinear_sample_export',
           'warp_depth_hypotheses_export', 'masked_submanifold_conv3d']

HEAD_OUTPUTS = ('reg', 'height', 'dim', 'rot', 'vel', 'heatmap')
DET_OUTPUTS = ('det_boxes', 'det_scores', 'det_labels', 'det_valid',
               'det_index')


# ----------------------------------------------------------------- pieces --
def bilinear_sample_export(features: Tensor, image_index: Tensor,
                           cells: Tensor) -> Tensor:
    """:func:`~iabev_plugin.ops.homography.bilinear_sample` (forward) with
    one gather of the four corners: features (I, C, H, W), image_index (P,),
    cells (P, L, 2) continuous (x, y) cell coordinates -> (P, L, C).
    Corners and weights are eager's (``_corners``); out-of-map corners
    weigh zero."""
    num_img, c, h, w = features.shape
    num_l = cells.shape[1]
    rows = features.permute(0, 2, 3, 1).reshape(-1, c)        # (I*H*W, C)
    x, y = cells[..., 0], cells[..., 1]
    x0, y0 = torch.floor(x), torch.floor(y)
    fx, fy = (x - x0)[..., None], (y - y0)[..., None]
    # corners in eager's order: (dy, dx) = (0, 0), (0, 1), (1, 0), (1, 1)
    dx = torch.tensor([0, 1, 0, 1], device=cells.device)
    dy = torch.tensor([0, 0, 1, 1], device=cells.device)
    xi = x0.long()[..., None] + dx                             # (P, L, 4)
    yi = y0.long()[..., None] + dy
    wx = torch.where(dx == 1, fx, 1 - fx)
    wy = torch.where(dy == 1, fy, 1 - fy)
    inside = (xi >= 0) & (xi < w) & (yi >= 0) & (yi < h)
    weight = (wx * wy * inside).to(features.dtype)
    flat = image_index[:, None, None] * (h * w) \
        + yi.clamp(0, h - 1) * w + xi.clamp(0, w - 1)
    corners = rows.index_select(0, flat.reshape(-1)).reshape(
        -1, num_l, 4, c)
    return (corners * weight[..., None]).sum(2)


def warp_depth_hypotheses_export(uv: Tensor, depth: Tensor,
                                 image_index: Tensor, cam2img_cur: Tensor,
                                 img_aug_cur: Tensor, cur2prev_cam: Tensor,
                                 cam2img_prev: Tensor, img_aug_prev: Tensor
                                 ) -> Tuple[Tensor, Tensor]:
    """:func:`~iabev_plugin.ops.homography.warp_depth_hypotheses` with
    :func:`inverse_4x4`: uv (P, 2), depth (P, L), image_index (P,), matrices
    (I, 4, 4) -> uv_prev (P, L, 2) augmented pixels of T-1, z_prev (P, L)."""
    mat = cam2img_prev @ cur2prev_cam @ inverse_4x4(cam2img_cur)
    aff = inverse_4x4(img_aug_cur)[image_index]                   # (P, 4, 4)
    u0 = (aff[:, :2, :2] @ uv.unsqueeze(-1)).squeeze(-1) + aff[:, :2, 3]
    m = mat[image_index]
    ray = (m[:, :3, :2] @ u0.unsqueeze(-1)).squeeze(-1) + m[:, :3, 2]
    xyz = depth.unsqueeze(-1) * ray.unsqueeze(1) + m[:, None, :3, 3]
    z = xyz[..., 2]
    safe_z = torch.where(z > MIN_PREV_DEPTH, z, torch.ones_like(z))
    uv_orig = xyz[..., :2] / safe_z.unsqueeze(-1)
    aug = img_aug_prev[image_index]
    uv_prev = uv_orig @ aug[:, :2, :2].transpose(-1, -2) \
        + (aug[:, None, :2, 2] * z.unsqueeze(-1) + aug[:, None, :2, 3])
    return uv_prev, z


def pixel_neighbours(pixel_index: Tensor, num_cells: int,
                     feat_hw: Tuple[int, int], kernel_hw: Tuple[int, int]
                     ) -> Tuple[Tensor, Tensor]:
    """The (ky, kx) neighbourhood of every object pixel among the object
    pixels.

    Args:
        pixel_index: (P,) unique flat indices into (I, H, W).
        num_cells: I * H * W.
        feat_hw: (H, W).
        kernel_hw: odd (ky, kx).

    Returns:
        nbr (P, ky*kx) int64 index into the P pixels of the neighbour at tap
        ``(dy, dx)`` (row-major, the conv weight order; 0 where there is
        none) and found (P, ky*kx) bool.
    """
    h, w = feat_hw
    num_p = pixel_index.shape[0]
    pix_map = torch.full((num_cells,), -1, dtype=torch.int64,
                         device=pixel_index.device)
    pix_map = pix_map.index_put(
        (pixel_index,), torch.arange(num_p, device=pixel_index.device))
    img = pixel_index // (h * w)
    cell = pixel_index % (h * w)
    row, col = cell // w, cell % w
    ry, rx = kernel_hw[0] // 2, kernel_hw[1] // 2
    dy = torch.arange(-ry, ry + 1, device=pixel_index.device)
    dx = torch.arange(-rx, rx + 1, device=pixel_index.device)
    dy, dx = dy.repeat_interleave(len(dx)), dx.repeat(len(dy))
    ny = row[:, None] + dy
    nx = col[:, None] + dx
    inside = (ny >= 0) & (ny < h) & (nx >= 0) & (nx < w)
    flat = img[:, None] * (h * w) + ny.clamp(0, h - 1) * w + nx.clamp(0, w - 1)
    nbr = pix_map[flat]
    found = inside & (nbr >= 0)
    return nbr.clamp(min=0), found


def masked_submanifold_conv3d(x: Tensor, weight: Tensor,
                              bias: Optional[Tensor], nbr: Tensor,
                              valid: Tensor) -> Tensor:
    """Submanifold 3D conv over full columns of sites with a neighbour table.

    Site ``(p, z)`` is hypothesis ``z`` of pixel ``p``; ``x`` (P, L, C_in).
    ``out[p, z] = bias + sum_{kz, ky, kx} W[:, :, kz, ky, kx] @
    x[nbr[p, (ky, kx)], z + kz - rz]`` over the taps with ``valid`` (the
    neighbour is an active site) and ``0 <= z + kz - rz < L``: the rule of
    :func:`~iabev_plugin.ops.sparse_conv.submanifold_conv3d` on column sites
    (``SparseSites.from_columns``), dilation 1.

    Args:
        x: (P, L, C_in).
        weight: (C_out, C_in, KZ, KY, KX), conv3d layout, odd sizes.
        bias: (C_out,) or None.
        nbr, valid: (P, KY*KX) from :func:`pixel_neighbours` (``valid`` also
            false where the neighbour, or the pixel itself, is inactive).

    Returns:
        (P, L, C_out); rows of inactive pixels are meaningless.
    """
    c_out, c_in, kz, ky, kx = weight.shape
    num_l = x.shape[1]
    rz = kz // 2
    gathered = x.index_select(0, nbr.reshape(-1)).reshape(
        -1, ky * kx, num_l, c_in)
    gathered = torch.where(valid[:, :, None, None], gathered,
                           torch.zeros_like(gathered))
    padded = F.pad(gathered, (0, 0, rz, rz))              # pad along L
    taps = torch.stack([padded[:, :, z:z + num_l] for z in range(kz)], 1)
    taps = taps.permute(0, 3, 1, 2, 4).reshape(-1, kz * ky * kx * c_in)
    w = weight.permute(2, 3, 4, 1, 0).reshape(kz * ky * kx * c_in, c_out)
    out = taps @ w
    if bias is not None:
        out = out + bias
    return out.reshape(-1, num_l, c_out)


def _channel_norm(norm: nn.Module, x: Tensor) -> Tensor:
    """An eval-mode ``BatchNorm1d`` (or ``Identity``) over the last dim of
    x (..., C) as the affine map it is: ``(x - mean) / sqrt(var + eps) *
    weight + bias``.  (``F.batch_norm`` on the data-dependent number of
    sites makes ``torch.export`` guard on its size.)"""
    if isinstance(norm, nn.Identity):
        return x
    if not isinstance(norm, nn.BatchNorm1d) or norm.training or \
            norm.running_mean is None:
        raise ValueError(f'export: SBL matcher norms must be eval-mode '
                         f'BatchNorm1d with running statistics (or none), '
                         f'got {norm}')
    out = (x - norm.running_mean) / torch.sqrt(norm.running_var + norm.eps)
    if norm.affine:
        out = out * norm.weight + norm.bias
    return out


# --------------------------------------------------------------- detector --
class ExportableDetector(nn.Module):
    """``predict`` of a BEVDepth / IABEV as a tensors-in, tensors-out module
    (module docstring: inputs, outputs and what replaces the eager parts).

    Args:
        model: a built :class:`BEVDepth` or :class:`IABEV` (weights shared,
            put it in ``eval()`` mode).
        decode: add the top-K decoded candidates to the outputs.

    Raises:
        ValueError: for components the export does not cover (named).
    """

    def __init__(self, model: BEVDepth, decode: bool = True) -> None:
        super().__init__()
        if not isinstance(model, BEVDepth):
            raise ValueError(f'ExportableDetector: expected a BEVDepth or '
                             f'IABEV model, got {type(model).__name__}')
        self.model = model
        self.decode = bool(decode)
        self.is_iabev = isinstance(model, IABEV)
        self.with_stereo = self.is_iabev and model.stereo is not None and \
            model.stereo.rounds > 0
        self._check_components()
        head = model.bbox_head
        self.task_maps: List[Tuple[str, ...]] = [
            tuple(n for n in HEAD_OUTPUTS if n in th.heads)
            for th in head.task_heads]
        y, x = head.bbox_coder.grid_size[1], head.bbox_coder.grid_size[0]
        self.task_topk = [min(head.bbox_coder.max_num, c * y * x)
                          for c in head.num_classes]

    # ------------------------------------------------------------- checks --
    def _check_components(self) -> None:
        m = self.model
        if not isinstance(m.data_preprocessor, BEVDataPreprocessor):
            raise ValueError(f'export: model.data_preprocessor must be a '
                             f'BEVDataPreprocessor, got '
                             f'{type(m.data_preprocessor).__name__}')
        if not isinstance(m.view_transformer, LSSViewTransformer):
            raise ValueError(f'export: model.view_transformer must be an '
                             f'LSSViewTransformer, got '
                             f'{type(m.view_transformer).__name__}')
        depth_type = StructuralPriorsDepthNet if self.is_iabev else DepthNet
        if type(m.depth_net) is not depth_type:
            raise ValueError(
                f'export: {type(m).__name__}.depth_net must be a '
                f'{depth_type.__name__}, got {type(m.depth_net).__name__}')
        inner = m.depth_net.depth_net if self.is_iabev else m.depth_net
        if type(inner) is not DepthNet:
            raise ValueError(f'export: the shared depth net must be a '
                             f'DepthNet, got {type(inner).__name__}')
        # depth_conv[4]: identity, or BEVDepth's deformable conv
        # (use_dcn=True), whose pure-PyTorch op exports as it is (one
        # GridSample + a grouped MatMul; tests/deploy/test_export_dcn.py)
        dcn = inner.depth_conv[4]
        if not isinstance(dcn, (nn.Identity, DeformConv2dPack)):
            raise ValueError(
                f'export: DepthNet.depth_conv[4] must be an Identity or a '
                f'DeformConv2dPack (use_dcn=True), got {type(dcn).__name__}')
        if self.with_stereo:
            sbl = m.stereo
            if not isinstance(sbl, SelfBoostingStereo):
                raise ValueError(f'export: IABEV.stereo must be a '
                                 f'SelfBoostingStereo, got '
                                 f'{type(sbl).__name__}')
            # readings the graph implements (docs/readings.md); refuse the
            # others rather than export a silently different graph
            if getattr(m, 'stereo_fusion', 'product') != 'product':
                raise ValueError(f"export: IABEV(stereo_fusion="
                                 f"{m.stereo_fusion!r}) is not exported; the "
                                 "graph implements 'product'")
            if getattr(sbl, 'sigma_unit', 'metre') != 'metre':
                raise ValueError(f"export: SelfBoostingStereo(sigma_unit="
                                 f"{sbl.sigma_unit!r}) is not exported; the "
                                 "graph implements 'metre'")
            if getattr(sbl, 'cost_sampling', 'centre') != 'centre':
                raise ValueError(f"export: SelfBoostingStereo(cost_sampling="
                                 f"{sbl.cost_sampling!r}) is not exported; "
                                 "the graph implements 'centre' (one sample "
                                 'per cell)')
            # issue-20 matcher levers that change inference (stereo_loss,
            # stereo_moving_speed and joint_frame_encoding do not: training
            # only / equal in eval mode)
            if getattr(sbl, 'hypothesis_spacing', 'uniform') != 'uniform':
                raise ValueError(f"export: SelfBoostingStereo("
                                 f"hypothesis_spacing="
                                 f"{sbl.hypothesis_spacing!r}) is not "
                                 "exported; the graph implements 'uniform'")
            if getattr(sbl, 'min_baseline', 0.0) > 0:
                raise ValueError(f'export: SelfBoostingStereo(min_baseline='
                                 f'{sbl.min_baseline}) is not exported; the '
                                 'graph runs stereo on every image')
            if getattr(m, 'stereo_frames', 'current') != 'current':
                raise ValueError(f"export: IABEV(stereo_frames="
                                 f"{m.stereo_frames!r}) is not exported; the "
                                 "graph implements 'current' (stereo for "
                                 'frame T only, T-1 mono)')
            if sbl.score == 'conv':
                if sbl.backend == 'dense':
                    raise ValueError(
                        "export: SelfBoostingStereo(backend='dense') is not "
                        'exported (its dense cost volume is not the '
                        "submanifold rule); use backend='torch' (same "
                        'weights)')
                for conv in list(sbl.matcher.convs) + [sbl.matcher.out_conv]:
                    if conv.dilation != (1, 1, 1):
                        raise ValueError(f'export: SBL matcher convs need '
                                         f'dilation 1, got {conv.dilation}')

    # ------------------------------------------------------------- names --
    def input_names(self) -> List[str]:
        names = ['imgs', 'cam2img', 'img_aug', 'cam2lidar', 'bda']
        if self.model.num_frames == 2:
            names.append('prev2cur')
        if self.with_stereo:
            names.append('cur2prev_cam')
        if self.is_iabev:
            names += ['object_map', 'object_labels', 'object_boxes']
        return names

    def output_names(self) -> List[str]:
        names = [f'task{t}_{n}' for t, maps in enumerate(self.task_maps)
                 for n in maps]
        return names + (list(DET_OUTPUTS) if self.decode else [])

    # ------------------------------------------------------------ forward --
    def forward(self, imgs: Tensor, cam2img: Tensor, img_aug: Tensor,
                cam2lidar: Tensor, bda: Tensor,
                prev2cur: Optional[Tensor] = None,
                cur2prev_cam: Optional[Tensor] = None,
                object_map: Optional[Tensor] = None,
                object_labels: Optional[Tensor] = None,
                object_boxes: Optional[Tensor] = None) -> Tuple[Tensor, ...]:
        """See the module docstring; returns the outputs in
        :meth:`output_names` order."""
        m = self.model
        num_frames = m.num_frames
        img_hw = (int(imgs.shape[-2]), int(imgs.shape[-1]))
        geometry = dict(cam2img=cam2img, img_aug=img_aug, cam2lidar=cam2lidar,
                        bda=bda)
        if prev2cur is not None:
            geometry['prev2cur'] = prev2cur
        if cur2prev_cam is not None:
            geometry['cur2prev_cam'] = cur2prev_cam
        # The frames go through every per-image stage as one batch of
        # F * B samples, frame-major (index f * B + b); per image the
        # numbers are eager's frame-by-frame ones.
        x = self._normalise(imgs).transpose(0, 1).flatten(0, 2)
        feat, stereo_feat = self._encode(x)                  # (F*B*N, ...)
        bundle = BatchCameraGeometry.of(geometry)
        geos = [bundle.frame(f) for f in range(num_frames)]
        geo = {k: torch.cat([g[k] for g in geos], 0) for k in (
            'cam2img', 'img_aug', 'cam2lidar', 'bda', 'cam2bev')}
        mlp_input = build_mlp_input(geo['cam2img'], geo['img_aug'],
                                    geo['cam2lidar'], geo['bda'])
        if self.is_iabev:
            logits, context = self._iabev_depth(
                feat, stereo_feat, mlp_input, geometry, object_map,
                object_labels, object_boxes, img_hw)
        else:
            out = m.depth_net(feat, mlp_input)
            logits, context = out['depth_logits'], out['context']
        bev = self._lift(logits.softmax(1), context, geo)   # (F*B, C, Y, X)
        _, channels, size_y, size_x = bev.shape
        # torch.cat(per-frame BEV maps, 1): channels frame-major
        bev = bev.reshape(num_frames, -1, channels, size_y, size_x).transpose(
            0, 1).reshape(-1, num_frames * channels, size_y, size_x)
        bev_feats = m.bev_encoder(bev)
        if isinstance(bev_feats, Tensor):
            bev_feats = [bev_feats]
        preds = m.bbox_head(list(bev_feats))
        outputs = [pred[n] for pred, maps in zip(preds, self.task_maps)
                   for n in maps]
        if self.decode:
            outputs += list(self.decode_topk(preds))
        return tuple(outputs)

    def _normalise(self, imgs: Tensor) -> Tensor:
        pre = self.model.data_preprocessor
        x = imgs.float()
        if pre.bgr_to_rgb:
            x = x.flip(3)
        return (x - pre.mean) / pre.std

    def _encode(self, imgs: Tensor) -> Tuple[Tensor, Optional[Tensor]]:
        m = self.model
        out = m.img_neck(m.img_backbone(imgs))
        if isinstance(out, dict):
            return out['img_feat'], out.get('stereo_feat')
        return (out[0] if isinstance(out, (list, tuple)) else out), None

    def _lift(self, depth: Tensor, context: Tensor,
              geo: Dict[str, Tensor]) -> Tensor:
        """LSSViewTransformer.forward with the export voxel index and
        scatter pooling: depth (B*N, D, h, w), context (B*N, C, h, w) ->
        (B, C, Y, X)."""
        vt = self.model.view_transformer
        batch = geo['cam2img'].shape[0]
        bn, num_d, h, w = depth.shape
        channels = context.shape[1]
        idx = frustum_voxel_index((h, w), vt.feat_stride, vt.depth_bins,
                                  vt.bev, geo['cam2img'], geo['img_aug'],
                                  geo['cam2bev'])
        depth_p = depth.permute(0, 2, 3, 1).reshape(-1, num_d)
        ctx_p = context.permute(0, 2, 3, 1).reshape(-1, channels)
        idx_p = idx.reshape(-1, num_d, h, w).permute(0, 2, 3, 1).reshape(
            -1, num_d)
        cells = vt.num_y * vt.num_x
        bev = bev_pool_scatter(depth_p, ctx_p, idx_p, batch * cells)
        return bev.reshape(-1, vt.num_y, vt.num_x, channels).permute(
            0, 3, 1, 2)

    # -------------------------------------------------------------- IA-BEV --
    def _iabev_depth(self, feat: Tensor, stereo_feat: Optional[Tensor],
                     mlp_input: Tensor, geometry: Dict[str, Tensor],
                     object_map: Tensor, labels: Tensor, boxes: Tensor,
                     img_hw: Tuple[int, int]) -> Tuple[Tensor, Tensor]:
        """SPM logits of all frames' images (+ SBL stereo for T): feat
        (F*B*N, C, h, w) frame-major -> (F*B*N, D, h, w) logits and
        (F*B*N, C_ctx, h, w) context."""
        m = self.model
        num_frames = m.num_frames
        owner = object_map.transpose(0, 1).reshape(-1)       # (F*B*N*h*w,)
        pixel_index = torch.nonzero(owner >= 0).reshape(-1)   # ascending
        object_id = owner.index_select(0, pixel_index)
        box_hw = torch.stack([(boxes[:, 3] - boxes[:, 1]) / img_hw[0],
                              (boxes[:, 2] - boxes[:, 0]) / img_hw[1]], 1)
        group = m.instance_parser.class_group[labels]
        logits, context = self._spm(feat, mlp_input, pixel_index, object_id,
                                    group, box_hw, owner)
        if self.with_stereo:
            _, depth_bins, h, w = logits.shape
            owner_t = object_map[:, 0].reshape(-1)   # frame T: first block
            pixel_t = torch.nonzero(owner_t >= 0).reshape(-1)
            per_frame = stereo_feat.reshape(num_frames, -1,
                                            *stereo_feat.shape[1:])
            stereo = self._stereo(per_frame[0], per_frame[1], geometry,
                                  pixel_t, (h, w), img_hw)
            rows = torch.zeros((owner.shape[0], depth_bins),
                               dtype=stereo.dtype, device=stereo.device)
            rows = rows.index_put((pixel_t,), stereo)
            logits = logits + rows.reshape(-1, h, w, depth_bins).permute(
                0, 3, 1, 2)
        return logits, context

    def _spm(self, x: Tensor, mlp_input: Tensor, pixel_index: Tensor,
             object_id: Tensor, group: Tensor, box_hw: Tensor,
             owner: Tensor) -> Tuple[Tensor, Tensor]:
        """StructuralPriorsDepthNet.forward without the split by group."""
        spm: StructuralPriorsDepthNet = self.model.depth_net
        trunk = spm.depth_net.forward_features(x, mlp_input)
        feat = trunk['depth_feat']
        shared = spm.depth_net.depth_logit_conv(feat)
        if spm.decoders is None:
            return shared, trunk['context']
        num_images, depth_bins, h, w = shared.shape
        shared_rows = shared.permute(0, 2, 3, 1).reshape(-1, depth_bins)
        feat_rows = feat.permute(0, 2, 3, 1).reshape(-1, feat.shape[1])
        shared_obj = shared_rows.index_select(0, pixel_index)     # (P, D)
        img, pos = pixel_index // (h * w), pixel_index % (h * w)
        nbr_img, nbr_pos, nbr_valid = spm._neighbours(img, pos, object_id,
                                                      owner, (h, w))
        taps = nbr_img.shape[1]
        patches = feat_rows.index_select(
            0, (nbr_img * (h * w) + nbr_pos).reshape(-1)).reshape(
            -1, taps, feat.shape[1]) * nbr_valid[..., None].to(feat.dtype)
        deltas = torch.stack([dec(patches, dec.gate(box_hw)[object_id])
                              for dec in spm.decoders])          # (G, P, D)
        if spm.decoder_mode == 'parallel':
            delta = deltas.mean(0)
        else:
            pixel_group = group[object_id]
            delta = torch.gather(deltas, 0, pixel_group.view(1, -1, 1).expand(
                1, -1, depth_bins)).squeeze(0)
        object_logits = shared_obj + delta if spm.residual else delta
        merged = shared_rows.index_put((pixel_index,), object_logits)
        merged = merged.reshape(-1, h, w, depth_bins).permute(0, 3, 1, 2)
        return merged, trunk['context']

    def _stereo(self, feat_cur: Tensor, feat_prev: Tensor,
                geometry: Dict[str, Tensor], pixel_index: Tensor,
                feat_hw: Tuple[int, int], img_hw: Tuple[int, int]) -> Tensor:
        """SelfBoostingStereo._forward with masked rounds: stereo logits
        (P, D) of the object pixels of frame T."""
        sbl: SelfBoostingStereo = self.model.stereo
        dtype = torch.promote_types(feat_cur.dtype, torch.float32)
        feat_cur, feat_prev = feat_cur.to(dtype), feat_prev.to(dtype)
        stride_s = img_hw[0] / feat_cur.shape[2]
        h, w = feat_hw
        s = self.model.instance_parser.stride
        sg = BatchCameraGeometry.of(geometry).stereo_pair()
        mats = [sg[k].reshape(-1, 4, 4).to(dtype) for k in (
            'cam2img_cur', 'img_aug_cur', 'cur2prev_cam', 'cam2img_prev',
            'img_aug_prev')]
        num_images = feat_cur.shape[0]
        img = pixel_index // (h * w)
        cell = pixel_index % (h * w)
        row, col = cell // w, cell % w
        uv = torch.stack([(col + 0.5) * s - 0.5, (row + 0.5) * s - 0.5],
                         -1).to(dtype)
        f_cur = bilinear_sample_export(
            feat_cur, img, pixels_to_cells(uv, stride_s)[:, None])[:, 0]
        centers = sbl.bin_centers.to(dtype)
        nbr = found = None
        if sbl.score == 'conv':
            k = sbl.matcher.out_conv.kernel_size
            nbr, found = pixel_neighbours(pixel_index, num_images * h * w,
                                          (h, w), (k[1], k[2]))
        zeros = torch.zeros_like(pixel_index, dtype=dtype)
        active = torch.ones_like(pixel_index, dtype=torch.bool)
        lo = zeros + sbl.depth_min
        hi = zeros + sbl.depth_max
        prob_out = torch.zeros((pixel_index.shape[0], sbl.num_bins),
                               dtype=dtype, device=pixel_index.device)
        for r in range(sbl.rounds):
            num_l = sbl.num_hypotheses[r]
            steps = torch.linspace(0, 1, num_l, device=uv.device, dtype=dtype)
            hyps = lo[:, None] + (hi - lo)[:, None] * steps
            uv_prev, z_prev = warp_depth_hypotheses_export(uv, hyps, img,
                                                           *mats)
            cells = pixels_to_cells(uv_prev, stride_s)
            cells = torch.where((z_prev > MIN_PREV_DEPTH)[..., None], cells,
                                torch.full_like(cells, _OUTSIDE_CELL))
            f_prev = bilinear_sample_export(feat_prev, img, cells)
            cost = sbl._cost_volume(f_cur, f_prev)              # (P, L, C_v)
            if sbl.score == 'correlation':
                logits = cost.mean(-1) / sbl.temperature
            else:
                valid = found & active[nbr] & active[:, None]
                logits = self._matcher(cost, nbr, valid)
            prob = logits.softmax(1)
            mu, sigma = sbl._moments(prob, hyps)
            filtered = sigma < sbl.sigma_thr
            last = r == sbl.rounds - 1
            done = active if last else active & filtered
            binned = hypotheses_to_bins(prob, lo, hi, centers)
            prob_out = torch.where(done[:, None], binned, prob_out)
            if last:
                break
            active = active & ~filtered
            half = (sbl.range_sigmas * sigma).clamp_min(sbl.min_half_range)
            lo = torch.where(active, (mu - half).clamp(sbl.depth_min,
                                                       sbl.depth_max), lo)
            hi = torch.where(active, (mu + half).clamp(sbl.depth_min,
                                                       sbl.depth_max), hi)
        return torch.log(prob_out + sbl.log_eps)

    def _matcher(self, cost: Tensor, nbr: Tensor, valid: Tensor) -> Tensor:
        """SparseMatcher.forward on masked column sites: (P, L, C_v) ->
        (P, L) logits."""
        matcher = self.model.stereo.matcher
        x = cost
        for conv, norm in zip(matcher.convs, matcher.norms):
            y = masked_submanifold_conv3d(x, conv.weight, conv.bias, nbr,
                                          valid)
            x = F.relu(_channel_norm(norm, y))
        out = masked_submanifold_conv3d(x, matcher.out_conv.weight,
                                        matcher.out_conv.bias, nbr, valid)
        return out.squeeze(-1)

    # -------------------------------------------------------------- decode --
    def decode_topk(self, preds: Sequence[Dict[str, Tensor]]
                    ) -> Tuple[Tensor, ...]:
        """CenterPointBBoxCoder.decode up to its filtering, for every task;
        the filter becomes the ``det_valid`` mask (module docstring).  When
        every task keeps the same K (the usual case), the tasks are decoded
        together: one gather of all regression maps, the same formulas."""
        scores, flats = [], []
        for t, pred in enumerate(preds):
            heatmap = pred['heatmap'].float().sigmoid()
            s, f = heatmap.reshape(heatmap.shape[0], -1).topk(
                self.task_topk[t], dim=1)
            scores.append(s)
            flats.append(f)
        if len(set(self.task_topk)) > 1:
            parts = [self._decode_tasks([p], [s], [f], [t])
                     for t, (p, s, f) in enumerate(zip(preds, scores, flats))]
            return tuple(torch.cat(v, 1) for v in zip(*parts))
        return self._decode_tasks(preds, scores, flats,
                                  list(range(len(preds))))

    def _decode_tasks(self, preds: Sequence[Dict[str, Tensor]],
                      scores: Sequence[Tensor], flats: Sequence[Tensor],
                      tasks: Sequence[int]) -> Tuple[Tensor, ...]:
        """Decode the top-K of tasks with equal K together: scores / flats
        (B, K) per task -> the DET_OUTPUTS, (B, T*K, ...) task-major."""
        head = self.model.bbox_head
        coder = head.bbox_coder
        keys = [k for k in ('reg', 'height', 'dim', 'rot', 'vel')
                if k in head.reg_keys]
        score = torch.stack(list(scores), 1)                      # (B, T, K)
        flat = torch.stack(list(flats), 1)
        batch, num_t, k = score.shape
        size_y, size_x = preds[0]['heatmap'].shape[-2:]
        pos = flat % (size_y * size_x)
        maps = torch.stack([torch.cat([p[n].float() for n in keys], 1)
                            for p in preds], 1)            # (B, T, R, Y, X)
        num_r = maps.shape[2]
        code = maps.reshape(batch, num_t, num_r, -1).gather(
            3, pos[:, :, None, :].expand(-1, -1, num_r, -1)).transpose(2, 3)
        cell = torch.stack([pos % size_x, pos // size_x], -1).to(code.dtype)
        xy = ((cell + code[..., 0:2]) * code.new_tensor(coder.cell_size)
              + code.new_tensor(coder.origin))
        dims = code[..., 3:6].exp() if coder.norm_bbox else code[..., 3:6]
        yaw = torch.atan2(code[..., 6:7], code[..., 7:8])
        parts = [xy, code[..., 2:3], dims, yaw]
        if coder.with_velocity:
            parts.append(code[..., 8:10])
        boxes = torch.cat(parts, -1)                       # (B, T, K, code)
        keep = score > coder.score_threshold
        if coder.post_center_range is not None:
            rng = boxes.new_tensor(coder.post_center_range)
            keep = keep & ((boxes[..., :3] >= rng[:3])
                           & (boxes[..., :3] <= rng[3:])).all(-1)
        # class index: task t's local label l -> its global class
        width = max(len(head._task_global_labels[t]) for t in tasks)
        table = torch.tensor(
            [head._task_global_labels[t][i] if i < len(
                head._task_global_labels[t]) else -1
             for t in tasks for i in range(width)], device=flat.device)
        local = flat // (size_y * size_x)
        task_row = torch.arange(num_t, device=flat.device).view(1, -1, 1)
        labels = table[task_row * width + local]
        return (boxes.reshape(batch, num_t * k, -1),
                score.reshape(batch, -1), labels.reshape(batch, -1),
                keep.reshape(batch, -1), flat.reshape(batch, -1))
