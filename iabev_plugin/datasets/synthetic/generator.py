"""``make_synthetic_world``: render scenes into a real nuScenes database.

Layout on disk: docs/architecture.md, "Synthetic world on disk".  Everything
is written into a hidden temporary folder next to ``out_dir`` and renamed into
place at the very end, so a failure never leaves a partial database.
"""
from __future__ import annotations

import hashlib
import json
import os
import re
import shutil
import uuid
from dataclasses import dataclass
from pathlib import Path
from typing import Dict, List, Optional, Sequence, Tuple, Union

import cv2
import numpy as np

from ...structures.classes import NUSCENES_CLASSES
from ...utils.io import apply_umask, atomic_write, remove_stale_temporaries
from ...utils.validation import check_output_dir
from ..instance_files import dump_instances2d
from . import rig as rig_mod
from .camera import JPEG_QUALITY, part_corners, render_camera, shadow_raster
from .catalog import CLASS_CATEGORY, visibility_token
from .database import Database, make_token, matrix_quaternion, yaw_quaternion
from .lidar import LidarScan, scan
from .moving_share import (MovingShare, annotation_weights,
                           resolve_moving_share, thin_to_moving_share)
from .scene import SceneLayout, build_scene
from .segmentor import simulate_detections

RENDERER_VERSION = '1.0'
# The marker file synthetic_world.json names this generator: --overwrite
# replaces only folders that carry it (is_synthetic_world).
GENERATOR_NAME = 'iabev_plugin.datasets.synthetic'
KEYFRAME_INTERVAL_US = 500_000        # 2 Hz key frames
KEYFRAME_JITTER_US = 4_000            # real key frames are not exactly 0.5 s apart
BASE_TIMESTAMP_US = 1_533_000_000_000_000
SCENE_TIME_STRIDE_US = 3_600_000_000  # one hour between scenes
# Objects are annotated when any part of them may be within LiDAR range
# (centre distance minus half the box diagonal, from the ego origin).
ANNOTATION_RANGE = rig_mod.LIDAR_MAX_RANGE + 1.5
DEFAULT_IMAGE_SIZE = (256, 704)
SUPPORTED_VERSIONS = ('v1.0-trainval', 'v1.0-mini')
SEGMENTOR_FILE = 'instances2d/segmentor.json'
AUTO_WORKERS_MIN_FRAMES = 50          # smaller worlds render in-process
# Image size limits.  Rendering one camera frame holds about this many bytes
# a pixel at its peak (z-buffer, shading, masks, LiDAR depth in float64;
# measured: 187 B/px marginal, peak RSS growth 256 B/px at 1024x2048), per
# rendering process; a size whose frames do not fit the available memory is
# refused before anything is allocated.  MAX_IMAGE_PIXELS is a fixed cap
# (16 M pixels: 4096x4096, ten times a nuScenes camera's 1600x900) so that
# the limit does not depend on the machine for absurd sizes.
RENDER_BYTES_PER_PIXEL = 256
MAX_IMAGE_PIXELS = 4096 * 4096
# The world's own list of the files it wrote ({relative path: [size,
# sha256]}), and the files written into it afterwards by create-data
# (``derived``): --overwrite deletes exactly these, unchanged.
MANIFEST_FILE = 'synthetic_world.files.json'
# Tables whose records belong to one scene (merged from worker processes).
PER_SCENE_TABLES = ('log', 'calibrated_sensor', 'sample', 'ego_pose', 'sample_data',
                    'sample_annotation', 'instance', 'scene')
PathLike = Union[str, os.PathLike]

# Random streams of a scene (``np.random.default_rng([seed, scene, stream, ...])``).
(STREAM_LAYOUT, STREAM_RIG, STREAM_TIME, STREAM_LIDAR, STREAM_CAMERA, STREAM_SEGMENTOR,
 STREAM_MOVING_SHARE) = range(7)


def scene_names(num_scenes: int, num_val_scenes: int, version: str) -> List[str]:
    """Real nuScenes scene names: ``num_train`` train names then val names."""
    from nuscenes.utils import splits
    train, val = (splits.mini_train, splits.mini_val) if version.endswith('mini') \
        else (splits.train, splits.val)
    num_train = num_scenes - num_val_scenes
    if num_train > len(train) or num_val_scenes > len(val):
        raise ValueError(f'{version} has {len(train)} train / {len(val)} val scene names; '
                         f'asked for {num_train} / {num_val_scenes}')
    return list(train[:num_train]) + list(val[:num_val_scenes])


