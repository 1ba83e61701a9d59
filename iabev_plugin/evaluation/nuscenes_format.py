"""The official nuScenes detection results JSON and the GT of our info files,
as :class:`~iabev_plugin.evaluation.nuscenes_eval.EvalBoxArrays`.

Frames: our boxes live in the key frame's LiDAR frame (``docs/architecture.md``,
z = gravity centre, yaw from +x, ``(vx, vy)``); the results file and the
evaluation use the GLOBAL frame, reached with ``lidar2global = ego2global @
lidar2ego`` of the info (rotation ``R``).  Sizes are not touched by the rigid
transform.  Two conversions of yaw / velocity, because the LiDAR and ego
frames are slightly tilted against the global x-y plane:

* predictions (:func:`lidar_boxes_to_global`), as mmdet3d writes results: the
  box rotation is ``R @ Rz(yaw)``, its yaw the heading projected on the
  global x-y plane (the devkit's ``quaternion_yaw``), velocity ``(vx, vy, 0)``
  rotated by ``R`` with x-y kept;
* info GT (:func:`info_boxes_to_global`): the exact inverse of what the
  converter (and mmdet3d's) did to the upright database boxes and planar
  velocities - it rotated them by ``R^T`` and kept the x-y part, i.e.
  applied the 2x2 block ``(R^T)[:2, :2]`` to the planar heading and
  velocity - so the numpy backend sees the database's own GT.
"""
from __future__ import annotations

import json
import os
from typing import (Any, Dict, List, Mapping, Optional, Sequence, Tuple,
                    Union)

import numpy as np

from iabev_plugin.utils.io import atomic_write
from .nuscenes_eval import (ATTRIBUTE_NAMES, DETECTION_NAMES, NO_ATTRIBUTE,
                            UNKNOWN_NUM_PTS, BikeRacks, DetectionEvalConfig,
                            EvalBoxArrays, ego_distance, matrix_to_quaternion,
                            quaternion_to_matrix, quaternion_yaw,
                            yaw_to_quaternion)

PathLike = Union[str, os.PathLike]

# ``meta`` of our results files: a camera-only detector.
RESULTS_META: Dict[str, bool] = {
    'use_camera': True, 'use_lidar': False, 'use_radar': False,
    'use_map': False, 'use_external': False}
RESULT_KEYS: Tuple[str, ...] = (
    'sample_token', 'translation', 'size', 'rotation', 'velocity',
    'detection_name', 'detection_score', 'attribute_name')

# Attribute assignment of mmdet3d's nuScenes metric: a box faster than this
# (m/s, BEV) is "moving"; otherwise a per-class resting attribute.
MOVING_SPEED = 0.2
DEFAULT_ATTRIBUTE: Dict[str, str] = {
    'car': 'vehicle.parked', 'pedestrian': 'pedestrian.moving',
    'trailer': 'vehicle.parked', 'truck': 'vehicle.parked',
    'bus': 'vehicle.moving', 'motorcycle': 'cycle.without_rider',
    'construction_vehicle': 'vehicle.parked',
    'bicycle': 'cycle.without_rider', 'barrier': '', 'traffic_cone': ''}
MOVING_ATTRIBUTE: Dict[str, str] = {
    **{c: 'vehicle.moving' for c in
       ('car', 'construction_vehicle', 'bus', 'truck', 'trailer')},
    'bicycle': 'cycle.with_rider', 'motorcycle': 'cycle.with_rider'}
RESTING_ATTRIBUTE: Dict[str, str] = {
    'pedestrian': 'pedestrian.standing', 'bus': 'vehicle.stopped'}
# Category the devkit's bicycle-rack filter looks for; our infos carry it
# only if the instances have an optional ``category_name``.
BIKE_RACK_CATEGORY = 'static_object.bicycle_rack'


