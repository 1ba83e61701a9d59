"""nuScenes database -> info files (mmdet3d v2 layout + temporal keys).

Reads the database with the nuScenes devkit and writes one pickle per split
in the layout of ``docs/architecture.md`` ("Info file"):

* boxes ``(x, y, z, l, w, h, yaw)`` in the key frame's ``LIDAR_TOP`` frame,
  z = gravity centre, yaw = heading of the box x-axis (devkit ``Box``) about
  +z; velocity ``(vx, vy)`` rotated from the global frame into that frame;
* per camera ``lidar2cam`` = LiDAR at the LiDAR timestamp -> camera at the
  camera timestamp, *through the global frame*: on real nuScenes the six
  cameras and the LiDAR fire at different times while the car moves;
* ``cam_instances``: every GT box projected into every camera as a 2D box
  of its visible part (original pixels);
* ``scene_token``, ``scene_name``, ``prev_idx``/``prev_token`` linking each
  key frame to the previous one of its scene inside the same file.

Every split is converted in memory first and only then written (atomically),
so bad input never leaves an output file behind.
"""
from __future__ import annotations

import contextlib
import os
import pickle
import warnings
from pathlib import Path
from typing import Dict, Iterator, List, Optional, Sequence, Tuple, Union

import numpy as np
from pyquaternion import Quaternion
from shapely.geometry import MultiPoint, box as shapely_box
from tqdm import tqdm

from iabev_plugin.structures.classes import (CAMERA_NAMES, CATEGORY_TO_CLASS,
                                             NUSCENES_CLASSES)
from iabev_plugin.utils.io import atomic_paths
from iabev_plugin.utils.validation import (check_array, check_number,
                                           check_output_dir, read_json)
# NUSCENES_TABLES: the tables the devkit's ``NuScenes`` loads
from .infos import (BOX_CONVENTION, INFO_VERSION, NUSCENES_TABLES,
                    database_source)

PathLike = Union[str, os.PathLike]


# Devkit split names per database version, and the name of the output file
# each one goes to (``{prefix}_infos_{file}.pkl``).
VERSION_SPLITS: Dict[str, Tuple[Tuple[str, str], ...]] = {
    'v1.0-trainval': (('train', 'train'), ('val', 'val')),
    'v1.0-mini': (('mini_train', 'train'), ('mini_val', 'val')),
    'v1.0-test': (('test', 'test'),),
}

# nuScenes attributes in mmdet3d's order; 'None' = no attribute.
ATTRIBUTE_NAMES: Tuple[str, ...] = (
    'cycle.with_rider', 'cycle.without_rider', 'pedestrian.moving',
    'pedestrian.standing', 'pedestrian.sitting_lying_down', 'vehicle.moving',
    'vehicle.parked', 'vehicle.stopped', 'None')

LIDAR_CHANNEL = 'LIDAR_TOP'
LIDAR_NUM_FEATS = 5            # x, y, z, intensity, ring
US_PER_S = 1e6                 # nuScenes timestamps are microseconds
# Points closer to the image plane than this are cut off before projecting
# a box (the devkit's ``box_in_image`` uses the same 0.1 m for "in front").
NEAR_PLANE_M = 0.1

# Box corner order of the devkit (``Box.corners``: 0-3 front face, 4-7 back
# face, i and i+4 opposite) and its 12 edges, for near-plane clipping.
_BOX_EDGES = np.array([[0, 1], [1, 2], [2, 3], [3, 0],
                       [4, 5], [5, 6], [6, 7], [7, 4],
                       [0, 4], [1, 5], [2, 6], [3, 7]])


# ----------------------------------------------------------------- geometry
def pose_matrix(record: dict) -> np.ndarray:
    """4x4 float64 ``sensor2ego`` / ``ego2global`` of a calibrated_sensor or
    ego_pose record (``translation`` + ``rotation`` quaternion w, x, y, z)."""
    where = f"record {record.get('token', '?')}"
    check_pose_record(record, where)
    mat = np.eye(4)
    mat[:3, :3] = Quaternion(record['rotation']).rotation_matrix
    mat[:3, 3] = record['translation']
    return mat


