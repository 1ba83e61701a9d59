"""The info-file layout (mmdet3d v2 + temporal keys) and its loader.

The layout is documented in ``docs/architecture.md`` ("Info file"); the
constants here are the single place the code states it, shared by the
converter (which writes it) and the dataset (which reads it through
:func:`load_infos`).
"""
from __future__ import annotations

import hashlib
import json
import os
import warnings
from pathlib import Path
from typing import Any, Dict, Mapping, Union

# Bumped when the content of an info changes in a way readers must know.
# 1.2: metainfo 'source' (database version + calibration fingerprint).
# 1.3: metainfo 'source' also fingerprints every table (annotations, poses).
INFO_VERSION = '1.3'
BOX_CONVENTION = 'gravity_center'
# The tables whose content decides every matrix of an info (intrinsics and
# sensor mounting): their fingerprint is recorded in metainfo['source'].
CALIBRATION_TABLES = ('calibrated_sensor', 'sensor')
# Every table the devkit's ``NuScenes`` loads (``NuScenes.table_names``): an
# info depends on all of them (boxes, attributes, poses, timestamps), so all
# are fingerprinted (a world re-rendered with another moving share has the
# same calibration and tokens but other annotations).
NUSCENES_TABLES = (
    'attribute', 'calibrated_sensor', 'category', 'ego_pose', 'instance',
    'log', 'map', 'sample', 'sample_annotation', 'sample_data', 'scene',
    'sensor', 'visibility')
# Bytes read at a time when hashing a table (real nuScenes tables are
# hundreds of MB).
_HASH_CHUNK = 1 << 20

METAINFO_KEYS = ('dataset', 'version', 'info_version', 'categories',
                 'box_convention')
INFO_KEYS = ('sample_idx', 'token', 'timestamp', 'scene_token', 'scene_name',
             'prev_idx', 'prev_token', 'ego2global', 'lidar_points',
             'lidar_sweeps', 'images', 'instances', 'cam_instances')
IMAGE_KEYS = ('img_path', 'cam2img', 'cam2ego', 'lidar2cam',
              'sample_data_token', 'timestamp')
INSTANCE_KEYS = ('bbox_3d', 'velocity', 'bbox_label_3d', 'bbox_3d_isvalid',
                 'num_lidar_pts', 'num_radar_pts', 'attr_label',
                 'instance_token', 'ann_token', 'visibility')
# Written by the converter but optional for readers: the raw nuScenes category
# (the metric's bicycle-rack rule needs it and warns when it is absent).
OPTIONAL_INSTANCE_KEYS = ('category_name',)
CAM_INSTANCE_KEYS = ('bbox', 'bbox_label', 'bbox_3d_index')

_RERUN = 're-run `iabev create-data nuscenes` to write the v2 layout'


def calibration_fingerprint(tables: Union[str, os.PathLike]) -> str:
    """SHA-256 of the calibration tables of a nuScenes table folder (their
    records sorted by token, keys sorted: formatting does not count).

    Raises:
        FileNotFoundError / ValueError: a table is missing or not JSON.
    """
    from iabev_plugin.utils.validation import read_json
    digest = hashlib.sha256()
    for name in CALIBRATION_TABLES:
        path = Path(tables) / f'{name}.json'
        records = read_json(path, 'nuScenes table')
        if not isinstance(records, list) or not all(
                isinstance(r, dict) for r in records):
            raise ValueError(f'nuScenes table {path}: expected a list of '
                             'records')
        records = sorted(records, key=lambda r: str(r.get('token', '')))
        digest.update(name.encode())
        digest.update(json.dumps(records, sort_keys=True,
                                 separators=(',', ':')).encode())
    return digest.hexdigest()