def default_attribute(name: str, moving: bool) -> str:
    """mmdet3d's attribute of a predicted box of class ``name`` that is
    ``moving`` (BEV speed above :data:`MOVING_SPEED`) or not."""
    table = MOVING_ATTRIBUTE if moving else RESTING_ATTRIBUTE
    return table.get(name, DEFAULT_ATTRIBUTE[name])


# ----------------------------------------------------------------------------
# Frames
# ----------------------------------------------------------------------------
def lidar_to_global_matrix(info: Mapping) -> np.ndarray:
    """(4, 4) LiDAR(key frame) -> global of one info."""
    try:
        lidar2ego = np.asarray(info['lidar_points']['lidar2ego'], np.float64)
        ego2global = np.asarray(info['ego2global'], np.float64)
    except KeyError as err:
        raise KeyError(f"info {info.get('token', '?')}: missing {err} "
                       "(need 'ego2global' and lidar_points.lidar2ego)") \
            from err
    if lidar2ego.shape != (4, 4) or ego2global.shape != (4, 4):
        raise ValueError(f"info {info.get('token', '?')}: lidar2ego / "
                         'ego2global must be 4x4')
    return ego2global @ lidar2ego


def lidar_boxes_to_global(boxes: np.ndarray, lidar2global: np.ndarray
                          ) -> Dict[str, np.ndarray]:
    """Boxes of our convention -> global devkit quantities.

    Args:
        boxes: (K, 7 or 9) ``(x, y, z, l, w, h, yaw[, vx, vy])`` in the LiDAR
            frame; without velocity the velocity is NaN.
        lidar2global: (4, 4) rigid transform.

    Returns:
        ``translation`` (K, 3), ``size`` (K, 3) as (w, l, h), ``yaw`` (K,),
        ``rotation`` (K, 4) quaternion (w, x, y, z) = the transform's rotation
        composed with the box yaw, ``velocity`` (K, 2); all global.
    """
    boxes = np.asarray(boxes, np.float64)
    if boxes.ndim != 2 or boxes.shape[1] not in (7, 9):
        raise ValueError('boxes: expected (K, 7) or (K, 9) as (x, y, z, l, w, '
                         f'h, yaw[, vx, vy]), got {boxes.shape}')
    rot, trans = lidar2global[:3, :3], lidar2global[:3, 3]
    c, s = np.cos(boxes[:, 6]), np.sin(boxes[:, 6])
    box_rot = np.zeros((len(boxes), 3, 3))
    box_rot[:, 0, 0], box_rot[:, 0, 1] = c, -s
    box_rot[:, 1, 0], box_rot[:, 1, 1] = s, c
    box_rot[:, 2, 2] = 1.0
    full = rot[None] @ box_rot                               # box -> global
    vel = np.full((len(boxes), 2), np.nan)
    if boxes.shape[1] == 9:
        vel = boxes[:, 7:9] @ rot[:2, :2].T
    return {'translation': boxes[:, :3] @ rot.T + trans,
            'size': boxes[:, [4, 3, 5]],
            'yaw': np.arctan2(full[:, 1, 0], full[:, 0, 0]),
            'rotation': matrix_to_quaternion(full),
            'velocity': vel}


def info_boxes_to_global(boxes: np.ndarray, lidar2global: np.ndarray
                         ) -> Dict[str, np.ndarray]:
    """Info-file GT boxes -> global devkit quantities (see module doc).

    Args:
        boxes: (K, 9) ``(x, y, z, l, w, h, yaw, vx, vy)`` LiDAR frame.
        lidar2global: (4, 4) rigid transform.

    Returns:
        ``translation`` (K, 3), ``size`` (K, 3) as (w, l, h), ``yaw`` (K,),
        ``rotation`` (K, 4) upright quaternions, ``velocity`` (K, 2).
    """
    boxes = np.asarray(boxes, np.float64).reshape(-1, 9)
    rot, trans = lidar2global[:3, :3], lidar2global[:3, 3]
    # The converter mapped planar global vectors v to (R^T)[:2, :2] v.
    planar_inv = np.linalg.inv(rot.T[:2, :2])
    heading = np.stack([np.cos(boxes[:, 6]), np.sin(boxes[:, 6])], 1)
    heading = heading @ planar_inv.T
    yaw = np.arctan2(heading[:, 1], heading[:, 0])
    return {'translation': boxes[:, :3] @ rot.T + trans,
            'size': boxes[:, [4, 3, 5]], 'yaw': yaw,
            'rotation': yaw_to_quaternion(yaw),
            'velocity': boxes[:, 7:9] @ planar_inv.T}