def check_pose_record(record: dict, where: str) -> None:
    """``translation`` (3 finite numbers) and ``rotation`` (a finite
    quaternion w, x, y, z of non-zero norm) of a calibrated_sensor /
    ego_pose / sample_annotation record.

    Raises:
        ValueError: naming the record and the field.
    """
    for key, width in (('translation', 3), ('rotation', 4)):
        if key not in record:
            raise KeyError(f'{where} lacks {key!r}')
        arr = check_array(record[key], f'{where}: {key}', (width,))
        if key == 'rotation' and not np.abs(arr).sum() > 0:
            raise ValueError(f'{where}: rotation must be a quaternion of '
                             f'non-zero norm, got {record[key]!r}')


def rigid_inverse(mat: np.ndarray) -> np.ndarray:
    """Inverse of a 4x4 rigid transform (exact transpose of the rotation)."""
    inv = np.eye(4)
    inv[:3, :3] = mat[:3, :3].T
    inv[:3, 3] = -mat[:3, :3].T @ mat[:3, 3]
    return inv


def devkit_box_to_array(box) -> np.ndarray:
    """(7,) ``(x, y, z, l, w, h, yaw)`` of a devkit ``Box`` in its frame.

    ``wlh`` is reordered to ``lwh``; yaw is the heading of the box x-axis
    (its length direction) projected on the frame's x-y plane.
    """
    heading = box.orientation.rotation_matrix[:, 0]
    yaw = np.arctan2(heading[1], heading[0])
    w, l, h = box.wlh
    return np.array([*box.center, l, w, h, yaw], dtype=np.float64)


def boxes_to_image(corners_cam: np.ndarray, cam2img: np.ndarray,
                   width: int, height: int,
                   near: float = NEAR_PLANE_M) -> Tuple[np.ndarray, np.ndarray]:
    """2D boxes of the visible parts of 3D boxes in one camera.

    The solid box is cut at the plane ``z = near`` (camera frame), the rest
    projected; its image is the convex hull of the projected vertices of the
    cut polytope, intersected with the image ``[0, width] x [0, height]``.

    Args:
        corners_cam: (M, 8, 3) box corners in the camera frame, devkit order.
        cam2img: (3, 3) intrinsics.
        width, height: image size in pixels.
        near: near-plane depth in metres.

    Returns:
        bboxes: (M, 4) float64 ``[x1, y1, x2, y2]`` in pixels (0 where invalid).
        valid: (M,) bool, True where the box has a visible part of non-zero
            area in the image.
    """
    num = len(corners_cam)
    bboxes = np.zeros((num, 4))
    valid = np.zeros(num, dtype=bool)
    if num == 0:
        return bboxes, valid
    z = corners_cam[..., 2]
    za, zb = z[:, _BOX_EDGES[:, 0]], z[:, _BOX_EDGES[:, 1]]     # (M, 12)
    crossing = (za - near) * (zb - near) < 0
    t = np.where(crossing, (near - za) / np.where(crossing, zb - za, 1.0), 0.0)
    pa, pb = corners_cam[:, _BOX_EDGES[:, 0]], corners_cam[:, _BOX_EDGES[:, 1]]
    cut = pa + t[..., None] * (pb - pa)                        # (M, 12, 3)
    pts = np.concatenate([corners_cam, cut], 1)                # (M, 20, 3)
    keep = np.concatenate([z >= near, crossing], 1)            # (M, 20)
    depth = np.where(keep, pts[..., 2], 1.0)
    uv = (pts @ np.asarray(cam2img, dtype=np.float64).T)[..., :2] / depth[..., None]
    lo = np.where(keep[..., None], uv, np.inf).min(1)          # (M, 2)
    hi = np.where(keep[..., None], uv, -np.inf).max(1)
    has_pts = keep.any(1)
    inside = has_pts & (lo[:, 0] >= 0) & (lo[:, 1] >= 0) \
        & (hi[:, 0] <= width) & (hi[:, 1] <= height)
    # Fully inside the image: the hull's bounds are the 2D box.
    bboxes[inside] = np.concatenate([lo, hi], 1)[inside]
    valid[inside] = (hi[inside] > lo[inside]).all(1)
    # Partly outside: intersect the hull with the image (exact bounds).
    canvas = shapely_box(0.0, 0.0, float(width), float(height))
    for m in np.nonzero(has_pts & ~inside)[0]:
        if hi[m, 0] <= 0 or hi[m, 1] <= 0 or lo[m, 0] >= width \
                or lo[m, 1] >= height:
            continue
        visible = MultiPoint(uv[m][keep[m]].tolist()).convex_hull \
            .intersection(canvas)
        if visible.is_empty or visible.area <= 0:
            continue
        bboxes[m] = visible.bounds
        valid[m] = True
    return bboxes, valid