def tables_fingerprint(tables: Union[str, os.PathLike]) -> str:
    """SHA-256 of the bytes of every table of a nuScenes table folder
    (``NUSCENES_TABLES``, in that order; a missing table counts as absent).

    Bytes, not parsed records: reading real nuScenes' 0.5 GB of JSON at every
    dataset load would cost a minute; re-formatting the tables by hand then
    counts as a change (re-run ``create-data``).
    """
    digest = hashlib.sha256()
    for name in NUSCENES_TABLES:
        path = Path(tables) / f'{name}.json'
        digest.update(name.encode())
        if not path.is_file():
            digest.update(b'<absent>')
            continue
        with open(path, 'rb') as f:
            while chunk := f.read(_HASH_CHUNK):
                digest.update(chunk)
        digest.update(b'<end>')
    return digest.hexdigest()


def database_source(root: Union[str, os.PathLike], version: str) -> Dict[str, str]:
    """``metainfo['source']`` of infos made from the database at ``root``."""
    tables = Path(root) / version
    return {'database_version': version,
            'calibration_fingerprint': calibration_fingerprint(tables),
            'tables_fingerprint': tables_fingerprint(tables)}


def check_database_source(metainfo: Mapping[str, Any],
                          data_root: Union[str, os.PathLike],
                          name: str = 'infos') -> None:
    """Refuse infos made from another database than the one at ``data_root``.

    A world re-rendered with the same seed has the same tokens, so stale
    infos would load and give wrong matrices (``cam2img``) without a word.
    A ``data_root`` without the tables cannot be checked (nothing happens),
    infos without ``source`` (info_version < 1.2) neither (a warning).

    Raises:
        ValueError: the calibration tables at ``data_root`` differ from the
            ones the infos were made from (the message names both).
    """
    source = metainfo.get('source')
    version = (source.get('database_version') if isinstance(source, Mapping)
               else metainfo.get('version'))
    tables = Path(data_root) / str(version)
    if not all((tables / f'{t}.json').is_file() for t in CALIBRATION_TABLES):
        return          # only the samples are there: nothing to compare
    if not isinstance(source, Mapping):
        warnings.warn(f'{name} does not record the database it was made from '
                      f'(info_version {metainfo.get("info_version")!r} < '
                      f'{INFO_VERSION}), so it cannot be checked against '
                      f'{tables}; re-run `iabev create-data nuscenes`')
        return
    if calibration_fingerprint(tables) != source.get('calibration_fingerprint'):
        raise ValueError(
            f'{name} was made from another database than {tables}: the '
            f'calibration tables ({", ".join(CALIBRATION_TABLES)}) differ, so '
            'its camera matrices (cam2img, lidar2cam) would be wrong '
            '(re-rendered world, other image size?); re-run `iabev '
            f'create-data nuscenes --root {data_root}` for this database')
    if 'tables_fingerprint' not in source:
        warnings.warn(f'{name} records only the calibration of the database it '
                      f'was made from (info_version '
                      f'{metainfo.get("info_version")!r} < {INFO_VERSION}), so '
                      f'changed annotations at {tables} cannot be detected; '
                      're-run `iabev create-data nuscenes`')
        return
    if tables_fingerprint(tables) != source['tables_fingerprint']:
        raise ValueError(
            f'{name} was made from another version of the tables at {tables}: '
            'the calibration is the same but other tables (annotations, '
            'poses, samples) changed since, so its boxes and attributes would '
            'be stale (a world re-rendered with other parameters, e.g. '
            f'another moving share?); re-run `iabev create-data nuscenes '
            f'--root {data_root}` for this database')