# ----------------------------------------------------------------------------
# Results JSON
# ----------------------------------------------------------------------------
def predictions_to_global(token: str, boxes: np.ndarray, scores: np.ndarray,
                          labels: np.ndarray, classes: Sequence[str],
                          lidar2global: np.ndarray,
                          max_boxes: int = DetectionEvalConfig
                          .max_boxes_per_sample) -> Dict[str, Any]:
    """One sample's predictions in the global frame, as the results file
    holds them: highest scores first, at most ``max_boxes`` (the devkit
    refuses a sample with more), mmdet3d's default attributes.

    Args:
        token: sample token.
        boxes: (K, 9) LiDAR-frame boxes with velocity.
        scores: (K,) detection scores.
        labels: (K,) indices into ``classes``.
        classes: class names of the model's labels (nuScenes names).
        lidar2global: (4, 4).

    Returns:
        ``translation`` (K', 3), ``size`` (K', 3) wlh, ``rotation`` (K', 4),
        ``yaw`` (K',), ``velocity`` (K', 2), ``score`` (K',), ``name`` and
        ``attribute`` (lists of K' str).
    """
    boxes = np.asarray(boxes, np.float64)
    if boxes.size == 0:
        boxes = boxes.reshape(0, 9)
    scores = np.asarray(scores, np.float64).reshape(-1)
    labels = np.asarray(labels, np.int64).reshape(-1)
    if boxes.ndim != 2 or boxes.shape[1] != 9:
        raise ValueError(f'sample {token}: bboxes_3d must be (K, 9) (x, y, z, '
                         f'l, w, h, yaw, vx, vy), got {boxes.shape}')
    if not (len(boxes) == len(scores) == len(labels)):
        raise ValueError(f'sample {token}: bboxes_3d {boxes.shape}, scores_3d '
                         f'{scores.shape} and labels_3d {labels.shape} must '
                         'have the same length')
    if len(labels) and (labels.min() < 0 or labels.max() >= len(classes)):
        raise ValueError(f'sample {token}: labels_3d must index the '
                         f'{len(classes)} classes {tuple(classes)}')
    unknown = [c for c in classes if c not in DEFAULT_ATTRIBUTE]
    if unknown:
        raise ValueError(f'classes {unknown} are not nuScenes detection '
                         f'classes {DETECTION_NAMES}')
    if not np.isfinite(scores).all() or not np.isfinite(boxes).all():
        raise ValueError(f'sample {token}: non-finite boxes or scores')
    order = np.argsort(-scores, kind='stable')[:max_boxes]
    g = lidar_boxes_to_global(boxes[order], lidar2global)
    moving = np.linalg.norm(g['velocity'], axis=1) > MOVING_SPEED
    names = [classes[i] for i in labels[order].tolist()]
    g['score'] = scores[order]
    g['name'] = names
    g['attribute'] = [default_attribute(n, m)
                      for n, m in zip(names, moving.tolist())]
    return g


def global_records(token: str, g: Mapping[str, Any]) -> List[dict]:
    """Result records (the official per-box dicts) of
    :func:`predictions_to_global` output."""
    return [{'sample_token': token, 'translation': t, 'size': s,
             'rotation': r, 'velocity': v, 'detection_name': n,
             'detection_score': c, 'attribute_name': a}
            for t, s, r, v, n, c, a in zip(
                g['translation'].tolist(), g['size'].tolist(),
                g['rotation'].tolist(), g['velocity'].tolist(), g['name'],
                g['score'].tolist(), g['attribute'])]


