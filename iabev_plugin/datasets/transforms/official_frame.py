"""BEVDepth's BEV frame (the key frame's ego frame) instead of our LiDAR frame.

Our pipeline and model work in the key frame's LiDAR frame
(``docs/architecture.md``).  The official BEVDepth works in an ego frame
(``bevdepth/datasets/nusc_det_dataset.py``):

* camera n of frame f is lifted with ``sensor2keyego = inv(E_n(T)) @ C_n(f)``
  (nusc_det_dataset.py:425-475), ``E_n(T)`` the ego pose at the timestamp of
  camera n's key-frame image, ``C_n(f)`` camera n's pose (both to global);
  for the key frame that is the calibration ``cam2ego``;
* the GT boxes (and so the predictions) are in the ego frame of the *mean*
  of the six cameras' ego poses (``np.mean`` of their quaternions and
  translations, nusc_det_dataset.py:547-576), which the evaluator also uses
  to go back to the global frame;
* the camera descriptor of the DepthNet is built from the key frame's
  ``sensor2ego`` for every sweep (``base_lss_fpn.py:214-218``).

:class:`BEVDepthEgoFrame` re-expresses a pipeline sample in that frame, so
that a converted official checkpoint sees exactly the geometry it was trained
with (a model trained from scratch is consistent either way).  Put it right
after the loading transforms (before ``ImageAug3D`` / ``BEVAug``), pass its
``bev2lidar`` to the data sample (``PackTemporalInputs(meta_keys=... +
('bev2lidar',))``; the detector maps its predictions back to the LiDAR frame
the metric expects) and build the detector with
``camera_params_frame='key'``.  ``configs/bevdepth/
bevdepth_r50_2key_256x704_official-conventions_nus.py`` does all of it.
"""
from __future__ import annotations

import numpy as np

from ...registry import TRANSFORMS
from ...structures.boxes import transform_boxes
from ...structures.geometry import transform_points
from .base import BaseTransform, require


def rotation_to_quaternion(rot: np.ndarray) -> np.ndarray:
    """(3, 3) rotation -> unit quaternion (w, x, y, z) with w >= 0."""
    m = np.asarray(rot, dtype=np.float64)
    trace = np.trace(m)
    if trace > 0:
        s = 2.0 * np.sqrt(1.0 + trace)
        q = [0.25 * s, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s,
             (m[1, 0] - m[0, 1]) / s]
    else:
        i = int(np.argmax(np.diag(m)))
        j, k = (i + 1) % 3, (i + 2) % 3
        s = 2.0 * np.sqrt(1.0 + m[i, i] - m[j, j] - m[k, k])
        q = np.empty(4)
        q[0] = (m[k, j] - m[j, k]) / s
        q[1 + i] = 0.25 * s
        q[1 + j] = (m[j, i] + m[i, j]) / s
        q[1 + k] = (m[k, i] + m[i, k]) / s
    q = np.asarray(q, dtype=np.float64)
    q /= np.linalg.norm(q)
    return -q if q[0] < 0 else q


def quaternion_to_rotation(q: np.ndarray) -> np.ndarray:
    """Quaternion (w, x, y, z), normalised first -> (3, 3) rotation."""
    w, x, y, z = np.asarray(q, dtype=np.float64) / np.linalg.norm(q)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def mean_pose(poses: np.ndarray) -> np.ndarray:
    """BEVDepth's mean of (N, 4, 4) rigid poses: the component-wise mean of
    their quaternions (signs aligned with the first; normalised) and of their
    translations, as a (4, 4) pose."""
    poses = np.asarray(poses, dtype=np.float64)
    quats = np.stack([rotation_to_quaternion(p[:3, :3]) for p in poses])
    quats[(quats @ quats[0]) < 0] *= -1
    out = np.eye(4)
    out[:3, :3] = quaternion_to_rotation(quats.mean(0))
    out[:3, 3] = poses[:, :3, 3].mean(0)
    return out