# -------------------------------------------------------------- validation
def check_nuscenes_root(root: PathLike, version: str) -> Path:
    """Check that ``root`` holds the tables of nuScenes ``version``.

    Returns:
        The table folder ``root/version``.

    Raises:
        ValueError: unknown ``version``.
        FileNotFoundError: ``root``, ``root/version`` or a table is missing.
    """
    if version not in VERSION_SPLITS:
        raise ValueError(f'unknown nuScenes version {version!r}; expected one '
                         f'of {sorted(VERSION_SPLITS)}')
    root = Path(root)
    tables = root / version
    expected = ', '.join(f'{t}.json' for t in NUSCENES_TABLES)
    if not root.is_dir():
        raise FileNotFoundError(f'nuScenes root {root} does not exist')
    if not tables.is_dir():
        raise FileNotFoundError(
            f'{root} is not a nuScenes {version} dataroot: no folder '
            f'{tables} (expected it to hold {expected})')
    missing = [f'{t}.json' for t in NUSCENES_TABLES
               if not (tables / f'{t}.json').is_file()]
    if missing:
        raise FileNotFoundError(
            f'nuScenes table folder {tables} lacks {", ".join(missing)} '
            f'(expected {expected})')
    return tables


def _check_file(root: Path, sd: dict, what: str) -> str:
    """Relative path of a sample_data record's file, which must exist."""
    rel = sd['filename']
    if not (root / rel).is_file():
        raise FileNotFoundError(
            f'{root / rel}: {what} file referenced by sample_data '
            f"{sd['token']} (sample {sd['sample_token']}) does not exist")
    return rel


def _find_bad_table(tables: Path) -> None:
    """Raise the named error of the first table that is not valid JSON or
    not a list of records."""
    for name in NUSCENES_TABLES:
        path = tables / f'{name}.json'
        records = read_json(path, 'nuScenes table')
        if not isinstance(records, list) or not all(
                isinstance(r, dict) and 'token' in r for r in records):
            raise ValueError(f'nuScenes table {path}: expected a list of '
                             "records with a 'token'")


# Reference fields whose name is not ``<table>_token`` (the devkit's schema).
_REFERENCE_TABLES = {
    'first_sample_token': 'sample', 'last_sample_token': 'sample',
    'first_annotation_token': 'sample_annotation',
    'last_annotation_token': 'sample_annotation',
    'attribute_tokens': 'attribute'}


def _dangling_reference(tables: Path, token) -> Optional[str]:
    """The text naming the record, field and table of a reference to
    ``token`` that no record of its table has (the devkit's ``KeyError``
    names only the token); None when no record refers to it."""
    loaded = {name: read_json(tables / f'{name}.json', 'nuScenes table')
              for name in NUSCENES_TABLES}
    for name, records in loaded.items():
        for record in records:
            for key, value in record.items():
                if key == 'token' or not (value == token or (
                        isinstance(value, list) and token in value)):
                    continue
                if key in ('prev', 'next'):
                    target = name
                else:
                    target = _REFERENCE_TABLES.get(
                        key, key.rsplit('_token', 1)[0])
                if target not in loaded:
                    continue
                size = len(loaded[target])
                held = 'which is empty' if size == 0 else \
                    f'which holds {size} records, none with that token'
                return (f'nuScenes table {tables / (name + ".json")}: '
                        f'{name} record {record.get("token")!r} has {key} '
                        f'{token!r}, expected the token of a record of '
                        f'{tables / (target + ".json")} ({held})')
    return None