def format_sample_results(token: str, boxes: np.ndarray, scores: np.ndarray,
                          labels: np.ndarray, classes: Sequence[str],
                          lidar2global: np.ndarray,
                          max_boxes: int = DetectionEvalConfig
                          .max_boxes_per_sample) -> List[dict]:
    """Result records of one sample (see :func:`predictions_to_global`)."""
    return global_records(token, predictions_to_global(
        token, boxes, scores, labels, classes, lidar2global, max_boxes))


def global_to_arrays(per_sample: Sequence[Mapping[str, Any]],
                     ego_translation: np.ndarray) -> EvalBoxArrays:
    """:func:`predictions_to_global` outputs of samples ``0..S-1`` ->
    :class:`EvalBoxArrays`, the same numbers as :func:`results_to_arrays` of
    their records (yaw re-derived from the written quaternion)."""
    parts = []
    label_of = {n: i for i, n in enumerate(DETECTION_NAMES)}
    attr_of = {n: i for i, n in enumerate(ATTRIBUTE_NAMES)}
    attr_of[''] = NO_ATTRIBUTE
    for s, g in enumerate(per_sample):
        k = len(g['score'])
        if not k:
            continue
        parts.append(EvalBoxArrays.from_columns(
            sample=np.full(k, s), translation=g['translation'],
            size=g['size'], yaw=quaternion_yaw(g['rotation']),
            velocity=g['velocity'], label=[label_of[n] for n in g['name']],
            score=g['score'], attribute=[attr_of[a] for a in g['attribute']],
            ego_dist=ego_distance(g['translation'], ego_translation[s][None])))
    return EvalBoxArrays.concatenate(parts)


def write_results_json(path: PathLike, results: Dict[str, List[dict]],
                       meta: Optional[dict] = None) -> None:
    """Write ``{'meta': ..., 'results': ...}`` atomically (one ``dumps``:
    ``json.dump`` to a file is several times slower)."""
    text = json.dumps({'meta': dict(meta or RESULTS_META),
                       'results': results})
    with atomic_write(path) as f:
        f.write(text)


def load_results_json(path: PathLike) -> Tuple[Dict[str, List[dict]], dict]:
    """Read an official-format results file.

    Returns:
        ``results`` (sample token -> records) and ``meta``.
    """
    from iabev_plugin.utils.validation import read_json
    data = read_json(path, 'results file')
    if not isinstance(data, dict) or 'results' not in data:
        raise KeyError(f"{path}: expected a dict with 'meta' and 'results' "
                       '(the nuScenes detection results format)')
    if not isinstance(data['results'], dict):
        raise ValueError(f"{path}: 'results' must map sample tokens to lists "
                         'of boxes')
    if 'meta' not in data:
        raise KeyError(f"{path}: missing 'meta'")
    if not isinstance(data['meta'], dict):
        raise ValueError(f"{path}: 'meta' must be a dict (use_camera, "
                         f"use_lidar, ...), got {type(data['meta']).__name__}")
    return data['results'], data['meta']


def check_sample_tokens(results: Mapping[str, list],
                        sample_tokens: Sequence[str], name: str) -> None:
    """The results must cover exactly the GT samples (the devkit's rule)."""
    have, want = set(results), set(sample_tokens)
    unknown, missing = sorted(have - want), sorted(want - have)
    if unknown:
        raise KeyError(f'{name}: {len(unknown)} sample token(s) not in the GT '
                       f'samples, e.g. {unknown[:3]}')
    if missing:
        raise KeyError(f'{name}: no entry for {len(missing)} of the '
                       f'{len(want)} GT samples, e.g. {missing[:3]} (every '
                       'sample needs a list, empty if it has no boxes)')