@TRANSFORMS.register_module()
class BEVDepthEgoFrame(BaseTransform):
    """Move a sample from the LiDAR(T) frame to BEVDepth's key-ego frame.

    Needs (from ``NuScenesTemporalDataset``, before any augmentation):
    ``cam2lidar``, ``lidar2cam``, ``cam2ego`` (N, 4, 4), ``lidar2global``,
    ``gt_bboxes_3d``, ``prev`` (with ``cam2lidar``, ``lidar2global``);
    ``points`` if loaded.

    With ``E_n`` the ego pose of camera n's key-frame image
    (``lidar2global @ cam2lidar[n] @ inv(cam2ego[n])``), ``K`` the mean of
    the ``E_n`` (:func:`mean_pose`) and ``lidar2bev = inv(K) @ lidar2global``:

    * frame T: ``cam2lidar[n] <- cam2ego[n]`` (what the lift and the camera
      descriptor use), ``lidar2cam[n] <- lidar2cam[n] @ inv(lidar2bev)`` (the
      exact projection of points of the new frame: depth maps and 2D GT
      silhouettes are unchanged), boxes and points ``<- lidar2bev``;
    * frame T-1: ``cam2lidar[n] <- inv(E_n) @ lidar2global(T-1) @
      cam2lidar(T-1)[n]`` (camera n at T-1 into the ego frame of camera n at
      T) and ``prev2cur <- I``; T-1's ``lidar2cam`` and boxes stay in T-1's
      LiDAR frame (only the 2D instances use them; with ``prev_is_self``
      T-1's ``lidar2cam`` is T's new one); ``cur2prev_cam`` is a
      camera-to-camera motion and does not change;
    * sets ``bev2lidar = inv(lidar2bev)`` (4, 4) float64.

    ``cam2lidar`` is no longer ``inv(lidar2cam)`` afterwards: the official
    lift uses the per-camera ego frames, its boxes the mean one.
    """

    def transform(self, results: dict) -> dict:
        who = type(self).__name__
        require(results, ['cam2lidar', 'lidar2cam', 'cam2ego', 'lidar2global',
                          'gt_bboxes_3d', 'prev', 'prev2cur'], who)
        if 'bda' in results or 'img_aug' in results:
            raise ValueError(f'{who} must run before ImageAug3D / BEVAug '
                             '(right after the loading transforms)')
        prev = results['prev']
        require(prev, ['cam2lidar', 'lidar2global'], f'{who} (prev)')
        cam2ego = np.asarray(results['cam2ego'], dtype=np.float64)
        lidar2global = np.asarray(results['lidar2global'], dtype=np.float64)
        cam2global = lidar2global[None] @ results['cam2lidar']
        ego_cam2global = cam2global @ np.linalg.inv(cam2ego)      # E_n
        key_ego2global = mean_pose(ego_cam2global)                # K
        lidar2bev = np.linalg.inv(key_ego2global) @ lidar2global
        bev2lidar = np.linalg.inv(lidar2bev)

        if len(results['gt_bboxes_3d']):
            results['gt_bboxes_3d'] = transform_boxes(results['gt_bboxes_3d'],
                                                      lidar2bev)
        if 'points' in results:
            results['points'] = transform_points(
                results['points'], lidar2bev).astype(results['points'].dtype)
        results['lidar2cam'] = np.asarray(results['lidar2cam']) @ bev2lidar
        results['cam2lidar'] = cam2ego.copy()

        prev_cam2global = (np.asarray(prev['lidar2global'])[None]
                           @ prev['cam2lidar'])
        prev['cam2lidar'] = np.linalg.inv(ego_cam2global) @ prev_cam2global
        if results.get('prev_is_self', False):
            # T-1 is T again: its 2D GT silhouettes use T's (moved) boxes
            prev['lidar2cam'] = results['lidar2cam'].copy()
        results['prev2cur'] = np.eye(4)
        results['bev2lidar'] = bev2lidar
        return results