def _named_reference_error(tables: Path, err: KeyError
                           ) -> Optional[ValueError]:
    """The ``ValueError`` naming both tables of a devkit ``KeyError`` (a
    token missing from its table); None for a KeyError of another kind."""
    # a token, not one of the converter's own messages (which name their
    # record already): only then are the tables read again
    token = err.args[0] if len(err.args) == 1 else None
    if not isinstance(token, str) or not token or ' ' in token:
        return None
    named = _dangling_reference(tables, token)
    return None if named is None else ValueError(named)


@contextlib.contextmanager
def _naming_dangling_references(tables: Path) -> Iterator[None]:
    """A devkit ``KeyError`` met while converting becomes a ``ValueError``
    naming both tables (:func:`_named_reference_error`)."""
    try:
        yield
    except KeyError as err:
        named = _named_reference_error(tables, err)
        if named is None:
            raise
        raise named from err


def load_nuscenes(root: PathLike, version: str, verbose: bool = False):
    """The devkit's ``NuScenes(version, root)`` whose failures name the
    database and the table (the devkit's own ``json.load`` error does not).

    Raises:
        FileNotFoundError / ValueError: see :func:`check_nuscenes_root`, a
            table that is not valid JSON (named), inconsistent tables.
    """
    root = Path(root)
    tables = check_nuscenes_root(root, version)
    # Imported here: loading the devkit pulls matplotlib, sklearn, cv2.
    from nuscenes.nuscenes import NuScenes
    try:
        return NuScenes(version=version, dataroot=str(root), verbose=verbose)
    except (ValueError, TypeError, AttributeError, IndexError) as err:
        # json.JSONDecodeError, or a table of another shape
        _find_bad_table(tables)
        raise ValueError(f'nuScenes {version} at {root}: the devkit cannot '
                         f'read the tables ({type(err).__name__}: {err})'
                         ) from err
    except AssertionError as err:
        # The devkit asserts on missing map masks / inconsistent tables.
        _find_bad_table(tables)
        msg = str(err)
        if 'does not exist' in msg:
            raise FileNotFoundError(f'nuScenes {version} at {root}: {msg}') \
                from err
        raise ValueError(f'nuScenes {version} at {root}: devkit refused the '
                         f'database: {msg}') from err
    except KeyError as err:
        _find_bad_table(tables)
        named = _named_reference_error(tables, err)
        if named is not None:
            raise named from err
        raise ValueError(f'nuScenes {version} at {root}: inconsistent tables, '
                         f'a record refers to token {err} that is not in its '
                         f'table') from err


# --------------------------------------------------------------- one sample
def _instances(nusc, sample: dict, lidar2global: np.ndarray
               ) -> Tuple[List[dict], List]:
    """Instances of one key frame in its LiDAR frame, and their global
    devkit boxes (for projecting into the cameras)."""
    global2lidar = rigid_inverse(lidar2global)
    rot_g2l = Quaternion(matrix=global2lidar[:3, :3])
    instances, global_boxes = [], []
    for ann_token in sample['anns']:
        ann = nusc.get('sample_annotation', ann_token)
        where = f'sample_annotation {ann_token}'
        check_pose_record(ann, where)
        if 'size' not in ann:
            raise KeyError(f"{where} lacks 'size'")
        size = check_array(ann['size'], f'{where}: size', (3,))
        if not (size > 0).all():
            raise ValueError(f'{where}: size (w, l, h) must be > 0, got '
                             f"{ann['size']!r}")
        box = nusc.get_box(ann_token)                      # global frame
        global_boxes.append(nusc.get_box(ann_token))
        box.rotate(rot_g2l)                                 # about the origin
        box.translate(global2lidar[:3, 3])
        velo = nusc.box_velocity(ann_token)[:2]             # global, nan if unknown
        # Velocity is planar in nuScenes results: (vx, vy, 0) rotated.
        velo = (global2lidar[:3, :3] @ np.array([velo[0], velo[1], 0.0]))[:2]
        cls = CATEGORY_TO_CLASS.get(ann['category_name'])
        attrs = ann['attribute_tokens']
        attr = nusc.get('attribute', attrs[0])['name'] if attrs else 'None'
        if attr not in ATTRIBUTE_NAMES:
            raise ValueError(f'sample_annotation {ann_token}: attribute {attr!r} '
                             f'is not one of {ATTRIBUTE_NAMES}')
        vis = ann['visibility_token']
        if vis != '' and not str(vis).isdigit():
            raise ValueError(f'sample_annotation {ann_token}: visibility_token '
                             f"{vis!r} is not '' or a level '1'..'4'")
        instances.append({
            'bbox_3d': devkit_box_to_array(box).tolist(),
            'velocity': velo.tolist(),
            'bbox_label_3d': NUSCENES_CLASSES.index(cls) if cls else -1,
            'bbox_3d_isvalid': bool(ann['num_lidar_pts'] + ann['num_radar_pts'] > 0),
            'num_lidar_pts': int(ann['num_lidar_pts']),
            'num_radar_pts': int(ann['num_radar_pts']),
            'attr_label': ATTRIBUTE_NAMES.index(attr),
            'instance_token': ann['instance_token'],
            'ann_token': ann_token,
            'visibility': int(vis) if vis != '' else 0,
            # the raw category: the metric needs bicycle racks
            # ('static_object.bicycle_rack') for the devkit's rack filter
            'category_name': ann['category_name'],
        })
    return instances, global_boxes