def results_to_arrays(results: Mapping[str, List[dict]],
                      sample_index: Mapping[str, int],
                      ego_translation: np.ndarray,
                      name: str = 'results') -> EvalBoxArrays:
    """Result records -> :class:`EvalBoxArrays` (rows in the results' order).

    Args:
        results: sample token -> list of records (``RESULT_KEYS``).
        sample_index: sample token -> index (into ``ego_translation``).
        ego_translation: (S, 3) global ego position of each sample.
        name: file name for error messages.
    """
    recs, samples = [], []
    for token, boxes in results.items():
        if token not in sample_index:
            raise KeyError(f'{name}: unknown sample token {token!r}')
        if not isinstance(boxes, list):
            raise ValueError(f'{name}: results[{token!r}] must be a list')
        recs.extend(boxes)
        samples.extend([sample_index[token]] * len(boxes))
    for i, r in enumerate(recs):
        if not isinstance(r, Mapping):
            raise ValueError(f'{name}: box {i} must be a dict of '
                             f'{list(RESULT_KEYS)}, got {type(r).__name__}')
        missing = [k for k in RESULT_KEYS if k not in r]
        if missing:
            raise KeyError(f'{name}: box {i} of sample {r.get("sample_token")}'
                           f' lacks {missing}')
    if not recs:
        return EvalBoxArrays.empty()
    token_of = {i: t for t, i in sample_index.items()}
    bad = [r['sample_token'] for r, s in zip(recs, samples)
           if r['sample_token'] != token_of[s]]
    if bad:
        raise ValueError(f'{name}: boxes whose sample_token differs from the '
                         f'results key they are listed under, e.g. {bad[0]}')
    label_of = {n: i for i, n in enumerate(DETECTION_NAMES)}
    attr_of = {n: i for i, n in enumerate(ATTRIBUTE_NAMES)}
    attr_of[''] = NO_ATTRIBUTE
    try:
        label = [label_of[r['detection_name']] for r in recs]
    except KeyError as err:
        raise ValueError(f'{name}: unknown detection_name {err}; expected one '
                         f'of {DETECTION_NAMES}') from err
    try:
        attribute = [attr_of[r['attribute_name']] for r in recs]
    except KeyError as err:
        raise ValueError(f"{name}: unknown attribute_name {err}; expected '' "
                         f'or one of {ATTRIBUTE_NAMES}') from err
    # numpy would read '1.5' and True as numbers: a quoted number in a
    # results file is a type error
    for i, r in enumerate(recs):
        for key in ('translation', 'size', 'rotation', 'velocity',
                    'detection_score'):
            value = r[key]
            items = value if isinstance(value, (list, tuple)) else [value]
            if any(isinstance(v, (str, bytes, bool)) for v in items):
                raise ValueError(f'{name}: box {i} of sample '
                                 f"{r['sample_token']}: {key} must hold "
                                 f'numbers, got {value!r}'[:300])
    try:
        translation = np.array([r['translation'] for r in recs], np.float64)
        size = np.array([r['size'] for r in recs], np.float64)
        rotation = np.array([r['rotation'] for r in recs], np.float64)
        velocity = np.array([r['velocity'] for r in recs], np.float64)
        score = np.array([r['detection_score'] for r in recs], np.float64)
    except (ValueError, TypeError) as err:
        raise ValueError(f'{name}: translation/size (3), rotation (4), '
                         f'velocity (2) and detection_score must be numbers '
                         f'({err})') from err
    # which record a row is: 'box 2 of sample abc'
    position = [i for boxes in results.values() for i in range(len(boxes))]

    def where(row: int) -> str:
        return (f'{name}: box {position[row]} of sample '
                f'{recs[row]["sample_token"]}')

    for key, arr, width in (('translation', translation, 3), ('size', size, 3),
                            ('rotation', rotation, 4),
                            ('velocity', velocity, 2)):
        if arr.shape != (len(recs), width):
            row = next((j for j, r in enumerate(recs)
                        if np.shape(r[key]) != (width,)), 0)
            raise ValueError(f'{where(row)}: {key} must have {width} numbers, '
                             f'got {recs[row][key]!r}'[:300])
    # the devkit's rules (EvalBox): no NaN, and velocity may be NaN (unknown)
    # but never infinite; sizes > 0, a rotation quaternion of non-zero norm,
    # finite scores (the devkit's GT boxes carry -1)
    checks = (('translation', ~np.isfinite(translation).all(1),
               'finite numbers (no NaN or infinity)'),
              ('size', ~(np.isfinite(size).all(1) & (size > 0).all(1)),
               'finite numbers > 0 (no NaN or infinity)'),
              ('rotation', ~(np.isfinite(rotation).all(1)
                             & (np.abs(rotation).sum(1) > 0)),
               'a finite quaternion (w, x, y, z) of non-zero norm'),
              ('velocity', np.isinf(velocity).any(1),
               'finite numbers (or NaN for unknown)'),
              ('detection_score', ~np.isfinite(score), 'a finite number'))
    for key, bad, expected in checks:
        if bad.any():
            row = int(np.flatnonzero(bad)[0])
            raise ValueError(f'{where(row)}: {key} must be {expected}, got '
                             f'{recs[row][key]!r} ({int(bad.sum())} box(es) '
                             'like it)')
    try:
        num_pts = np.array([int(r.get('num_pts', UNKNOWN_NUM_PTS))
                            for r in recs])
    except (TypeError, ValueError) as err:
        raise ValueError(f'{name}: num_pts must be integers ({err})') from err
    sample = np.asarray(samples, np.int64)
    return EvalBoxArrays.from_columns(
        sample=sample, translation=translation, size=size,
        yaw=quaternion_yaw(rotation), velocity=velocity, label=label,
        score=score, attribute=attribute, num_pts=num_pts,
        ego_dist=ego_distance(translation, ego_translation[sample]))


