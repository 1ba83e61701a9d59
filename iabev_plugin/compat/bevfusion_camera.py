"""IA-BEV's depth inside mmdetection3d's BEVFusion project, camera only.

Needs an mmdetection3d checkout with ``projects/BEVFusion`` on the Python
path (``projects/`` is in no mmdet3d wheel); imported from a config's
``custom_imports`` after ``projects.BEVFusion.bevfusion``.  Two pieces:

* :class:`BEVFusionCameraOnly` (``iabev.BEVFusionCameraOnly``): BEVFusion's
  detector with its camera branch only.  BEVFusion 1.4.0's ``BEVFusion``
  always builds and runs the LiDAR branch (``Voxelization``, sparse
  encoder: compiled ops); this subclass builds image backbone, neck, view
  transform, BEV decoder (``pts_backbone`` / ``pts_neck``) and head through
  mmdet3d's ``MODELS`` exactly as BEVFusion does, and feeds the camera BEV
  (no fuser) to the decoder.  Everything else is inherited.
* :class:`BEVFusionProjectedInstances2D` (``iabev.BEVFusionProjectedInstances2D``):
  the 2D instances our instance parser needs (IA-BEV's SPM decoders see the
  object pixels), from BEVFusion's pipeline keys: each GT box's 8 corners
  projected with ``img_aug_matrix @ lidar2img`` into each augmented image,
  the box of the corners in front of the camera, clipped; its mask is that
  rectangle (at test time from the dataset's ``eval_ann_info``: oracle
  instances, as our own configs' GT projection).  Put it after BEVFusion's ``ImageAug3D`` and before
  ``BEVFusionGlobalRotScaleTrans`` (the boxes are still in the frame
  ``lidar2img`` maps), and ``'instances_2d'`` into ``Pack3DDetInputs``'s
  ``meta_keys``: BEVFusion hands the metainfo to the view transform.
"""
from __future__ import annotations

from typing import Any, Dict, Optional, Sequence

import numpy as np
import torch
from mmcv.transforms import BaseTransform
from mmdet3d.registry import MODELS as MMDET3D_MODELS
from mmengine.structures import InstanceData

from iabev_plugin.registry import MODELS, TRANSFORMS

try:
    from projects.BEVFusion.bevfusion import BEVFusion
except ImportError as exc:       # say what is missing and where to get it
    raise ImportError(
        'iabev_plugin.compat.bevfusion_camera needs mmdetection3d\'s '
        'projects/BEVFusion on the Python path (an mmdetection3d v1.4.0 '
        'checkout, e.g. `make mmdet3d-checkout`, with PYTHONPATH=$MMDET3D_ROOT'
        '); with its extension modules unbuilt, import '
        f'iabev_plugin.compat.bevfusion_ops first ({exc})') from exc

__all__ = ['BEVFusionCameraOnly', 'BEVFusionProjectedInstances2D']

# corners nearer than this (m, camera z) are behind the image plane for us
NEAR_M = 0.1


@MODELS.register_module()
class BEVFusionCameraOnly(BEVFusion):
    """BEVFusion without the LiDAR branch (module docstring).

    Args: BEVFusion's camera keys (``data_preprocessor``, ``img_backbone``,
    ``img_neck``, ``view_transform``, ``pts_backbone``, ``pts_neck``,
    ``bbox_head``, ``init_cfg``).  LiDAR keys (``pts_voxel_encoder``,
    ``pts_middle_encoder``, ``fusion_layer``, ``voxelize_cfg``) are refused:
    this detector would silently not use them.
    """

    def __init__(self, data_preprocessor: Optional[dict] = None,
                 img_backbone: Optional[dict] = None,
                 img_neck: Optional[dict] = None,
                 view_transform: Optional[dict] = None,
                 pts_backbone: Optional[dict] = None,
                 pts_neck: Optional[dict] = None,
                 bbox_head: Optional[dict] = None,
                 init_cfg: Optional[dict] = None, **kwargs) -> None:
        lidar = sorted(k for k in ('pts_voxel_encoder', 'pts_middle_encoder',
                                   'fusion_layer') if kwargs.get(k))
        if data_preprocessor and data_preprocessor.get('voxelize_cfg'):
            lidar.append('data_preprocessor.voxelize_cfg')
        if lidar:
            raise ValueError('BEVFusionCameraOnly: camera only, but the '
                             f'config sets {", ".join(lidar)} (delete them '
                             'with _delete_=True)')
        if kwargs:
            raise TypeError('BEVFusionCameraOnly: unexpected arguments '
                            f'{sorted(kwargs)}')
        for name, cfg in (('img_backbone', img_backbone),
                          ('img_neck', img_neck),
                          ('view_transform', view_transform),
                          ('pts_backbone', pts_backbone),
                          ('bbox_head', bbox_head)):
            if cfg is None:
                raise ValueError(f'BEVFusionCameraOnly: {name} is required')
        # Base3DDetector's init, not BEVFusion's (which builds the LiDAR
        # branch): the children as BEVFusion builds them
        super(BEVFusion, self).__init__(data_preprocessor=data_preprocessor,
                                        init_cfg=init_cfg)
        self.img_backbone = MMDET3D_MODELS.build(img_backbone)
        self.img_neck = MMDET3D_MODELS.build(img_neck) if img_neck else None
        self.view_transform = MMDET3D_MODELS.build(view_transform)
        self.fusion_layer = None
        self.pts_backbone = MMDET3D_MODELS.build(pts_backbone)
        self.pts_neck = MMDET3D_MODELS.build(pts_neck) if pts_neck else None
        self.bbox_head = MMDET3D_MODELS.build(bbox_head)
        self.init_weights()

    def extract_feat(self, batch_inputs_dict: Dict[str, Any],
                     batch_input_metas: Sequence[dict], **kwargs):
        """Camera BEV -> BEV decoder; BEVFusion's matrices and image
        features as in ``BEVFusion.extract_feat``."""
        imgs = batch_inputs_dict.get('imgs')
        if imgs is None:
            raise KeyError("BEVFusionCameraOnly: inputs lack 'imgs' (pack "
                           "'img' with Pack3DDetInputs)")
        imgs = imgs.contiguous()

        def stack(key: str, default=None) -> torch.Tensor:
            return imgs.new_tensor(np.asarray(
                [m[key] if default is None else m.get(key, default)
                 for m in batch_input_metas]))

        x = self.extract_img_feat(
            imgs, None, stack('lidar2img'), stack('cam2img'),
            stack('cam2lidar'), stack('img_aug_matrix', np.eye(4)),
            stack('lidar_aug_matrix', np.eye(4)), batch_input_metas)
        x = self.pts_backbone(x)
        return self.pts_neck(x) if self.pts_neck is not None else x