def validate_infos(infos: Any, name: str = 'infos',
                   values: bool = True) -> Dict[str, Any]:
    """Check that ``infos`` has the layout of this package's info files.

    The structure is checked (keys, types of the containers, the
    ``prev_idx`` links) and, with ``values``, the numbers
    (:func:`check_info_values`: finite matrices of the right shape, boxes).

    Args:
        infos: the unpickled content of an info file.
        name: what to call it in error messages (usually the file path).
        values: check every info's numbers too.

    Returns:
        ``infos`` unchanged.

    Raises:
        ValueError: an old mmdet3d v1 file, a wrong container type, another
            box convention, or a ``prev_idx`` that points outside the file.
        KeyError: a missing key (named, with the entry it is missing from).
    """
    if not isinstance(infos, dict):
        raise ValueError(f'{name}: expected a dict with keys '
                         f"'metainfo' and 'data_list', got {type(infos).__name__}")
    if 'infos' in infos and 'data_list' not in infos:
        raise ValueError(
            f"{name}: this is the old mmdet3d v1 info layout ('infos' + "
            f"'metadata' keys); {_RERUN}")
    missing = [k for k in ('metainfo', 'data_list') if k not in infos]
    if missing:
        raise KeyError(f'{name}: missing top-level key(s) {missing}; expected '
                       f"'metainfo' and 'data_list' (mmdet3d v2 layout)")
    metainfo, data_list = infos['metainfo'], infos['data_list']
    if not isinstance(metainfo, dict):
        raise ValueError(f"{name}: 'metainfo' must be a dict, "
                         f'got {type(metainfo).__name__}')
    missing = [k for k in METAINFO_KEYS if k not in metainfo]
    if missing:
        raise KeyError(f"{name}: 'metainfo' lacks {missing}; {_RERUN}")
    if metainfo['box_convention'] != BOX_CONVENTION:
        raise ValueError(
            f"{name}: metainfo box_convention is {metainfo['box_convention']!r}, "
            f'this package expects {BOX_CONVENTION!r}')
    if not isinstance(data_list, list):
        raise ValueError(f"{name}: 'data_list' must be a list, "
                         f'got {type(data_list).__name__}')
    for i, info in enumerate(data_list):
        where = f'{name}: data_list[{i}]'
        if not isinstance(info, dict):
            raise ValueError(f'{where} must be a dict, got '
                             f'{type(info).__name__}')
        missing = [k for k in INFO_KEYS if k not in info]
        if missing:
            raise KeyError(f'{where} lacks {missing}; {_RERUN}')
        from iabev_plugin.utils.validation import check_integer
        prev = check_integer(info['prev_idx'], f'{where}: prev_idx', low=-1)
        if prev != -1 and not 0 <= prev < len(data_list):
            raise ValueError(f'{where}: prev_idx {prev} is outside the '
                             f'data_list (length {len(data_list)})')
        if not isinstance(info['images'], dict):
            raise ValueError(f"{where}['images'] must map camera names to "
                             f"dicts, got {type(info['images']).__name__}")
        for cam, img in info['images'].items():
            if not isinstance(img, dict):
                raise ValueError(f"{where}['images'][{cam!r}] must be a dict, "
                                 f'got {type(img).__name__}')
            missing = [k for k in IMAGE_KEYS if k not in img]
            if missing:
                raise KeyError(f"{where}['images'][{cam!r}] lacks {missing}")
        if not isinstance(info['instances'], list) or not all(
                isinstance(i, dict) for i in info['instances']):
            raise ValueError(f"{where}['instances'] must be a list of dicts")
        if info['instances']:
            missing = [k for k in INSTANCE_KEYS if k not in info['instances'][0]]
            if missing:
                raise KeyError(f"{where}['instances'][0] lacks {missing}")
        if values:
            check_info_values(info, f"{where} (token {info.get('token')!r})")
    return infos


# Matrices of an info and their shapes (docs/architecture.md, "Info file").
_CAM2IMG_SHAPES = ((3, 3), (4, 4))
# bbox_3d: (x, y, z, l, w, h, yaw), LiDAR frame, gravity centre.
BOX_WIDTH = 7


