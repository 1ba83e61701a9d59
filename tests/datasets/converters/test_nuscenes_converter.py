"""The nuScenes info converter, checked against nuscenes-devkit.

Runs on the synthetic nuScenes database (``synthetic_root``) and its infos
(``synthetic_infos``, tests/conftest.py).  Every geometric quantity of the
infos is recomputed here from the raw devkit records along the devkit's own
chains (``get_box``, ``get_sample_data``, ``view_points``, pyquaternion), and
the 2D boxes by an independent 3D frustum clipping.
"""
from __future__ import annotations

import json
import os
import pickle
import re
import shutil
from pathlib import Path

import numpy as np
import pytest
from pyquaternion import Quaternion

from iabev_plugin.datasets.converters import create_nuscenes_infos, load_infos
from iabev_plugin.datasets.converters.infos import (CAM_INSTANCE_KEYS,
                                                    IMAGE_KEYS, INFO_KEYS,
                                                    INSTANCE_KEYS,
                                                    calibration_fingerprint,
                                                    tables_fingerprint)
from iabev_plugin.structures.boxes import transform_boxes
from iabev_plugin.structures.classes import CAMERA_NAMES, NUSCENES_CLASSES

nuscenes = pytest.importorskip('nuscenes')
from nuscenes.eval.common.utils import quaternion_yaw  # noqa: E402
from nuscenes.eval.detection.utils import category_to_detection_name  # noqa: E402
from nuscenes.nuscenes import NuScenes  # noqa: E402
from nuscenes.utils.geometry_utils import (BoxVisibility, box_in_image,  # noqa: E402
                                           view_points)
from nuscenes.utils.splits import create_splits_scenes  # noqa: E402

# mmdet3d's attribute order, spelled out independently of the converter.
ATTRIBUTES = ['cycle.with_rider', 'cycle.without_rider', 'pedestrian.moving',
              'pedestrian.standing', 'pedestrian.sitting_lying_down',
              'vehicle.moving', 'vehicle.parked', 'vehicle.stopped', 'None']
TABLES = ['attribute', 'calibrated_sensor', 'category', 'ego_pose', 'instance',
          'log', 'map', 'sample', 'sample_annotation', 'sample_data', 'scene',
          'sensor', 'visibility']
NEAR = 0.1
MAX_SAMPLES = 6            # samples checked per split in the geometric tests


def _version(root: Path) -> str:
    found = [v for v in ('v1.0-trainval', 'v1.0-mini', 'v1.0-test')
             if (root / v).is_dir()]
    assert found, f'no nuScenes version folder in {root}'
    return found[0]


@pytest.fixture(scope='module')
def nusc(synthetic_infos):
    root = synthetic_infos['root']
    return NuScenes(_version(root), str(root), verbose=False)


@pytest.fixture(scope='module')
def infos(synthetic_infos):
    return {split: load_infos(synthetic_infos[split])
            for split in ('train', 'val')}


