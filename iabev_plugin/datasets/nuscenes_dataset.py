"""Two-frame multi-camera nuScenes dataset (key frame T and key frame T-1)."""
from __future__ import annotations

import copy
import os
from typing import Any, Dict, List, Optional, Sequence, Set

import numpy as np
from mmengine.dataset import BaseDataset

from ..registry import DATASETS, TRANSFORMS, build_in_scope
from ..structures.classes import CAMERA_NAMES, NUSCENES_CLASSES
from ..structures.geometry import as_matrix, intrinsics_to_cam2img

# Box columns in the pipeline: (x, y, z, l, w, h, yaw, vx, vy).
_BOX_COLUMNS = 9


def read_info_file(path: str) -> Dict[str, Any]:
    """Load and validate an info pkl (the one switch point for the reader).

    Returns ``{'metainfo': dict, 'data_list': list}``; raises
    FileNotFoundError / ValueError / KeyError naming ``path``.
    """
    # Imported here: the converters package also loads the devkit converter
    # (shapely, pyquaternion), which reading an info file does not need.
    from .converters.infos import load_infos
    return load_infos(path)


@DATASETS.register_module()
class NuScenesTemporalDataset(BaseDataset):
    """nuScenes key frames with their previous key frame, for BEVDepth/IA-BEV.

    Every item handed to the pipeline is a dict describing frame T, with the
    previous key frame of the same scene under ``'prev'`` (the same frame
    again, ``prev_is_self=True``, for the first frame of a scene):

    ============== =============================================================
    key            value
    ============== =============================================================
    sample_idx     int, index in this dataset
    token          sample token; ``scene_token``, ``scene_name``, ``timestamp``
    cam_names      list of N camera names (the configured ``cameras``)
    img_paths      list of N absolute image paths; ``img_rel_paths`` as in the
                   info (the keys of the 2D-instance file)
    cam2img        (N, 4, 4) float64 camera -> original pixels
    lidar2cam      (N, 4, 4) float64 LiDAR(frame) -> camera; ``cam2lidar`` its
                   inverse
    cam2ego        (N, 4, 4) float64 camera -> ego calibration (when the info
                   has it; :class:`~.transforms.BEVDepthEgoFrame` needs it)
    lidar_path     absolute path of the LIDAR_TOP .pcd.bin
    lidar2ego, ego2global, lidar2global   (4, 4) float64
    gt_bboxes_3d   (M, 9) float64 ``(x, y, z, l, w, h, yaw, vx, vy)`` in the
                   frame's LiDAR frame (unknown velocity -> 0)
    gt_labels_3d   (M,) int64 indices into ``metainfo['classes']``
    gt_instance_tokens  list of M nuScenes instance tokens
    prev           the same keys (but ``prev``) for frame T-1
    prev_is_self   bool
    prev2cur       (4, 4) float64 LiDAR(T-1) -> LiDAR(T)
    cur2prev_cam   (N, 4, 4) float64 camera n at T -> camera n at T-1
    ============== =============================================================

    Args:
        ann_file: info pkl (``docs/architecture.md``, "Info file"), relative to
            ``data_root`` unless absolute.
        data_root: root the info's relative paths are joined to.
        cameras: the cameras to use, in order.  Every info must have them all.
        metainfo: ``dict(classes=[...])`` selects and orders the classes;
            boxes of other categories are dropped.
        use_valid_flag: drop boxes with ``bbox_3d_isvalid=False`` (no LiDAR
            and no radar point, as the devkit's evaluation filter does).
        filter_empty_gt: in training, drop key frames left without boxes.
        test_mode: evaluation mode (``filter_empty_gt`` does not apply; the
            GT is still parsed so that local metrics can use it).
        **kwargs: the rest of :class:`mmengine.dataset.BaseDataset`.
    """

    METAINFO = dict(classes=NUSCENES_CLASSES)

    def __init__(self,
                 ann_file: str,
                 data_root: str = '',
                 cameras: Sequence[str] = CAMERA_NAMES,
                 metainfo: Optional[dict] = None,
                 use_valid_flag: bool = True,
                 filter_empty_gt: bool = True,
                 test_mode: bool = False,
                 **kwargs) -> None:
        self.cameras = tuple(cameras)
        if not self.cameras:
            raise ValueError('cameras: expected at least one camera name')
        self.use_valid_flag = use_valid_flag
        self.filter_empty_gt = filter_empty_gt
        # the pipeline's transforms resolve in our scope under any default
        # scope (mmengine's Compose would use the caller's)
        kwargs['pipeline'] = [build_in_scope(TRANSFORMS, t)
                              if isinstance(t, dict) else t
                              for t in kwargs.get('pipeline', [])]
        super().__init__(ann_file=ann_file, metainfo=metainfo,
                         data_root=data_root, test_mode=test_mode, **kwargs)

    # ------------------------------------------------------------------ load
    def load_data_list(self) -> List[dict]:
        infos = read_info_file(self.ann_file)
        file_meta = infos['metainfo']
        # infos of a re-rendered world (same tokens, other calibration) refused
        from .converters.infos import check_database_source
        check_database_source(file_meta, self.data_root, name=self.ann_file)
        for key in ('dataset', 'version', 'info_version'):
            self._metainfo.setdefault(key, file_meta[key])
        self._metainfo['cameras'] = list(self.cameras)
        classes = list(self._metainfo['classes'])
        # info label -> configured label (-1: not a configured class)
        id2name = {v: k for k, v in file_meta['categories'].items()}
        unknown = [c for c in classes if c not in file_meta['categories']]
        if unknown:
            raise ValueError(
                f'{self.ann_file}: classes {unknown} are not in the info '
                f"file's categories {sorted(file_meta['categories'])}")
        self._label_map = {i: (classes.index(n) if n in classes else -1)
                           for i, n in id2name.items()}
        self._label_map[-1] = -1

        raw_list = infos['data_list']
        frames = [self._parse_frame(raw, i) for i, raw in enumerate(raw_list)]
        data_list = []
        for i, (raw, frame) in enumerate(zip(raw_list, frames)):
            prev_idx = raw['prev_idx']
            prev_is_self = prev_idx < 0
            prev = frames[i if prev_is_self else prev_idx]
            if not prev_is_self and prev['scene_token'] != frame['scene_token']:
                raise ValueError(
                    f'{self.ann_file}: data_list[{i}] (scene '
                    f"{frame['scene_token']}) has prev_idx {prev_idx} in "
                    f"another scene ({prev['scene_token']})")
            item = dict(frame)
            item['prev'] = copy.deepcopy(prev)
            item['prev_is_self'] = prev_is_self
            # LiDAR(T-1) -> global -> LiDAR(T)
            item['prev2cur'] = (np.linalg.inv(frame['lidar2global'])
                                @ prev['lidar2global'])
            # camera(T) -> LiDAR(T) -> LiDAR(T-1) -> camera(T-1)
            item['cur2prev_cam'] = (prev['lidar2cam']
                                    @ np.linalg.inv(item['prev2cur'])[None]
                                    @ frame['cam2lidar'])
            data_list.append(item)
        return data_list

    def _parse_frame(self, raw: dict, index: int) -> dict:
        """One info -> the per-frame part of a pipeline item (see class doc)."""
        where = f'{self.ann_file}: data_list[{index}]'
        images = raw['images']
        missing = [c for c in self.cameras if c not in images]
        if missing:
            raise ValueError(
                f'{where} (token {raw["token"]}) has no camera(s) {missing}: '
                f'the config asks for {len(self.cameras)} cameras '
                f'{list(self.cameras)}, the info file has {len(images)} '
                f'{sorted(images)}')
        lidar = raw['lidar_points']
        lidar2ego = as_matrix(lidar['lidar2ego'], (4, 4), f'{where} lidar2ego')
        ego2global = as_matrix(raw['ego2global'], (4, 4), f'{where} ego2global')
        cam2img = np.stack([
            intrinsics_to_cam2img(images[c]['cam2img']) for c in self.cameras])
        lidar2cam = np.stack([
            as_matrix(images[c]['lidar2cam'], (4, 4), f'{where} {c} lidar2cam')
            for c in self.cameras])
        rel_paths = [images[c]['img_path'] for c in self.cameras]
        # camera -> ego calibration (BEVDepthEgoFrame); old infos may lack it
        cam2ego = (np.stack([as_matrix(images[c]['cam2ego'], (4, 4),
                                       f'{where} {c} cam2ego')
                             for c in self.cameras])
                   if all('cam2ego' in images[c] for c in self.cameras)
                   else None)

        boxes, labels, tokens = [], [], []
        for inst in raw['instances']:
            label = self._label_map.get(inst['bbox_label_3d'], -1)
            if label < 0 or (self.use_valid_flag
                             and not inst['bbox_3d_isvalid']):
                continue
            box = np.zeros(_BOX_COLUMNS)
            box[:7] = inst['bbox_3d']
            vel = np.asarray(inst['velocity'], dtype=np.float64)
            box[7:9] = np.where(np.isfinite(vel), vel, 0.0)
            boxes.append(box)
            labels.append(label)
            tokens.append(inst['instance_token'])
        return dict(
            token=raw['token'],
            timestamp=float(raw['timestamp']),
            scene_token=raw['scene_token'],
            scene_name=raw['scene_name'],
            cam_names=list(self.cameras),
            img_rel_paths=rel_paths,
            img_paths=[self._abs(p) for p in rel_paths],
            cam2img=cam2img,
            lidar2cam=lidar2cam,
            cam2lidar=np.linalg.inv(lidar2cam),
            **({} if cam2ego is None else dict(cam2ego=cam2ego)),
            lidar_path=self._abs(lidar['lidar_path']),
            lidar2ego=lidar2ego,
            ego2global=ego2global,
            lidar2global=ego2global @ lidar2ego,
            gt_bboxes_3d=(np.stack(boxes) if boxes
                          else np.zeros((0, _BOX_COLUMNS))),
            gt_labels_3d=np.asarray(labels, dtype=np.int64),
            gt_instance_tokens=tokens,
        )

    def _abs(self, rel: str) -> str:
        return rel if os.path.isabs(rel) else os.path.join(self.data_root, rel)

    # ---------------------------------------------------------------- filter
    def filter_data(self) -> List[dict]:
        if self.test_mode or not self.filter_empty_gt:
            return self.data_list
        return [d for d in self.data_list if len(d['gt_labels_3d']) > 0]

    def get_cat_ids(self, idx: int) -> Set[int]:
        """Configured class indices present in key frame ``idx``."""
        return set(int(x) for x in self.get_data_info(idx)['gt_labels_3d'])