def _camera(nusc, root: Path, sample: dict, cam: str,
            lidar2global: np.ndarray) -> Tuple[dict, np.ndarray, Tuple[int, int]]:
    """Image entry of one camera, its global2cam and (width, height)."""
    if cam not in sample['data']:
        raise KeyError(f"sample {sample['token']}: no key-frame sample_data for "
                       f'camera {cam} (expected all of {CAMERA_NAMES})')
    sd = nusc.get('sample_data', sample['data'][cam])
    calib = nusc.get('calibrated_sensor', sd['calibrated_sensor_token'])
    where = f"calibrated_sensor {calib['token']} ({cam}): camera_intrinsic"
    cam2img = check_array(calib['camera_intrinsic'], where, (3, 3))
    if not (cam2img[0, 0] > 0 and cam2img[1, 1] > 0):
        raise ValueError(f'{where}: the focal lengths fx, fy must be > 0, '
                         f'got {cam2img[0, 0]}, {cam2img[1, 1]}')
    size = (int(sd.get('width') or 0), int(sd.get('height') or 0))
    if min(size) <= 0:
        raise ValueError(f"sample_data {sd['token']} ({cam}): width/height "
                         f'must be positive, got {size}')
    cam2ego = pose_matrix(calib)
    ego2global_cam = pose_matrix(nusc.get('ego_pose', sd['ego_pose_token']))
    global2cam = rigid_inverse(cam2ego) @ rigid_inverse(ego2global_cam)
    entry = {
        'img_path': _check_file(root, sd, f'{cam} image'),
        'cam2img': cam2img.tolist(),
        'cam2ego': cam2ego.tolist(),
        'lidar2cam': (global2cam @ lidar2global).tolist(),
        'sample_data_token': sd['token'],
        'timestamp': check_number(sd['timestamp'], f"sample_data {sd['token']}"
                                  ' timestamp') / US_PER_S,
    }
    return entry, global2cam, size


def _cam_instances(corners: np.ndarray, centres: np.ndarray,
                   labels: Sequence[int], global2cam: np.ndarray,
                   cam2img: np.ndarray, size: Tuple[int, int]) -> List[dict]:
    """Projected GT boxes of one camera (centre in front, visible part).

    Args:
        corners: (M, 8, 3) global box corners (devkit order).
        centres: (M, 3) global box centres.
        labels: (M,) ``bbox_label_3d`` of the boxes.
    """
    if len(corners) == 0:
        return []
    corners = corners @ global2cam[:3, :3].T + global2cam[:3, 3]
    centre_z = (centres @ global2cam[:3, :3].T + global2cam[:3, 3])[:, 2]
    bboxes, valid = boxes_to_image(corners, cam2img, *size)
    return [{'bbox': bboxes[m].tolist(),
             'bbox_label': labels[m],
             'bbox_3d_index': int(m)}
            for m in np.nonzero(valid & (centre_z > 0))[0]]