def _some(data_list):
    step = max(1, len(data_list) // MAX_SAMPLES)
    return data_list[::step][:MAX_SAMPLES]


def _pose(rec) -> np.ndarray:
    """4x4 from a devkit record, via pyquaternion (independent of the code)."""
    m = np.eye(4)
    m[:3, :3] = Quaternion(rec['rotation']).rotation_matrix
    m[:3, 3] = rec['translation']
    return m


def _wrap(a):
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


# ------------------------------------------------------------------ layout
def test_layout_and_splits(nusc, infos):
    splits = create_splits_scenes()
    for split, data in infos.items():
        meta = data['metainfo']
        assert meta == {
            'dataset': 'nuscenes', 'version': nusc.version, 'info_version': '1.3',
            'categories': {c: i for i, c in enumerate(NUSCENES_CLASSES)},
            'box_convention': 'gravity_center',
            'source': {'database_version': nusc.version,
                       'calibration_fingerprint': calibration_fingerprint(
                           Path(nusc.dataroot) / nusc.version),
                       'tables_fingerprint': tables_fingerprint(
                           Path(nusc.dataroot) / nusc.version)}}
        # Every key frame of every scene of the devkit split, nothing else.
        names = set(splits[split])
        expected = {s['token'] for s in nusc.sample
                    if nusc.get('scene', s['scene_token'])['name'] in names}
        tokens = [info['token'] for info in data['data_list']]
        assert len(tokens) == len(set(tokens)) and set(tokens) == expected
        assert expected, f'synthetic world has no {split} scene'
        # Ordered by scene, then timestamp; each scene contiguous.
        keys = [(info['scene_name'], info['timestamp'])
                for info in data['data_list']]
        assert keys == sorted(keys)
        for i, info in enumerate(data['data_list']):
            assert set(INFO_KEYS) <= set(info)
            assert info['sample_idx'] == i
            assert list(info['images']) == list(CAMERA_NAMES)
            assert list(info['cam_instances']) == list(CAMERA_NAMES)
            for img in info['images'].values():
                assert set(IMAGE_KEYS) <= set(img)
            for inst in info['instances']:
                assert set(INSTANCE_KEYS) <= set(inst)
            for cam_list in info['cam_instances'].values():
                for inst in cam_list:
                    assert set(CAM_INSTANCE_KEYS) <= set(inst)
            sample = nusc.get('sample', info['token'])
            assert info['timestamp'] == pytest.approx(sample['timestamp'] / 1e6)
            lidar_sd = nusc.get('sample_data', sample['data']['LIDAR_TOP'])
            assert info['lidar_points']['lidar_path'] == lidar_sd['filename']
            assert info['lidar_points']['num_pts_feats'] == 5
            assert (nusc.dataroot / Path(info['lidar_points']['lidar_path'])).is_file()


def test_prev_links_follow_devkit(nusc, infos):
    for data in infos.values():
        data_list = data['data_list']
        num_first = 0
        for info in data_list:
            sample = nusc.get('sample', info['token'])
            scene = nusc.get('scene', sample['scene_token'])
            assert (info['scene_token'], info['scene_name']) == \
                (scene['token'], scene['name'])
            if sample['prev']:
                assert info['prev_token'] == sample['prev']
                assert data_list[info['prev_idx']]['token'] == sample['prev']
                assert data_list[info['prev_idx']]['scene_token'] == scene['token']
            else:
                num_first += 1
                assert info['prev_idx'] == -1 and info['prev_token'] == ''
        assert num_first == len({i['scene_token'] for i in data_list})


# ------------------------------------------------------------------- boxes
def test_boxes_match_devkit(nusc, infos):
    checked = 0
    for data in infos.values():
        for info in _some(data['data_list']):
            sample = nusc.get('sample', info['token'])
            assert [i['ann_token'] for i in info['instances']] == sample['anns']
            lidar2ego = np.asarray(info['lidar_points']['lidar2ego'])
            ego2global = np.asarray(info['ego2global'])
            # Matrices of the info == the devkit records of the LiDAR.
            lidar_sd = nusc.get('sample_data', sample['data']['LIDAR_TOP'])
            np.testing.assert_allclose(lidar2ego, _pose(nusc.get(
                'calibrated_sensor', lidar_sd['calibrated_sensor_token'])), atol=1e-12)
            np.testing.assert_allclose(ego2global, _pose(nusc.get(
                'ego_pose', lidar_sd['ego_pose_token'])), atol=1e-12)
            if not info['instances']:
                continue
            boxes = np.array([i['bbox_3d'] for i in info['instances']])
            # (a) devkit's own chain into the LiDAR frame; yaw as the devkit
            # evaluation measures it (heading of the box x-axis).
            _, lidar_boxes, _ = nusc.get_sample_data(sample['data']['LIDAR_TOP'])
            for box, dk in zip(boxes, lidar_boxes):
                np.testing.assert_allclose(box[:3], dk.center, atol=1e-6)
                np.testing.assert_allclose(box[3:6], dk.wlh[[1, 0, 2]], atol=1e-6)
                assert abs(_wrap(box[6] - quaternion_yaw(dk.orientation))) < 1e-6
            # (b) info box -> ego -> global == nusc.get_box.  The centre and
            # size are exact; the yaw is exact when LIDAR_TOP is level in
            # the world and otherwise off by at most ~tilt**2: a 7-DoF box
            # cannot keep the pitch / roll a tilted mount gives it.
            lidar2global = ego2global @ lidar2ego
            tilt = np.arccos(np.clip(lidar2global[2, 2], -1, 1))
            centres = boxes[:, :3] @ lidar2global[:3, :3].T + lidar2global[:3, 3]
            heading = np.stack([np.cos(boxes[:, 6]), np.sin(boxes[:, 6]),
                                np.zeros(len(boxes))], 1) @ lidar2global[:3, :3].T
            yaws = np.arctan2(heading[:, 1], heading[:, 0])
            for m, inst in enumerate(info['instances']):
                dk = nusc.get_box(inst['ann_token'])
                np.testing.assert_allclose(centres[m], dk.center, atol=1e-6)
                np.testing.assert_allclose(boxes[m, 3:6], dk.wlh[[1, 0, 2]], atol=1e-6)
                assert abs(_wrap(yaws[m] - quaternion_yaw(dk.orientation))) \
                    < 1e-6 + 2 * tilt ** 2
                checked += 1
            if max(1 - lidar2ego[2, 2], 1 - ego2global[2, 2]) < 1e-12:
                # Level frames: the package's box transform agrees.
                glob = transform_boxes(transform_boxes(boxes, lidar2ego), ego2global)
                np.testing.assert_allclose(glob[:, :6], np.concatenate(
                    [centres, boxes[:, 3:6]], 1), atol=1e-6)
    assert checked > 0


def test_labels_attributes_validity(nusc, infos):
    labels = set()
    for data in infos.values():
        for info in data['data_list']:
            for inst in info['instances']:
                ann = nusc.get('sample_annotation', inst['ann_token'])
                name = category_to_detection_name(ann['category_name'])
                expected = NUSCENES_CLASSES.index(name) if name else -1
                assert inst['bbox_label_3d'] == expected
                labels.add(expected)
                attr = (nusc.get('attribute', ann['attribute_tokens'][0])['name']
                        if ann['attribute_tokens'] else 'None')
                assert inst['attr_label'] == ATTRIBUTES.index(attr)
                assert inst['bbox_3d_isvalid'] == \
                    (ann['num_lidar_pts'] + ann['num_radar_pts'] > 0)
                assert (inst['num_lidar_pts'], inst['num_radar_pts']) == \
                    (ann['num_lidar_pts'], ann['num_radar_pts'])
                assert inst['instance_token'] == ann['instance_token']
                assert inst['visibility'] == int(ann['visibility_token'] or 0)
    assert len(labels) >= 2


def test_velocity_rotated_into_lidar(nusc, infos):
    got, want = [], []
    for data in infos.values():
        for info in data['data_list']:
            sample = nusc.get('sample', info['token'])
            sd = nusc.get('sample_data', sample['data']['LIDAR_TOP'])
            q_ego = Quaternion(nusc.get('ego_pose', sd['ego_pose_token'])['rotation'])
            q_lidar = Quaternion(nusc.get(
                'calibrated_sensor', sd['calibrated_sensor_token'])['rotation'])
            for inst in info['instances']:
                v = nusc.box_velocity(inst['ann_token'])
                v = np.array([v[0], v[1], 0.0])     # planar, as nuScenes results
                want.append(q_lidar.inverse.rotate(q_ego.inverse.rotate(v))[:2])
                got.append(inst['velocity'])
    got, want = np.array(got), np.array(want)
    np.testing.assert_allclose(got, want, atol=1e-9)    # nan where the devkit has nan
    assert np.isnan(want).any(), 'no single-annotation instance (nan velocity) checked'
    assert (np.abs(np.nan_to_num(want)) > 0.5).any(), 'no moving object checked'


# ----------------------------------------------------------------- cameras
def test_camera_matrices_through_global(nusc, infos):
    """lidar2cam == the devkit's point chain LiDAR -> ego(t_lidar) -> global
    -> ego(t_cam) -> camera (``map_pointcloud_to_image``)."""
    rng = np.random.default_rng(0)
    pts = rng.uniform(-30, 30, (3, 50))
    for data in infos.values():
        for info in _some(data['data_list']):
            sample = nusc.get('sample', info['token'])
            lsd = nusc.get('sample_data', sample['data']['LIDAR_TOP'])
            lcs = nusc.get('calibrated_sensor', lsd['calibrated_sensor_token'])
            lpose = nusc.get('ego_pose', lsd['ego_pose_token'])
            world = Quaternion(lcs['rotation']).rotation_matrix @ pts \
                + np.array(lcs['translation'])[:, None]
            world = Quaternion(lpose['rotation']).rotation_matrix @ world \
                + np.array(lpose['translation'])[:, None]
            for cam in CAMERA_NAMES:
                img = info['images'][cam]
                csd = nusc.get('sample_data', sample['data'][cam])
                ccs = nusc.get('calibrated_sensor', csd['calibrated_sensor_token'])
                cpose = nusc.get('ego_pose', csd['ego_pose_token'])
                p = world - np.array(cpose['translation'])[:, None]
                p = Quaternion(cpose['rotation']).rotation_matrix.T @ p
                p = p - np.array(ccs['translation'])[:, None]
                p = Quaternion(ccs['rotation']).rotation_matrix.T @ p
                lidar2cam = np.asarray(img['lidar2cam'])
                ours = lidar2cam[:3, :3] @ pts + lidar2cam[:3, 3:]
                np.testing.assert_allclose(ours, p, atol=1e-8)
                np.testing.assert_allclose(img['cam2img'], ccs['camera_intrinsic'])
                np.testing.assert_allclose(img['cam2ego'], _pose(ccs), atol=1e-12)
                assert img['img_path'] == csd['filename']
                assert img['sample_data_token'] == csd['token']
                assert img['timestamp'] == pytest.approx(csd['timestamp'] / 1e6)


def test_corner_projection_matches_devkit(nusc, infos):
    """Box corners (full devkit orientation, LiDAR frame) and the info's box
    centres, projected with the info's lidar2cam + cam2img, land where the
    devkit's camera chain (``get_sample_data(cam)`` + ``view_points``) puts
    them."""
    checked = 0
    for data in infos.values():
        for info in _some(data['data_list']):
            if not info['instances']:
                continue
            sample = nusc.get('sample', info['token'])
            _, lidar_boxes, _ = nusc.get_sample_data(sample['data']['LIDAR_TOP'])
            centres = np.array([i['bbox_3d'][:3] for i in info['instances']])
            for cam in CAMERA_NAMES:
                img = info['images'][cam]
                _, cam_boxes, K = nusc.get_sample_data(
                    sample['data'][cam], box_vis_level=BoxVisibility.NONE)
                proj = np.eye(4)
                proj[:3, :3] = img['cam2img']
                proj = proj @ np.asarray(img['lidar2cam'])
                for m, (lb, cb) in enumerate(zip(lidar_boxes, cam_boxes)):
                    pts = np.concatenate([lb.corners(), centres[m][:, None]], 1)
                    ref = np.concatenate([cb.corners(), cb.center[:, None]], 1)
                    front = ref[2] > NEAR
                    if not front.any():
                        continue
                    dk_uv = view_points(ref[:, front], K, normalize=True)[:2]
                    q = (proj @ np.concatenate([pts, np.ones((1, 9))]))[:, front]
                    np.testing.assert_allclose(q[:2] / q[2], dk_uv, atol=1e-4)
                    checked += 1
    assert checked > 0


def _clip_polygon(poly, normal, offset):
    """Sutherland-Hodgman: keep the part of a 3D polygon with
    normal . p + offset >= 0."""
    out = []
    for a, b in zip(poly, poly[1:] + poly[:1]):
        da, db = normal @ a + offset, normal @ b + offset
        if da >= 0:
            out.append(a)
        if da * db < 0:
            out.append(a + (b - a) * (da / (da - db)))
    return out


def _reference_bbox(corners_cam, K, width, height):
    """2D box of the part of a solid box inside the view frustum, by clipping
    its six faces in 3D against near plane and the four image-border planes."""
    faces = [[0, 1, 2, 3], [4, 5, 6, 7], [0, 1, 5, 4],
             [2, 3, 7, 6], [0, 3, 7, 4], [1, 2, 6, 5]]
    planes = [(np.array([0, 0, 1.0]), -NEAR),
              (K[0], 0.0), (width * K[2] - K[0], 0.0),
              (K[1], 0.0), (height * K[2] - K[1], 0.0)]
    pts = []
    for face in faces:
        poly = [corners_cam[:, i] for i in face]
        for normal, offset in planes:
            poly = _clip_polygon(poly, normal, offset) if poly else poly
        pts += poly
    if not pts:
        return None
    uv = view_points(np.array(pts).T, K, normalize=True)[:2]
    lo, hi = uv.min(1), uv.max(1)
    return None if (hi - lo).min() <= 1e-9 else np.concatenate([lo, hi])


def test_cam_instances_against_frustum_clipping(nusc, infos):
    num_boxes = num_partial = 0
    for data in infos.values():
        for info in _some(data['data_list']):
            sample = nusc.get('sample', info['token'])
            for cam in CAMERA_NAMES:
                sd = nusc.get('sample_data', sample['data'][cam])
                _, dk_boxes, K = nusc.get_sample_data(
                    sd['token'], box_vis_level=BoxVisibility.NONE)
                size = (sd['width'], sd['height'])
                expected = {}
                for m, dk in enumerate(dk_boxes):
                    ref = _reference_bbox(dk.corners(), K, *size)
                    if ref is not None and dk.center[2] > 0:
                        expected[m] = ref
                got = {c['bbox_3d_index']: c for c in info['cam_instances'][cam]}
                assert set(got) == set(expected), cam
                for m, ref in expected.items():
                    np.testing.assert_allclose(got[m]['bbox'], ref, atol=1e-6)
                    assert got[m]['bbox_label'] == \
                        info['instances'][m]['bbox_label_3d']
                    num_partial += bool(ref[0] == 0 or ref[1] == 0
                                        or ref[2] == size[0] or ref[3] == size[1])
                # Whatever the devkit calls visible (ANY) is among them.
                for m, dk in enumerate(dk_boxes):
                    if box_in_image(dk, K, size, BoxVisibility.ANY):
                        assert m in got
                num_boxes += len(got)
    assert num_boxes > 0
    assert num_partial > 0, 'no box cut by the image border was checked'


# --------------------------------------------------------------- bad input
def _copy_tables(root: Path, dst: Path, version: str, new_version=None,
                 edit=None) -> Path:
    """A dataroot sharing ``root``'s sensor files, with (edited) tables."""
    dst.mkdir(parents=True)
    for entry in root.iterdir():
        if entry.name != version:
            os.symlink(entry, dst / entry.name)
    tables = dst / (new_version or version)
    tables.mkdir()
    for name in TABLES:
        rows = json.loads((root / version / f'{name}.json').read_text())
        if edit:
            rows = edit(name, rows)
        (tables / f'{name}.json').write_text(json.dumps(rows))
    return dst


def _assert_empty(out: Path):
    assert not out.exists() or list(out.iterdir()) == []


def test_not_a_dataroot(tmp_path):
    out = tmp_path / 'out'
    (tmp_path / 'empty').mkdir()
    with pytest.raises(FileNotFoundError, match='v1.0-trainval.*sample_annotation.json'):
        create_nuscenes_infos(tmp_path / 'empty', 'v1.0-trainval', out, progress=False)
    with pytest.raises(FileNotFoundError, match='does not exist'):
        create_nuscenes_infos(tmp_path / 'nowhere', 'v1.0-trainval', out,
                              progress=False)
    _assert_empty(out)


def test_missing_table_and_unknown_version(synthetic_infos, tmp_path):
    root = synthetic_infos['root']
    version = _version(root)
    bad = _copy_tables(root, tmp_path / 'db', version)
    (bad / version / 'sample_data.json').unlink()
    out = tmp_path / 'out'
    with pytest.raises(FileNotFoundError, match=r'lacks sample_data\.json'):
        create_nuscenes_infos(bad, version, out, progress=False)
    with pytest.raises(ValueError, match=r"v1\.0-mini.*v1\.0-test.*v1\.0-trainval"):
        create_nuscenes_infos(root, 'v1.0', out, progress=False)
    _assert_empty(out)


@pytest.mark.parametrize('channel', ['LIDAR_TOP', 'CAM_BACK_LEFT'])
def test_missing_sensor_file_is_named(synthetic_infos, tmp_path, channel):
    root = synthetic_infos['root']
    version = _version(root)
    state = {}

    def edit(name, rows):
        if name == 'sample_data':
            # The last key frame of this channel: conversion is far along
            # (the train split done) when it is met.
            sensors = {}
            for row in rows:
                if row['is_key_frame'] and channel in row['filename']:
                    sensors[row['token']] = row
            row = max(sensors.values(), key=lambda r: (r['timestamp'], r['token']))
            row['filename'] = row['filename'] + '.missing'
            state['file'] = row['filename']
        return rows

    bad = _copy_tables(root, tmp_path / 'db', version, edit=edit)
    out = tmp_path / 'out'
    out.mkdir()
    # A file from an earlier run must survive a failed run untouched.
    old = out / 'nuscenes_infos_train.pkl'
    old.write_bytes(b'previous run')
    with pytest.raises(FileNotFoundError, match=str(state['file']).replace('.', r'\.')):
        create_nuscenes_infos(bad, version, out, progress=False)
    assert sorted(p.name for p in out.iterdir()) == [old.name]
    assert old.read_bytes() == b'previous run'


def test_write_failure_leaves_no_file(synthetic_infos, tmp_path, monkeypatch):
    root = synthetic_infos['root']

    def broken_dump(obj, f, *args, **kwargs):
        f.write(b'partial')
        raise OSError('disk full')

    monkeypatch.setattr(pickle, 'dump', broken_dump)
    out = tmp_path / 'out'
    with pytest.raises(OSError, match='disk full'):
        create_nuscenes_infos(root, _version(root), out, progress=False)
    _assert_empty(out)


def test_cli_reports_bad_root(tmp_path, capsys):
    from iabev_plugin.cli import main
    rc = main(['create-data', 'nuscenes', '--root', str(tmp_path / 'none'),
               '--out', str(tmp_path / 'out'), '--no-progress'])
    assert rc == 2
    err = capsys.readouterr().err
    assert 'create-data' in err and 'does not exist' in err and len(err.splitlines()) == 1


# ---------------------------------------------------------- other versions
def _renamed(split_names, drop_annotations):
    """Table edit: scenes get the names of other devkit splits."""
    def edit(name, rows):
        if name == 'scene':
            for row, new in zip(sorted(rows, key=lambda r: r['name']), split_names):
                row['name'] = new
        if drop_annotations and name in ('sample_annotation', 'instance'):
            return []
        return rows
    return edit


def test_test_version_via_cli(synthetic_infos, nusc, tmp_path, capsys):
    from iabev_plugin.cli import main
    root = synthetic_infos['root']
    version = _version(root)
    test_names = create_splits_scenes()['test']
    db = _copy_tables(root, tmp_path / 'db', version, 'v1.0-test',
                      edit=_renamed(test_names, drop_annotations=True))
    out = tmp_path / 'out'
    rc = main(['create-data', 'nuscenes', '--root', str(db), '--version',
               'v1.0-test', '--out', str(out), '--prefix', 'synth', '--no-progress'])
    assert rc == 0, capsys.readouterr().err
    assert sorted(p.name for p in out.iterdir()) == ['synth_infos_test.pkl']
    data = load_infos(out / 'synth_infos_test.pkl')
    assert data['metainfo']['version'] == 'v1.0-test'
    num_scenes = min(len(nusc.scene), len(test_names))
    kept = {s['token'] for s in sorted(nusc.scene, key=lambda r: r['name'])[:num_scenes]}
    assert len(data['data_list']) == sum(
        s['scene_token'] in kept for s in nusc.sample)
    for info in data['data_list']:
        assert info['instances'] == []
        assert info['cam_instances'] == {c: [] for c in CAMERA_NAMES}
        assert info['scene_name'] in test_names


def test_mini_version_uses_mini_splits(synthetic_infos, tmp_path):
    root = synthetic_infos['root']
    version = _version(root)
    splits = create_splits_scenes()
    # Scenes renamed into mini_train / mini_val: nothing else is converted.
    names = [splits['mini_train'][0], splits['mini_val'][0]]
    db = _copy_tables(root, tmp_path / 'db', version, 'v1.0-mini',
                      edit=_renamed(names, drop_annotations=False))
    paths = create_nuscenes_infos(db, 'v1.0-mini', tmp_path / 'out', progress=False)
    assert sorted(paths) == ['train', 'val']
    num_scenes = min(len(names), len(json.loads(
        (root / version / 'scene.json').read_text())))
    for split, name in list(zip(('train', 'val'), names))[:num_scenes]:
        data = load_infos(paths[split])
        assert {i['scene_name'] for i in data['data_list']} == {name}
        assert data['metainfo']['version'] == 'v1.0-mini'
    # A scene of no split is skipped with a warning.
    db = _copy_tables(root, tmp_path / 'db2', version, 'v1.0-mini',
                      edit=_renamed([splits['mini_val'][0], 'scene-of-no-split'],
                                    drop_annotations=False))
    with pytest.warns(UserWarning, match='in none of the splits'):
        paths = create_nuscenes_infos(db, 'v1.0-mini', tmp_path / 'out2',
                                      progress=False)
    assert load_infos(paths['train'])['data_list'] == []
    # No scene in any split: a clear error, no file.
    db = _copy_tables(root, tmp_path / 'db3', version, 'v1.0-mini',
                      edit=_renamed(['scene-a', 'scene-b'], drop_annotations=False))
    with pytest.raises(ValueError, match='none of its .* scenes'):
        create_nuscenes_infos(db, 'v1.0-mini', tmp_path / 'out3', progress=False)
    _assert_empty(tmp_path / 'out3')


# -------------------------------------------------------------- load_infos
def test_load_infos_rejects_old_and_broken_files(synthetic_infos, tmp_path):
    v1 = tmp_path / 'v1.pkl'
    v1.write_bytes(pickle.dumps({'infos': [], 'metadata': {'version': 'v1.0'}}))
    with pytest.raises(ValueError, match='old mmdet3d v1.*iabev create-data'):
        load_infos(v1)
    no_list = tmp_path / 'no_list.pkl'
    no_list.write_bytes(pickle.dumps({'metainfo': {}}))
    with pytest.raises(KeyError, match='data_list'):
        load_infos(no_list)
    good = pickle.loads(Path(synthetic_infos['train']).read_bytes())
    del good['data_list'][0]['prev_idx']
    broken = tmp_path / 'broken.pkl'
    broken.write_bytes(pickle.dumps(good))
    with pytest.raises(KeyError, match=r"data_list\[0\].*prev_idx"):
        load_infos(broken)
    with pytest.raises(FileNotFoundError, match='missing.pkl'):
        load_infos(tmp_path / 'missing.pkl')


@pytest.mark.parametrize('table, referrer, field', [
    ('sample', 'sample_annotation|sample_data|scene', 'sample_token|first_sample_token'),
    ('ego_pose', 'sample_data', 'ego_pose_token'),
    ('calibrated_sensor', 'sample_data', 'calibrated_sensor_token'),
])
def test_a_dangling_reference_names_both_tables(synthetic_infos, tmp_path,
                                                table, referrer, field):
    """An emptied (or short) table: the devkit's KeyError named only a token;
    the error names the referring table file, the record and field, and the
    table file the token was expected in."""
    root = synthetic_infos['root']
    version = _version(root)

    def edit(name, rows):
        return [] if name == table else rows

    bad = _copy_tables(root, tmp_path / 'db', version, edit=edit)
    out = tmp_path / 'out'
    tables = re.escape(str(bad / version))
    with pytest.raises(ValueError, match=(
            rf'nuScenes table {tables}/({referrer})\.json: ({referrer}) record '
            rf"'\w+' has ({field}) '\w+', expected the token of a record of "
            rf'{tables}/{table}\.json \(which is empty\)')):
        create_nuscenes_infos(bad, version, out, progress=False)
    _assert_empty(out)