def default_num_val_scenes(num_scenes: int) -> int:
    """One val scene in five (at least one when there are two scenes or more)."""
    return 0 if num_scenes < 2 else max(1, num_scenes // 5)


def scene_layout(seed: int, scene_index: int, samples_per_scene: int,
                 moving_share: Optional[Dict[str, float]] = None) -> SceneLayout:
    """The world model of a scene (exactly what the generator renders).

    ``moving_share`` (``{class: share}``, see :mod:`.moving_share`) removes
    objects after the scene is built, in an order drawn from its own stream
    ``STREAM_MOVING_SHARE``, until every named class has that share of moving
    annotations (counted over the scene's key frames); None builds the scene
    as it always was.
    """
    duration = (samples_per_scene - 1) * (KEYFRAME_INTERVAL_US + KEYFRAME_JITTER_US) * 1e-6
    layout = build_scene(np.random.default_rng([seed, scene_index, STREAM_LAYOUT]),
                         duration + 0.1)
    if moving_share:
        times = keyframe_times_us(seed, scene_index, samples_per_scene)
        weights = annotation_weights(annotation_mask(layout, times))
        layout = thin_to_moving_share(
            layout, weights, moving_share,
            np.random.default_rng([seed, scene_index, STREAM_MOVING_SHARE]))
    return layout


def scene_rig(seed: int, scene_index: int, image_size: Tuple[int, int],
              num_cams: int) -> List[rig_mod.Sensor]:
    """The calibrated sensors of a scene (cameras, then LIDAR_TOP)."""
    return rig_mod.make_rig(np.random.default_rng([seed, scene_index, STREAM_RIG]),
                            image_size, num_cams)


def keyframe_times_us(seed: int, scene_index: int, samples_per_scene: int) -> np.ndarray:
    """(K,) int64 LiDAR key-frame times of a scene, microseconds from its start."""
    rng = np.random.default_rng([seed, scene_index, STREAM_TIME])
    jitter = rng.integers(-KEYFRAME_JITTER_US, KEYFRAME_JITTER_US + 1, samples_per_scene)
    jitter[0] = 0
    return np.arange(samples_per_scene, dtype=np.int64) * KEYFRAME_INTERVAL_US + jitter


def lidar_scan_at(layout: SceneLayout, lidar: rig_mod.Sensor, t_us: int, seed: int,
                  scene_index: int, sample_index: int, beams: int = rig_mod.LIDAR_BEAMS,
                  bins: int = rig_mod.LIDAR_AZIMUTH_BINS) -> Tuple[LidarScan, np.ndarray]:
    """The key-frame sweep of a sample and the ego pose (4, 4) at its time."""
    t = t_us * 1e-6
    ego2global = layout.ego_pose(t)
    parts = layout.parts_at(t)
    rng = np.random.default_rng([seed, scene_index, STREAM_LIDAR, sample_index])
    return scan(layout, parts, part_corners(parts), ego2global @ lidar.sensor2ego,
                ego2global, rng, beams, bins), ego2global


def frame_static_shadow(layout: SceneLayout, t_us: int):
    """Ground shadows of everything that does not move, around the ego at the
    key frame's time (drawn once per key frame, shared by its cameras)."""
    t = t_us * 1e-6
    parts = layout.parts_at(t)
    return shadow_raster(parts, part_corners(parts), layout.appearance.sun,
                         layout.ego_pose(t)[:2, 3], select=~moving_parts(layout, parts))


def camera_frame(layout: SceneLayout, cam: rig_mod.Sensor, t_us: int,
                 image_size: Tuple[int, int], seed: int, scene_index: int, sample_index: int,
                 cam_index: int, static_shadow=None):
    """Render camera ``cam`` of key frame ``t_us`` at its own trigger time.

    Returns:
        the :class:`CameraRender`, ego -> global (4, 4) and camera -> global
        (4, 4) at the camera's time.
    """
    if static_shadow is None:
        static_shadow = frame_static_shadow(layout, t_us)
    tc = (t_us + cam.time_offset_us) * 1e-6
    ego = layout.ego_pose(tc)
    cam2global = ego @ cam.sensor2ego
    parts = layout.parts_at(tc)
    corners = part_corners(parts)
    shadow = shadow_raster(parts, corners, layout.appearance.sun, None,
                           select=moving_parts(layout, parts), base=static_shadow)
    rng = np.random.default_rng([seed, scene_index, STREAM_CAMERA, sample_index, cam_index])
    out = render_camera(layout, parts, corners, shadow, cam2global, cam.intrinsic,
                        image_size, rng)
    return out, ego, cam2global


def moving_parts(layout: SceneLayout, parts) -> np.ndarray:
    """(K,) bool: the part belongs to a moving object."""
    speed = np.array([np.hypot(*o.velocity) for o in layout.objects] + [0.0])
    return speed[parts.obj] > 0   # clutter (obj = -1) takes the trailing 0


def boxes_point_counts(points_global: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """(M,) number of points inside each box (x, y, z, l, w, h, yaw), boundary
    included (each box counted on its own, as the devkit's ``points_in_box``)."""
    from scipy.spatial import cKDTree
    out = np.zeros(len(boxes), np.int64)
    if len(boxes) == 0 or len(points_global) == 0:
        return out
    tree = cKDTree(points_global[:, :2])
    radius = np.hypot(boxes[:, 3], boxes[:, 4]) / 2 + 1e-6
    for m, idx in enumerate(tree.query_ball_point(boxes[:, :2], radius)):
        if not idx:
            continue
        d = points_global[idx, :3] - boxes[m, :3]
        c, s = np.cos(boxes[m, 6]), np.sin(boxes[m, 6])
        inside = ((np.abs(d[:, 0] * c + d[:, 1] * s) <= boxes[m, 3] / 2)
                  & (np.abs(-d[:, 0] * s + d[:, 1] * c) <= boxes[m, 4] / 2)
                  & (np.abs(d[:, 2]) <= boxes[m, 5] / 2))
        out[m] = int(inside.sum())
    return out


def annotation_mask(layout: SceneLayout, times_us: np.ndarray) -> np.ndarray:
    """(K, O) bool: object o is annotated in key frame k.

    An object is annotated from the first to the last key frame in which it is
    within ``ANNOTATION_RANGE`` (plus half its diagonal) of the ego (gaps
    filled, so that its chain of annotations is contiguous, as in nuScenes).
    """
    num_obj = len(layout.objects)
    out = np.zeros((len(times_us), num_obj), bool)
    if num_obj == 0:
        return out
    for k, t_us in enumerate(times_us.tolist()):
        t = t_us * 1e-6
        ego = layout.ego_pose(t)[:2, 3]
        boxes = layout.boxes_at(t)
        reach = ANNOTATION_RANGE + np.hypot(boxes[:, 3], boxes[:, 4]) / 2
        out[k] = np.hypot(*(boxes[:, :2] - ego).T) <= reach
    seen = out.any(0)
    first = np.argmax(out, 0)
    last = len(times_us) - 1 - np.argmax(out[::-1], 0)
    k = np.arange(len(times_us))[:, None]
    return seen[None] & (k >= first[None]) & (k <= last[None])


@dataclass
class WorldConfig:
    num_scenes: int
    samples_per_scene: int
    num_cams: int
    image_size: Tuple[int, int]
    seed: int
    version: str
    num_val_scenes: int
    lidar_beams: int = rig_mod.LIDAR_BEAMS
    lidar_azimuth_bins: int = rig_mod.LIDAR_AZIMUTH_BINS
    moving_share: Optional[Dict[str, float]] = None


def _render_scene(db: Database, cfg: WorldConfig, root: Path, scene_index: int, name: str,
                  segmentor: Dict[str, list], pbar) -> dict:
    """Render one scene into ``root`` and its records into ``db``."""
    seed = cfg.seed
    layout = scene_layout(seed, scene_index, cfg.samples_per_scene, cfg.moving_share)
    sensors = scene_rig(seed, scene_index, cfg.image_size, cfg.num_cams)
    cams, lidar = sensors[:-1], sensors[-1]
    times = keyframe_times_us(seed, scene_index, cfg.samples_per_scene)
    base_us = BASE_TIMESTAMP_US + scene_index * SCENE_TIME_STRIDE_US
    logname = f'synth-s{seed}-{scene_index:04d}'
    tok = lambda *k: make_token(seed, scene_index, *k)  # noqa: E731

    log_token, scene_token = tok('log'), tok('scene')
    db.add('log', {'token': log_token, 'logfile': logname, 'vehicle': 'synth-zoe',
                   'date_captured': '2018-08-01', 'location': 'synthetic-city'})
    cs_token = {}
    for s in sensors:
        cs_token[s.channel] = tok('calibrated_sensor', s.channel)
        db.add('calibrated_sensor', {
            'token': cs_token[s.channel], 'sensor_token': db.sensor(s.channel, s.modality),
            'translation': s.translation, 'rotation': matrix_quaternion(s.sensor2ego),
            'camera_intrinsic': s.intrinsic.tolist()})
    for s in cams:
        (root / 'samples' / s.channel).mkdir(parents=True, exist_ok=True)
    (root / 'samples' / 'LIDAR_TOP').mkdir(parents=True, exist_ok=True)

    num_obj = len(layout.objects)
    classes_of = [o.name for o in layout.objects]
    sample_tokens = [tok('sample', k) for k in range(len(times))]
    sd_tokens = {s.channel: [tok('sample_data', s.channel, k) for k in range(len(times))]
                 for s in sensors}
    ann_rows: List[dict] = []      # per annotation, before the links
    annotate = annotation_mask(layout, times)
    h, w = cfg.image_size
    for k, t_us in enumerate(times.tolist()):
        ts = base_us + t_us
        db.add('sample', {'token': sample_tokens[k], 'timestamp': ts,
                          'prev': sample_tokens[k - 1] if k else '',
                          'next': sample_tokens[k + 1] if k + 1 < len(times) else '',
                          'scene_token': scene_token})

        def add_sample_data(sensor, stamp, ego2global, filename, fileformat, height, width):
            sd_tok = sd_tokens[sensor.channel][k]
            # As in the real database, an ego pose shares its sample_data's token.
            db.add('ego_pose', {'token': sd_tok, 'timestamp': stamp,
                                'rotation': matrix_quaternion(ego2global),
                                'translation': ego2global[:3, 3].tolist()})
            db.add('sample_data', {
                'token': sd_tok, 'sample_token': sample_tokens[k], 'ego_pose_token': sd_tok,
                'calibrated_sensor_token': cs_token[sensor.channel], 'timestamp': stamp,
                'fileformat': fileformat, 'is_key_frame': True, 'height': height,
                'width': width, 'filename': filename,
                'prev': sd_tokens[sensor.channel][k - 1] if k else '',
                'next': sd_tokens[sensor.channel][k + 1] if k + 1 < len(times) else ''})

        # LiDAR key frame (defines the sample time and the annotations).
        sweep, ego2global = lidar_scan_at(layout, lidar, t_us, seed, scene_index, k,
                                          cfg.lidar_beams, cfg.lidar_azimuth_bins)
        fname = f'samples/LIDAR_TOP/{logname}__LIDAR_TOP__{ts}.pcd.bin'
        sweep.points.astype(np.float32).tofile(root / fname)
        add_sample_data(lidar, ts, ego2global, fname, 'pcd', 0, 0)
        t = t_us * 1e-6
        boxes = layout.boxes_at(t)
        near = annotate[k]
        lidar2global = ego2global @ lidar.sensor2ego
        pts_g = sweep.points[:, :3] @ lidar2global[:3, :3].T + lidar2global[:3, 3]
        counts = np.zeros(num_obj, np.int64)
        counts[near] = boxes_point_counts(pts_g, boxes[near])

        # Cameras, each at its own trigger time.
        visible = np.zeros(num_obj, np.int64)
        silhouette = np.zeros(num_obj, np.int64)
        static_shadow = frame_static_shadow(layout, t_us)
        for ci, cam in enumerate(cams):
            stamp = ts + cam.time_offset_us
            tc = (t_us + cam.time_offset_us) * 1e-6
            out, ego_c, cam2global = camera_frame(layout, cam, t_us, cfg.image_size, seed,
                                                  scene_index, k, ci, static_shadow)
            fname = f'samples/{cam.channel}/{logname}__{cam.channel}__{stamp}.jpg'
            cv2.imwrite(str(root / fname), out.image,
                        [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])
            add_sample_data(cam, stamp, ego_c, fname, 'jpg', h, w)
            vis_ids = out.instance[out.instance >= 0]
            visible += np.bincount(vis_ids, minlength=num_obj)[:num_obj]
            silhouette += out.silhouette[:num_obj]
            centers = layout.boxes_at(tc)[:, :3] if num_obj else np.zeros((0, 3))
            dist = np.linalg.norm(centers - cam2global[:3, 3], axis=1)
            segmentor[fname] = simulate_detections(
                out.instance, classes_of, dist,
                np.random.default_rng([seed, scene_index, STREAM_SEGMENTOR, k, ci]),
                NUSCENES_CLASSES)
        for i in np.nonzero(near)[0].tolist():
            o = layout.objects[i]
            frac = visible[i] / silhouette[i] if silhouette[i] else 0.0
            ann_rows.append({'obj': i, 'k': k, 'box': boxes[i], 'num_lidar_pts': int(counts[i]),
                             'visibility': visibility_token(frac), 'attribute': o.attribute})
        if pbar is not None:
            pbar.update(1)

    _write_annotations(db, layout, ann_rows, sample_tokens, tok)
    first, last = sample_tokens[0], sample_tokens[-1]
    db.add('scene', {'token': scene_token, 'log_token': log_token,
                     'nbr_samples': len(times), 'first_sample_token': first,
                     'last_sample_token': last, 'name': name,
                     'description': f'synthetic street, seed {seed}, scene {scene_index}'})
    return {'name': name, 'token': scene_token, 'log': logname,
            'road_origin': layout.road_origin.tolist(), 'road_yaw': layout.road_yaw,
            'ego_speed': layout.ego_speed, 'num_objects': num_obj,
            'num_annotations': len(ann_rows)}


def _write_annotations(db: Database, layout: SceneLayout, rows: List[dict],
                       sample_tokens: Sequence[str], tok) -> None:
    """sample_annotation (with prev / next chains) and instance records.

    ``rows`` hold every sample of an object's annotated span (see
    :func:`annotation_mask`), so each chain is contiguous as in nuScenes.
    """
    by_obj: Dict[int, Dict[int, dict]] = {}
    for r in rows:
        by_obj.setdefault(r['obj'], {})[r['k']] = r
    for obj_idx in sorted(by_obj):
        o = layout.objects[obj_idx]
        ks = sorted(by_obj[obj_idx])
        inst = tok('instance', obj_idx)
        ann_toks = {k: tok('sample_annotation', obj_idx, k) for k in range(ks[0], ks[-1] + 1)}
        order = list(range(ks[0], ks[-1] + 1))
        for j, k in enumerate(order):
            r = by_obj[obj_idx][k]
            box = r['box']
            db.add('sample_annotation', {
                'token': ann_toks[k], 'sample_token': sample_tokens[k], 'instance_token': inst,
                'visibility_token': r['visibility'],
                'attribute_tokens': [db.attribute_token[r['attribute']]] if r['attribute']
                else [],
                'translation': [float(box[0]), float(box[1]), float(box[2])],
                'size': [float(box[4]), float(box[3]), float(box[5])],   # w, l, h
                'rotation': yaw_quaternion(float(box[6])),
                'prev': ann_toks[order[j - 1]] if j else '',
                'next': ann_toks[order[j + 1]] if j + 1 < len(order) else '',
                'num_lidar_pts': r['num_lidar_pts'], 'num_radar_pts': 0})
        db.add('instance', {'token': inst, 'category_token': db.category_token[
            CLASS_CATEGORY[o.name]], 'nbr_annotations': len(order),
            'first_annotation_token': ann_toks[order[0]],
            'last_annotation_token': ann_toks[order[-1]]})


def make_synthetic_world(out_dir: PathLike, num_scenes: int = 10, samples_per_scene: int = 30,
                         num_cams: int = 6, image_size: Tuple[int, int] = DEFAULT_IMAGE_SIZE,
                         seed: int = 0, version: str = 'v1.0-trainval', progress: bool = True,
                         num_val_scenes: Optional[int] = None,
                         overwrite: bool = False, lidar_beams: int = rig_mod.LIDAR_BEAMS,
                         lidar_azimuth_bins: int = rig_mod.LIDAR_AZIMUTH_BINS,
                         num_workers: Optional[int] = None,
                         moving_share: MovingShare = None) -> Path:
    """Render a synthetic street world as a nuScenes database.

    Args:
        out_dir: dataroot to create (must not exist or be empty, unless
            ``overwrite``).  Hidden leftovers of killed runs next to it
            (``.NAME.tmp-PID-*``) are removed first.
        num_scenes: number of scenes (logs); train scenes come first.
        samples_per_scene: key frames per scene (2 Hz).
        num_cams: cameras (the first ``num_cams`` of ``CAMERA_NAMES``).
        image_size: (H, W) of every image.  The default 256x704 is the
            model's input size: on real nuScenes it is the 1600x900 image
            resized by 0.44 with the top cropped, so configs run without a
            resize and rendering stays cheap.
        seed: everything (layout, tokens, noise) is a function of the seed.
        version: 'v1.0-trainval' or 'v1.0-mini' (table folder and split names).
        progress: show a tqdm bar over key frames.
        num_val_scenes: scenes given devkit val-split names (default one in five).
        overwrite: replace an existing non-empty ``out_dir`` that holds a
            world written by this function (and at most info files written
            into it); any other folder is refused and left untouched.
        lidar_beams: LiDAR beams over the +10..-30 degree field (32 as nuScenes).
        lidar_azimuth_bins: LiDAR azimuth steps per revolution (1080 ~ 0.33 deg;
            fewer makes tiny test worlds cheaper).
        num_workers: processes rendering scenes in parallel (default: one per
            CPU for worlds of 50+ key frames, else in-process).  The output
            does not depend on it.
        moving_share: share of moving annotations per detection class
            (:mod:`iabev_plugin.datasets.synthetic.moving_share`): None (the
            default) keeps the world's own shares, and the world is
            byte-identical to one rendered before this parameter existed;
            ``'nuscenes-mini'`` the shares of nuScenes v1.0-mini's attribute
            counts (vehicles 0.304, pedestrians 0.773, cycles 0.413); or
            ``{class: share}`` for some of the movable classes (the others
            keep their own).  Reached by removing objects; recorded in
            ``synthetic_world.json`` (key absent when None).

    Returns:
        The dataroot path.
    """
    if version not in SUPPORTED_VERSIONS:
        raise ValueError(f'version: expected one of {SUPPORTED_VERSIONS}, got {version!r}')
    if num_scenes < 1 or samples_per_scene < 1:
        raise ValueError(f'num_scenes and samples_per_scene must be >= 1, got '
                         f'{num_scenes}, {samples_per_scene}')
    from ...structures.classes import CAMERA_NAMES
    if not 1 <= num_cams <= len(CAMERA_NAMES):
        raise ValueError(f'num_cams: expected 1..{len(CAMERA_NAMES)}, got '
                         f'{num_cams}')
    check_image_size(image_size)
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or \
            not 0 <= seed < 2 ** 32:
        # numpy's own message names neither the flag nor the range
        raise ValueError(f'seed: expected an integer in [0, 2**32), got {seed!r}')
    if num_val_scenes is None:
        num_val_scenes = default_num_val_scenes(num_scenes)
    if not 0 <= num_val_scenes <= num_scenes:
        raise ValueError(f'num_val_scenes: expected 0..{num_scenes}, got {num_val_scenes}')
    shares = resolve_moving_share(moving_share) or None   # {} = the world's own
    cfg = WorldConfig(num_scenes, samples_per_scene, num_cams,
                      (int(image_size[0]), int(image_size[1])), int(seed), version,
                      num_val_scenes, int(lidar_beams), int(lidar_azimuth_bins),
                      shares)
    if cfg.lidar_beams < 2 or cfg.lidar_azimuth_bins < 8:
        raise ValueError(f'lidar_beams >= 2 and lidar_azimuth_bins >= 8 expected, got '
                         f'{lidar_beams}, {lidar_azimuth_bins}')
    names = scene_names(num_scenes, num_val_scenes, version)
    workers = _resolve_workers(num_workers, cfg)
    check_render_memory(cfg.image_size, workers)
    out = check_output_dir(Path(out_dir), 'output')
    # A symbolic link to a world: the world it points to is replaced (in its
    # own folder), the link stays (moving the link itself aside would leave
    # it behind as a hidden folder and the world untouched).
    out = Path(os.path.realpath(out))
    if out.exists() and any(out.iterdir()):
        if not overwrite:
            raise ValueError(f'output {out} exists and is not empty; pass '
                             '--overwrite (overwrite=True) to replace the '
                             'synthetic world in it')
        check_replaceable_world(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    # Leftovers of runs that were killed outright (SIGKILL: no cleanup ran).
    remove_stale_temporaries(out.parent, _partial_pattern(out.name))
    tmp = out.parent / f'.{out.name}.tmp-{os.getpid()}-{uuid.uuid4().hex[:8]}'
    tmp.mkdir()
    try:
        db = Database(cfg.seed)
        segmentor: Dict[str, list] = {}
        summaries = _render_scenes(db, cfg, tmp, names, segmentor, progress,
                                   workers)
        _write_map(db, tmp)
        db.write(tmp / version)
        dump_instances2d(segmentor, tmp / SEGMENTOR_FILE, NUSCENES_CLASSES)
        meta = {'generator': GENERATOR_NAME, 'renderer_version':
                RENDERER_VERSION, 'seed': cfg.seed, 'version': version,
                'num_scenes': num_scenes, 'num_val_scenes': num_val_scenes,
                'samples_per_scene': samples_per_scene, 'num_cams': num_cams,
                'image_size': list(cfg.image_size), 'keyframe_hz': 1e6 / KEYFRAME_INTERVAL_US,
                'lidar': {'beams': cfg.lidar_beams, 'azimuth_bins': cfg.lidar_azimuth_bins,
                          'elevation_deg': list(rig_mod.LIDAR_ELEVATION_DEG),
                          'max_range': rig_mod.LIDAR_MAX_RANGE},
                'annotation_range': ANNOTATION_RANGE, 'segmentor_file': SEGMENTOR_FILE}
        if shares is not None:
            # absent for the default: default worlds keep their bytes
            meta['moving_share'] = shares
            if isinstance(moving_share, str):
                meta['moving_share_preset'] = moving_share
        meta['scenes'] = summaries
        with atomic_write(tmp / 'synthetic_world.json') as f:
            json.dump(meta, f, indent=1)
        write_manifest(tmp)
        apply_umask(tmp, directory=True)
        _swap_into_place(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return out


def _resolve_workers(num_workers: Optional[int], cfg: WorldConfig) -> int:
    if num_workers is None:
        if cfg.num_scenes * cfg.samples_per_scene < AUTO_WORKERS_MIN_FRAMES:
            return 1
        num_workers = min(cfg.num_scenes, os.cpu_count() or 1)
    if num_workers < 1:
        raise ValueError(f'num_workers: expected >= 1, got {num_workers}')
    return min(num_workers, cfg.num_scenes)


def _scene_job(job) -> Tuple[int, Dict[str, List[dict]], Dict[str, list], dict]:
    """Render one scene in a worker process; returns its own records."""
    cfg, root, index, name = job
    db = Database(cfg.seed)
    segmentor: Dict[str, list] = {}
    summary = _render_scene(db, cfg, root, index, name, segmentor, None)
    return index, {t: db.tables[t] for t in PER_SCENE_TABLES + ('sensor',)}, segmentor, summary


def _render_scenes(db: Database, cfg: WorldConfig, root: Path, names: Sequence[str],
                   segmentor: Dict[str, list], progress: bool, num_workers: int) -> List[dict]:
    """Render all scenes (in order, or in ``num_workers`` processes) into ``db``."""
    pbar = None
    if progress:
        from tqdm import tqdm
        pbar = tqdm(total=len(names) * cfg.samples_per_scene, desc='make-synthetic',
                    unit='frame')
    try:
        if num_workers == 1:
            return [_render_scene(db, cfg, root, i, name, segmentor, pbar)
                    for i, name in enumerate(names)]
        import multiprocessing as mp
        from concurrent.futures import ProcessPoolExecutor
        from concurrent.futures.process import BrokenProcessPool
        results = {}
        jobs = [(cfg, root, i, name) for i, name in enumerate(names)]
        # spawn: the parent may hold threads (torch, BLAS, OpenCV) that fork
        # would copy in a locked state.
        ex = ProcessPoolExecutor(num_workers, mp_context=mp.get_context('spawn'),
                                 initializer=_worker_ignores_sigint)
        try:
            for res in ex.map(_scene_job, jobs):
                results[res[0]] = res
                if pbar is not None:
                    pbar.update(cfg.samples_per_scene)
            ex.shutdown()
        except BaseException as err:
            # Interrupted (SIGINT / SIGTERM) or failed: stop the workers
            # before the caller deletes the folder they write into.
            _stop_workers(ex)
            if isinstance(err, BrokenProcessPool):
                raise _worker_died() from err
            raise
        summaries = []
        for i in range(len(names)):     # merge in scene order: deterministic tables
            _, tables, seg, summary = results[i]
            for name in PER_SCENE_TABLES:
                db.tables[name].extend(tables[name])
            for rec in tables['sensor']:
                db.sensor(rec['channel'], rec['modality'])
            segmentor.update(seg)
            summaries.append(summary)
        return summaries
    finally:
        if pbar is not None:
            pbar.close()


def _worker_died() -> RuntimeError:
    return RuntimeError(
        'make_synthetic_world: a worker process died. When calling it from a '
        "script with num_workers > 1, guard the call with `if __name__ == "
        "'__main__':` (multiprocessing spawn re-imports the script), or pass "
        'num_workers=1.')


def _worker_ignores_sigint() -> None:
    """Workers leave SIGINT to the parent, which stops them (a terminal's
    Ctrl-C reaches the whole process group: no traceback per worker)."""
    import signal
    signal.signal(signal.SIGINT, signal.SIG_IGN)


def _stop_workers(ex) -> None:
    """Cancel the pending scenes and kill the running ones (the executor
    has no public way to stop a running job before Python 3.14)."""
    processes = list(getattr(ex, '_processes', {}).values())
    ex.shutdown(wait=False, cancel_futures=True)
    for proc in processes:
        if proc.is_alive():
            proc.kill()
    for proc in processes:
        proc.join(timeout=10)


def _write_map(db: Database, root: Path) -> None:
    """One map record for all logs.  The semantic map is not modelled: the
    mask is a small blank placeholder so that the devkit loads."""
    token = make_token(db.seed, 'map')
    fname = f'maps/{token}.png'
    (root / 'maps').mkdir(exist_ok=True)
    cv2.imwrite(str(root / fname), np.zeros((8, 8), np.uint8))
    db.add('map', {'token': token, 'log_tokens': [r['token'] for r in db.tables['log']],
                   'category': 'semantic_prior', 'filename': fname})


def _partial_pattern(name: str) -> str:
    """Regex of the hidden folders a run makes next to ``name``: the world
    being written (``.NAME.tmp-PID-XXXXXXXX``) and the replaced world being
    deleted (``.NAME.old-PID-XXXXXXXX``); older versions wrote no PID."""
    return rf'\.{re.escape(name)}\.(?:tmp|old)-(?:(?P<pid>\d+)-)?[0-9a-f]{{8}}'


def check_image_size(image_size: Sequence[int]) -> None:
    """(H, W) integers >= 16 with H * W <= ``MAX_IMAGE_PIXELS``.

    Raises:
        ValueError: naming the size and the limit (nothing is allocated).
    """
    if len(image_size) != 2 or min(image_size) < 16:
        raise ValueError(f'image_size: expected (H, W) >= 16, got {image_size}')
    h, w = (int(v) for v in image_size)
    if h * w > MAX_IMAGE_PIXELS:
        raise ValueError(
            f'image_size {h}x{w}: {h * w:,} pixels is more than the '
            f'{MAX_IMAGE_PIXELS:,} pixels (e.g. 4096x4096) a synthetic camera '
            f'may have (rendering holds ~{RENDER_BYTES_PER_PIXEL} bytes a '
            f'pixel: {_gib(h * w * RENDER_BYTES_PER_PIXEL)})')


def _gib(num_bytes: float) -> str:
    return f'{num_bytes / 2 ** 30:.1f} GiB'


def available_memory() -> Optional[int]:
    """Bytes of memory available to new allocations (``MemAvailable``), None
    where the platform does not say."""
    try:
        with open('/proc/meminfo') as f:
            for line in f:
                if line.startswith('MemAvailable:'):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    try:
        return os.sysconf('SC_AVPHYS_PAGES') * os.sysconf('SC_PAGE_SIZE')
    except (ValueError, OSError, AttributeError):
        return None


def check_render_memory(image_size: Sequence[int], workers: int,
                        available: Optional[int] = None) -> None:
    """Refuse an image size whose frames (``workers`` at a time) need more
    memory than is available, before rendering starts.

    Raises:
        ValueError: naming the size, the memory needed and available, and
            the largest square-ish size that fits.
    """
    available = available_memory() if available is None else available
    if available is None:
        return
    h, w = (int(v) for v in image_size)
    need = h * w * RENDER_BYTES_PER_PIXEL * max(1, workers)
    if need > available:
        fit = int(available / (RENDER_BYTES_PER_PIXEL * max(1, workers)))
        raise ValueError(
            f'image_size {h}x{w}: rendering needs about {_gib(need)} '
            f'({RENDER_BYTES_PER_PIXEL} bytes a pixel x {workers} '
            f'process(es)), but {_gib(available)} of memory is available; '
            f'at most {fit:,} pixels a camera here (fewer --scenes render in '
            'fewer processes)')


def _sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, 'rb') as f:
        for block in iter(lambda: f.read(1 << 20), b''):
            digest.update(block)
    return digest.hexdigest()


def _file_entry(path: Path) -> List:
    return [path.stat().st_size, _sha256(path)]


def write_manifest(root: Path) -> None:
    """Write ``MANIFEST_FILE``: every file under ``root`` (the world just
    rendered, before it is renamed into place) with its size and SHA-256."""
    files = {}
    for path in sorted(root.rglob('*')):
        if path.is_file() and not path.is_symlink():
            files[path.relative_to(root).as_posix()] = _file_entry(path)
    with atomic_write(root / MANIFEST_FILE) as f:
        json.dump({'generator': GENERATOR_NAME, 'files': files,
                   'derived': {}}, f, indent=0, sort_keys=True)


def read_manifest(root: Path) -> Optional[dict]:
    """The world's manifest, None if it has none (or it is unreadable)."""
    try:
        manifest = json.loads((Path(root) / MANIFEST_FILE).read_text())
    except (OSError, ValueError):
        return None
    if not (isinstance(manifest, dict)
            and isinstance(manifest.get('files'), dict)
            and isinstance(manifest.get('derived', {}), dict)):
        return None
    return manifest


def register_derived_files(root: PathLike, paths: Sequence[PathLike]) -> None:
    """Record files written into a world after it was rendered (the info
    files of ``create-data --out WORLD``) in its manifest, so that
    ``--overwrite`` may delete them as long as they are unchanged.  Files
    outside ``root``, or a ``root`` that is no world with a manifest, are
    left alone."""
    root = Path(os.path.realpath(root))
    manifest = read_manifest(root)
    if manifest is None or not is_synthetic_world(root):
        return
    derived = dict(manifest.get('derived', {}))
    for path in paths:
        path = Path(os.path.realpath(path))
        if root not in path.parents or not path.is_file():
            continue
        derived[path.relative_to(root).as_posix()] = _file_entry(path)
    manifest['derived'] = derived
    with atomic_write(root / MANIFEST_FILE) as f:
        json.dump(manifest, f, indent=0, sort_keys=True)


def is_synthetic_world(path: PathLike) -> bool:
    """Whether ``path`` holds a world this generator wrote (its marker file
    ``synthetic_world.json`` names the generator)."""
    marker = Path(path) / 'synthetic_world.json'
    try:
        meta = json.loads(marker.read_text())
    except (OSError, ValueError):
        return False
    return isinstance(meta, dict) and meta.get('generator') == GENERATOR_NAME


def check_replaceable_world(out: Path) -> None:
    """``overwrite`` deletes exactly what the world's manifest lists.

    ``out`` must hold a synthetic world (marker file) with its manifest
    (``MANIFEST_FILE``), and every file in it must be one the manifest
    lists, unchanged (same size and SHA-256): the world's own files and the
    info files create-data registered.  Anything else (a file the user added
    or edited, a folder link) means nothing is deleted.

    Raises:
        ValueError: naming the folder and (some of) the foreign files.
    """
    if not is_synthetic_world(out):
        raise ValueError(
            f'--overwrite: {out} is not a synthetic world (no '
            'synthetic_world.json written by `iabev make-synthetic`), so it is '
            'not replaced and nothing in it was deleted; pick an empty or new '
            '--out')
    manifest = read_manifest(out)
    if manifest is None:
        raise ValueError(
            f'--overwrite: {out} holds a synthetic world without a file '
            f'manifest ({MANIFEST_FILE}; written by an older version), so '
            'which files are its own is not known and nothing was deleted. '
            'Delete it yourself, or pick another --out')
    listed = {**manifest['files'], **manifest.get('derived', {}),
              MANIFEST_FILE: None}
    foreign, changed = [], []
    for dirpath, dirnames, filenames in os.walk(out):
        rel_dir = Path(dirpath).relative_to(out)
        for name in filenames + [d for d in dirnames
                                 if os.path.islink(os.path.join(dirpath, d))]:
            rel = (rel_dir / name).as_posix()
            path = Path(dirpath) / name
            if rel not in listed or path.is_symlink():
                foreign.append(rel)
            elif listed[rel] is not None and \
                    (path.stat().st_size != listed[rel][0]
                     or _sha256(path) != listed[rel][1]):
                changed.append(rel)
    problems = []
    for what, names in (('files the world did not write', foreign),
                        ('files changed since it wrote them', changed)):
        if names:
            names.sort()
            shown = ', '.join(names[:5]) + (f' (and {len(names) - 5} more)'
                                            if len(names) > 5 else '')
            problems.append(f'{what}: {shown}')
    if problems:
        raise ValueError(
            f'--overwrite: {out} holds a synthetic world but also '
            f'{"; ".join(problems)}; nothing was deleted. Move them away, or '
            'pick another --out')


def _swap_into_place(tmp: Path, out: Path) -> None:
    """Rename the new world ``tmp`` to ``out``; an old world there is moved
    aside first and deleted after.  An interrupt between the two renames
    would leave neither: signals wait for them."""
    from ...utils.signals import deferred_signals
    trash = None
    try:
        with deferred_signals():     # an interrupt is raised after both
            if out.exists():
                if out.is_dir() and not any(out.iterdir()):
                    out.rmdir()
                else:
                    trash = out.parent / \
                        f'.{out.name}.old-{os.getpid()}-{uuid.uuid4().hex[:8]}'
                    os.replace(out, trash)
            os.replace(tmp, out)
    finally:
        if trash is not None:
            shutil.rmtree(trash, ignore_errors=True)