def _sample_info(nusc, root: Path, sample: dict, scene: dict) -> dict:
    """Info of one key frame, without the file-level ``sample_idx`` /
    ``prev_idx`` (set by the caller)."""
    if LIDAR_CHANNEL not in sample['data']:
        raise KeyError(f"sample {sample['token']}: no {LIDAR_CHANNEL} "
                       f'sample_data')
    lidar_sd = nusc.get('sample_data', sample['data'][LIDAR_CHANNEL])
    lidar2ego = pose_matrix(
        nusc.get('calibrated_sensor', lidar_sd['calibrated_sensor_token']))
    ego2global = pose_matrix(nusc.get('ego_pose', lidar_sd['ego_pose_token']))
    lidar2global = ego2global @ lidar2ego
    instances, global_boxes = _instances(nusc, sample, lidar2global)
    corners = np.array([b.corners().T for b in global_boxes]).reshape(-1, 8, 3)
    centres = np.array([b.center for b in global_boxes]).reshape(-1, 3)
    labels = [inst['bbox_label_3d'] for inst in instances]
    images, cam_instances = {}, {}
    for cam in CAMERA_NAMES:
        images[cam], global2cam, size = _camera(nusc, root, sample, cam,
                                                lidar2global)
        cam_instances[cam] = _cam_instances(
            corners, centres, labels, global2cam,
            np.asarray(images[cam]['cam2img']), size)
    return {
        'sample_idx': -1,
        'token': sample['token'],
        'timestamp': sample['timestamp'] / US_PER_S,   # checked when sorted
        'scene_token': scene['token'],
        'scene_name': scene['name'],
        'prev_idx': -1,
        'prev_token': sample['prev'],
        'ego2global': ego2global.tolist(),
        'lidar_points': {
            'lidar_path': _check_file(root, lidar_sd, LIDAR_CHANNEL),
            'num_pts_feats': LIDAR_NUM_FEATS,
            'lidar2ego': lidar2ego.tolist(),
        },
        'lidar_sweeps': [],
        'images': images,
        'instances': instances,
        'cam_instances': cam_instances,
    }


def _scene_samples(nusc, scene: dict) -> List[dict]:
    """Key frames of a scene ordered by timestamp."""
    samples, token = [], scene['first_sample_token']
    while token:
        sample = nusc.get('sample', token)
        # checked before sorting: a string among numbers is a TypeError there
        check_number(sample['timestamp'], f"sample {sample['token']} timestamp")
        samples.append(sample)
        token = sample['next']
    return sorted(samples, key=lambda s: s['timestamp'])


def _link_prev(data_list: List[dict], name: str) -> None:
    """Set ``sample_idx`` and ``prev_idx`` from the ``prev`` tokens."""
    index = {info['token']: i for i, info in enumerate(data_list)}
    for i, info in enumerate(data_list):
        info['sample_idx'] = i
        if info['prev_token']:
            if info['prev_token'] not in index:
                raise ValueError(
                    f"{name}: sample {info['token']} has prev "
                    f"{info['prev_token']} that is not in the same split")
            info['prev_idx'] = index[info['prev_token']]


