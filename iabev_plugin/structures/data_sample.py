"""The data sample that travels from the pipeline to the model and the metric.

Layout (``docs/architecture.md``, "Dataset sample"); every field is a tensor or an
mmengine data element, so ``sample.to(device)`` (what the data preprocessor calls)
moves all of it.
"""
from __future__ import annotations

import torch
from mmengine.structures import BaseDataElement, InstanceData

GEOMETRY_KEYS = ('cam2img', 'cam2lidar', 'img_aug', 'bda', 'prev2cur',
                 'cur2prev_cam')


class CameraGeometry(BaseDataElement):
    """The camera-geometry bundle of one sample (float32 tensors).

    Fields (F = 2 frames, index 0 = T, 1 = T-1; N cameras)::

        cam2img      (F, N, 4, 4) camera -> original pixels (u z, v z, z, 1)
        cam2lidar    (F, N, 4, 4) camera of frame f -> LiDAR frame of frame f
        img_aug      (F, N, 4, 4) original (u, v, d, 1) -> augmented (u', v', d, 1)
        bda          (4, 4)       LiDAR(T) -> augmented LiDAR(T)
        prev2cur     (4, 4)       LiDAR(T-1) -> LiDAR(T)
        cur2prev_cam (N, 4, 4)    camera n at T -> camera n at T-1

    Fields read as attributes (``geom.cam2img``) or items (``geom['cam2img']``).
    """

    def __getitem__(self, key: str) -> torch.Tensor:
        if key not in self._data_fields:
            raise KeyError(f'camera geometry has no {key!r}; it has '
                           f'{sorted(self._data_fields)}')
        return getattr(self, key)

    def __contains__(self, key: str) -> bool:  # type: ignore[override]
        return key in self._data_fields or key in self._metainfo_fields


class Det3DDataSample(BaseDataElement):
    """A multi-camera, two-frame 3D detection sample.

    Data fields (all optional until set):

    * ``gt_instances_3d`` (InstanceData): ``bboxes_3d`` (M, 9) float32 in the
      augmented LiDAR(T) frame, ``labels_3d`` (M,) int64.
    * ``pred_instances_3d`` (InstanceData): ``bboxes_3d`` (K, 9), ``scores_3d``
      (K,), ``labels_3d`` (K,) in the un-augmented LiDAR(T) frame (what the
      nuScenes metric reads; at test time ``bda`` is the identity).
    * ``geometry`` (:class:`CameraGeometry`).
    * ``gt_depth`` (N, H, W) float32 LiDAR depth, 0 = no point.
    * ``gt_depth_box`` (N, H, W) int64 GT box index of that LiDAR point, -1 none.
    * ``instances_2d`` (InstanceData): the 2D instances of both frames, flat:
      ``boxes`` (K, 4), ``labels`` (K,), ``scores`` (K,), ``masks`` (K, H, W)
      bool, ``frame_index`` (K,) (0 = T, 1 = T-1), ``img_index`` (K,) camera,
      ``gt_index`` (K,) index into ``gt_instances_3d`` (-1 unknown / not T).
    """

    # -- 3D instances -------------------------------------------------------
    @property
    def gt_instances_3d(self) -> InstanceData:
        return self._gt_instances_3d

    @gt_instances_3d.setter
    def gt_instances_3d(self, value: InstanceData) -> None:
        self.set_field(value, '_gt_instances_3d', dtype=InstanceData)

    @gt_instances_3d.deleter
    def gt_instances_3d(self) -> None:
        del self._gt_instances_3d

    @property
    def pred_instances_3d(self) -> InstanceData:
        return self._pred_instances_3d

    @pred_instances_3d.setter
    def pred_instances_3d(self, value: InstanceData) -> None:
        self.set_field(value, '_pred_instances_3d', dtype=InstanceData)

    @pred_instances_3d.deleter
    def pred_instances_3d(self) -> None:
        del self._pred_instances_3d

    # -- 2D instances -------------------------------------------------------
    @property
    def instances_2d(self) -> InstanceData:
        return self._instances_2d

    @instances_2d.setter
    def instances_2d(self, value: InstanceData) -> None:
        self.set_field(value, '_instances_2d', dtype=InstanceData)

    @instances_2d.deleter
    def instances_2d(self) -> None:
        del self._instances_2d

    # -- camera geometry ----------------------------------------------------
    @property
    def geometry(self) -> CameraGeometry:
        return self._geometry

    @geometry.setter
    def geometry(self, value: CameraGeometry) -> None:
        self.set_field(value, '_geometry', dtype=CameraGeometry)

    @geometry.deleter
    def geometry(self) -> None:
        del self._geometry

    # -- dense depth supervision -------------------------------------------
    @property
    def gt_depth(self) -> torch.Tensor:
        return self._gt_depth

    @gt_depth.setter
    def gt_depth(self, value: torch.Tensor) -> None:
        self.set_field(value, '_gt_depth', dtype=torch.Tensor)

    @gt_depth.deleter
    def gt_depth(self) -> None:
        del self._gt_depth

    @property
    def gt_depth_box(self) -> torch.Tensor:
        return self._gt_depth_box

    @gt_depth_box.setter
    def gt_depth_box(self, value: torch.Tensor) -> None:
        self.set_field(value, '_gt_depth_box', dtype=torch.Tensor)

    @gt_depth_box.deleter
    def gt_depth_box(self) -> None:
        del self._gt_depth_box