# ----------------------------------------------------------------------------
# GT of the info file
# ----------------------------------------------------------------------------
def info_attribute_names(metainfo: Mapping) -> Tuple[str, ...]:
    """Names of the infos' ``attr_label`` values (mmdet3d's order with
    'None' last, as written by ``iabev create-data``; a metainfo
    ``attributes`` list overrides it)."""
    if 'attributes' in metainfo:
        return tuple(metainfo['attributes'])
    from iabev_plugin.datasets.converters.nuscenes_converter import \
        ATTRIBUTE_NAMES as CONVERTER_ATTRIBUTES
    return tuple(CONVERTER_ATTRIBUTES)


def infos_to_gt(infos: Mapping, tokens: Optional[Sequence[str]] = None,
                name: str = 'infos'
                ) -> Tuple[List[str], EvalBoxArrays, np.ndarray,
                           Optional[BikeRacks]]:
    """GT boxes of an info file in the global frame.

    Args:
        infos: ``{'metainfo', 'data_list'}`` (``docs/architecture.md``).
        tokens: evaluate these samples only (in this order); all by default.
        name: file name for error messages.

    Returns:
        sample tokens, GT boxes (sample indices into the tokens), (S, 3) ego
        translation per sample, and the bicycle racks (None when the infos
        carry no ``category_name`` on their instances, so the devkit's rack
        filter cannot be applied).
    """
    metainfo, data_list = infos['metainfo'], infos['data_list']
    by_token = {info['token']: info for info in data_list}
    tokens = list(by_token) if tokens is None else list(tokens)
    unknown = [t for t in tokens if t not in by_token]
    if unknown:
        raise KeyError(f'{name}: {len(unknown)} sample token(s) are not in the '
                       f'info file, e.g. {unknown[:3]}')
    categories = metainfo.get('categories')
    if not isinstance(categories, Mapping):
        raise KeyError(f"{name}: metainfo lacks 'categories' (name -> label)")
    label_name = {int(v): k for k, v in categories.items()}
    to_devkit = {}
    for lab, cname in label_name.items():
        if cname not in DETECTION_NAMES:
            raise ValueError(f'{name}: category {cname!r} is not a nuScenes '
                             f'detection class {DETECTION_NAMES}')
        to_devkit[lab] = DETECTION_NAMES.index(cname)
    attr_names = info_attribute_names(metainfo)
    attr_map = np.array([ATTRIBUTE_NAMES.index(a) if a in ATTRIBUTE_NAMES
                         else NO_ATTRIBUTE for a in attr_names], np.int64)
    parts, ego, racks = [], np.zeros((len(tokens), 3)), []
    has_category = False
    for s, token in enumerate(tokens):
        info = by_token[token]
        l2g = lidar_to_global_matrix(info)
        ego[s] = np.asarray(info['ego2global'], np.float64)[:3, 3]
        inst = info['instances']
        has_category |= any('category_name' in i for i in inst)
        rack = [i for i in inst if i.get('category_name') == BIKE_RACK_CATEGORY]
        if rack:
            g = info_boxes_to_global(np.array(
                [r['bbox_3d'][:7] + [0.0, 0.0] for r in rack], np.float64), l2g)
            racks.append((np.full(len(rack), s), g))
        inst = [i for i in inst if i['bbox_label_3d'] >= 0]
        if not inst:
            continue
        try:
            box = np.array([i['bbox_3d'][:7] + list(i['velocity'][:2])
                            for i in inst], np.float64)
            label = [to_devkit[int(i['bbox_label_3d'])] for i in inst]
            attr = np.array([i['attr_label'] for i in inst], np.int64)
            pts = [int(i['num_lidar_pts']) + int(i['num_radar_pts'])
                   for i in inst]
        except KeyError as err:
            raise KeyError(f'{name}: an instance of sample {token} lacks '
                           f'{err} (or has an unknown bbox_label_3d)') from err
        if ((attr < 0) | (attr >= len(attr_map))).any():
            raise ValueError(f'{name}: sample {token}: attr_label must index '
                             f'{attr_names}')
        g = info_boxes_to_global(box, l2g)
        parts.append(EvalBoxArrays.from_columns(
            sample=np.full(len(inst), s), translation=g['translation'],
            size=g['size'], yaw=g['yaw'], velocity=g['velocity'],
            label=label, attribute=attr_map[attr], num_pts=pts,
            ego_dist=ego_distance(g['translation'], ego[s][None])))
    bike_racks = None
    if has_category:
        if racks:
            bike_racks = BikeRacks(
                sample=np.concatenate([r[0] for r in racks]).astype(np.int64),
                translation=np.concatenate([r[1]['translation']
                                            for r in racks]),
                size=np.concatenate([r[1]['size'] for r in racks]),
                rotation=quaternion_to_matrix(np.concatenate(
                    [r[1]['rotation'] for r in racks])))
        else:
            bike_racks = BikeRacks(np.zeros(0, np.int64), np.zeros((0, 3)),
                                   np.ones((0, 3)), np.zeros((0, 3, 3)))
    return tokens, EvalBoxArrays.concatenate(parts), ego, bike_racks


def summary_with_meta(summary: dict, meta: Optional[dict]) -> dict:
    """``metrics_summary.json`` content: the summary plus the results' meta
    (the devkit's ``DetectionEval.main``)."""
    out = dict(summary)
    out['meta'] = dict(meta or {})
    return out


def write_json(path: PathLike, content: dict, indent: int = 2) -> None:
    """Atomic JSON dump (NaN written as ``NaN``, like the devkit)."""
    text = json.dumps(content, indent=indent)
    with atomic_write(path) as f:
        f.write(text)