def check_info_values(info: Mapping[str, Any], where: str) -> None:
    """The numbers of one info: rigid 4x4 ``ego2global`` /
    ``lidar_points.lidar2ego`` / ``cam2ego`` / ``lidar2cam``, a finite
    ``cam2img`` (3x3 or 4x4) with positive focal lengths, a finite
    timestamp, and per instance a finite ``bbox_3d`` of 7 numbers
    with sizes > 0, a 2-vector ``velocity`` (NaN = unknown, as nuScenes
    has it; never infinite) and an integer label.

    NaN in one camera matrix silently gives NaN depth targets and mAP 0;
    this names the entry instead.

    Raises:
        ValueError / KeyError: naming ``where``, the key and the expectation.
    """
    from iabev_plugin.utils.validation import (check_array, check_integer,
                                               check_number, check_rigid)
    import numpy as np
    check_number(info['timestamp'], f'{where}: timestamp')
    check_rigid(info['ego2global'], f'{where}: ego2global')
    lidar = info['lidar_points']
    if isinstance(lidar, Mapping) and 'lidar2ego' in lidar:
        check_rigid(lidar['lidar2ego'], f'{where}: lidar_points.lidar2ego')
    for cam, img in info['images'].items():
        at = f"{where}: images[{cam!r}]"
        cam2img = check_array(img['cam2img'], f'{at}.cam2img')
        if cam2img.shape not in _CAM2IMG_SHAPES:
            raise ValueError(f'{at}.cam2img: expected a 3x3 or 4x4 matrix, '
                             f'got shape {list(cam2img.shape)}')
        if not (cam2img[0, 0] > 0 and cam2img[1, 1] > 0):
            raise ValueError(f'{at}.cam2img: the focal lengths fx, fy must be '
                             f'> 0, got {cam2img[0, 0]}, {cam2img[1, 1]}')
        for key in ('cam2ego', 'lidar2cam'):
            check_rigid(img[key], f'{at}.{key}')
    instances = info['instances']
    if not instances:
        return
    for key, width, meaning in (('bbox_3d', BOX_WIDTH, '(x, y, z, l, w, h, '
                                 'yaw)'), ('velocity', 2, '(vx, vy)')):
        for k, inst in enumerate(instances):
            if key not in inst:
                raise KeyError(f'{where}: instances[{k}] lacks {key!r}')
            value = inst[key]
            if not isinstance(value, (list, tuple, np.ndarray)) or \
                    len(value) != width or not all(
                        isinstance(v, (int, float, np.number))
                        and not isinstance(v, bool) for v in value):
                raise ValueError(f'{where}: instances[{k}].{key} must be '
                                 f'{width} numbers {meaning}, got '
                                 f'{str(value)[:80]}')
    boxes = np.array([i['bbox_3d'] for i in instances], np.float64)
    velocity = np.array([i['velocity'] for i in instances], np.float64)
    for key, bad, expected in (
            ('bbox_3d', ~np.isfinite(boxes).all(1), 'finite numbers'),
            ('bbox_3d', ~(boxes[:, 3:6] > 0).all(1),
             'sizes l, w, h > 0'),
            ('velocity', np.isinf(velocity).any(1),
             'finite numbers (or NaN for unknown)')):
        if bad.any():
            k = int(np.flatnonzero(bad)[0])
            raise ValueError(f'{where}: instances[{k}].{key} must be '
                             f'{expected}, got {instances[k][key]!r}')
    for k, inst in enumerate(instances):
        if 'bbox_label_3d' not in inst:
            raise KeyError(f"{where}: instances[{k}] lacks 'bbox_label_3d'")
        check_integer(inst['bbox_label_3d'],
                      f'{where}: instances[{k}].bbox_label_3d', low=-1)


def load_infos(path: Union[str, os.PathLike]) -> Dict[str, Any]:
    """Load an info ``.pkl`` written by ``iabev create-data`` and validate it.

    Args:
        path: the info file.

    Returns:
        ``{'metainfo': dict, 'data_list': list}`` (see ``docs/architecture.md``).

    Raises:
        FileNotFoundError: ``path`` does not exist.
        ValueError / KeyError: see :func:`validate_infos`.
    """
    from iabev_plugin.utils.validation import read_pickle
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(
            f'info file {path} does not exist; create it with '
            f'`iabev create-data nuscenes --root DATA --out DIR`')
    infos = read_pickle(path, 'info file')
    return validate_infos(infos, name=str(path))