@TRANSFORMS.register_module()
class BEVFusionProjectedInstances2D(BaseTransform):
    """``results['instances_2d']`` from the GT boxes (module docstring).

    Adds an :class:`InstanceData` of K instances over all cameras:
    ``masks`` (K, H, W) bool at the augmented image size, ``boxes`` (K, 4)
    x1, y1, x2, y2 (augmented pixels), ``labels`` (K,) (``gt_labels_3d``),
    ``scores`` (K,) ones, ``img_index`` (K,) camera, ``frame_index`` (K,)
    zeros (one frame).

    Args:
        min_pixels: instances whose clipped box covers fewer pixels are
            dropped.
    """

    def __init__(self, min_pixels: int = 1) -> None:
        if min_pixels < 1:
            raise ValueError(f'min_pixels: expected >= 1, got {min_pixels}')
        self.min_pixels = int(min_pixels)

    def transform(self, results: Dict[str, Any]) -> Dict[str, Any]:
        # training: LoadAnnotations3D's keys; test mode: mmdet3d's dataset
        # keeps the GT in 'eval_ann_info' (LoadAnnotations3D needs the
        # 'ann_info' a test-mode dataset does not give)
        ann = results if 'gt_bboxes_3d' in results else \
            results.get('eval_ann_info') or {}
        for key, where in (('img', results), ('lidar2img', results),
                           ('gt_bboxes_3d', ann), ('gt_labels_3d', ann)):
            if key not in where:
                raise KeyError(f'BEVFusionProjectedInstances2D: results lack '
                               f'{key!r} (after BEVFusion\'s ImageAug3D and '
                               "LoadAnnotations3D, or in 'eval_ann_info' in "
                               'test mode)')
        imgs = results['img']
        height, width = np.asarray(imgs[0]).shape[:2]
        lidar2img = np.asarray(results['lidar2img'], np.float64)
        aug = np.asarray(results.get('img_aug_matrix',
                                     [np.eye(4)] * len(imgs)), np.float64)
        boxes3d = ann['gt_bboxes_3d']
        corners = boxes3d.corners.numpy().astype(np.float64)   # (G, 8, 3)
        labels3d = np.asarray(ann['gt_labels_3d'], np.int64)
        homo = np.concatenate([corners, np.ones_like(corners[..., :1])], -1)
        out_boxes, out_labels, out_cams = [], [], []
        for cam in range(len(imgs)):
            proj = homo @ (aug[cam] @ lidar2img[cam]).T          # (G, 8, 4)
            depth = proj[..., 2]
            for g in range(len(corners)):
                front = depth[g] > NEAR_M
                if not front.any():
                    continue
                uv = proj[g, front, :2] / depth[g, front, None]
                x1, y1 = np.clip(uv.min(0), 0, [width, height])
                x2, y2 = np.clip(uv.max(0), 0, [width, height])
                if (np.floor(x2) - np.floor(x1)) * \
                        (np.floor(y2) - np.floor(y1)) < self.min_pixels:
                    continue
                out_boxes.append([x1, y1, x2, y2])
                out_labels.append(labels3d[g])
                out_cams.append(cam)
        num = len(out_boxes)
        masks = torch.zeros(num, height, width, dtype=torch.bool)
        for k, (x1, y1, x2, y2) in enumerate(out_boxes):
            masks[k, int(y1):int(np.ceil(y2)), int(x1):int(np.ceil(x2))] = True
        results['instances_2d'] = InstanceData(
            masks=masks,
            boxes=torch.tensor(np.asarray(out_boxes, np.float32).reshape(
                num, 4)),
            labels=torch.tensor(np.asarray(out_labels, np.int64)),
            scores=torch.ones(num),
            img_index=torch.tensor(np.asarray(out_cams, np.int64)),
            frame_index=torch.zeros(num, dtype=torch.int64))
        return results