# ------------------------------------------------------------------- driver
def create_nuscenes_infos(root: PathLike, version: str, out_dir: PathLike,
                          prefix: str = 'nuscenes',
                          progress: bool = True) -> Dict[str, Path]:
    """Write ``{prefix}_infos_{split}.pkl`` for a nuScenes database.

    Args:
        root: the nuScenes dataroot (holds ``version/`` and ``samples/``).
        version: ``'v1.0-trainval'``, ``'v1.0-mini'`` (both -> train, val;
            mini uses the devkit's mini_train / mini_val scenes) or
            ``'v1.0-test'`` (-> test, no annotations).
        out_dir: output folder (created).
        prefix: file-name prefix.
        progress: show a tqdm progress bar.

    Returns:
        ``{split: path}`` of the written files (``train``/``val`` or ``test``).

    Raises:
        ValueError: unknown version, no scene of the database in the splits,
            inconsistent records.
        FileNotFoundError: not a nuScenes dataroot, a missing table, LiDAR
            or image file (named).
        KeyError: a key frame without LIDAR_TOP or one of the six cameras.
    """
    from iabev_plugin.utils.io import check_file_name_part, check_outputs_apart
    root = Path(root)
    check_output_dir(out_dir, '--out')
    check_file_name_part(prefix, '--prefix')
    # the info files must not replace anything the conversion reads (the
    # tables, a sample file): compared after resolving links
    outputs = {f'info file {prefix}_infos_{split}.pkl':
               Path(out_dir) / f'{prefix}_infos_{split}.pkl'
               for split in ('train', 'val', 'test')}
    check_outputs_apart(outputs, {'database tables': root / version,
                                  'sensor data': root / 'samples',
                                  'sweeps': root / 'sweeps',
                                  'maps': root / 'maps'})
    nusc = load_nuscenes(root, version, verbose=False)
    with _naming_dangling_references(root / version):
        results = _convert(nusc, root, version, progress)

    # Written only once every split converted (bad input leaves no file),
    # and renamed together (an interruption leaves the old set or the new).
    out_dir = Path(out_dir)
    paths = {split: out_dir / f'{prefix}_infos_{split}.pkl' for split in results}
    with atomic_paths(list(paths.values())) as tmps:
        for tmp, (split, infos) in zip(tmps, results.items()):
            with open(tmp, 'wb') as f:
                pickle.dump(infos, f, protocol=pickle.HIGHEST_PROTOCOL)
    # info files written into a synthetic world are the world's to replace
    # (make-synthetic --overwrite deletes them while unchanged)
    from iabev_plugin.datasets.synthetic.generator import \
        register_derived_files
    register_derived_files(out_dir, list(paths.values()))
    return paths


def _convert(nusc, root: Path, version: str, progress: bool
             ) -> Dict[str, dict]:
    """The info documents ``{file split: {'metainfo', 'data_list'}}`` of a
    loaded database (:func:`create_nuscenes_infos`)."""
    from nuscenes.utils.splits import create_splits_scenes
    splits = create_splits_scenes()
    by_name = {scene['name']: scene for scene in nusc.scene}

    plan = []                              # (file split, [(scene, [samples])])
    used = set()
    for devkit_split, file_split in VERSION_SPLITS[version]:
        names = [n for n in splits[devkit_split] if n in by_name]
        used.update(names)
        scenes = sorted((by_name[n] for n in names), key=lambda s: s['name'])
        plan.append((file_split,
                     [(scene, _scene_samples(nusc, scene)) for scene in scenes]))
    if not used:
        raise ValueError(
            f'nuScenes {version} at {root}: none of its {len(by_name)} scenes '
            f'is in the devkit splits {[s for s, _ in VERSION_SPLITS[version]]}'
            f' (is --version right?)')
    if len(used) < len(by_name):
        warnings.warn(f'nuScenes {version} at {root}: '
                      f'{len(by_name) - len(used)} scene(s) are in none of the '
                      f'splits of this version and are skipped')

    total = sum(len(samples) for _, scenes in plan for _, samples in scenes)
    metainfo = {
        'dataset': 'nuscenes',
        'version': version,
        'info_version': INFO_VERSION,
        'categories': {name: i for i, name in enumerate(NUSCENES_CLASSES)},
        'box_convention': BOX_CONVENTION,
        # what the infos were made from: the dataset refuses another database
        'source': database_source(root, version),
    }
    results = {}
    with tqdm(total=total, desc=f'nuScenes {version} infos',
              disable=not progress) as bar:
        for file_split, scenes in plan:
            data_list = []
            for scene, samples in scenes:
                for sample in samples:
                    data_list.append(_sample_info(nusc, root, sample, scene))
                    bar.update()
            _link_prev(data_list, f'{version} {file_split}')
            results[file_split] = {'metainfo': dict(metainfo),
                                   'data_list': data_list}
    return results
