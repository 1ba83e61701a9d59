"""The synthetic world is a real nuScenes database: checked with the
nuscenes-devkit (loading, boxes, points_in_box, box_velocity) and against the
world model it was rendered from."""
import json
from pathlib import Path

import cv2
import numpy as np
import pytest
from nuscenes.eval.detection.utils import category_to_detection_name
from nuscenes.nuscenes import NuScenes
from nuscenes.utils import splits
from nuscenes.utils.data_classes import Box, LidarPointCloud
from nuscenes.utils.geometry_utils import points_in_box, transform_matrix
from pyquaternion import Quaternion

from iabev_plugin.datasets.instance_files import decode_mask, load_instances2d
from iabev_plugin.datasets.synthetic import generator as gen
from iabev_plugin.datasets.synthetic.lidar import LABEL_CLUTTER, LABEL_GROUND
from iabev_plugin.structures.classes import CAMERA_NAMES, NUSCENES_CLASSES

TABLES = ('attribute', 'calibrated_sensor', 'category', 'ego_pose', 'instance', 'log', 'map',
          'sample', 'sample_annotation', 'sample_data', 'scene', 'sensor', 'visibility')


@pytest.fixture(scope='module')
def cfg(synthetic_root):
    """The generator parameters, as recorded in synthetic_world.json."""
    meta = json.loads((Path(synthetic_root) / 'synthetic_world.json').read_text())
    return dict(seed=meta['seed'], samples_per_scene=meta['samples_per_scene'],
                image_size=tuple(meta['image_size']), num_cams=meta['num_cams'],
                lidar_azimuth_bins=meta['lidar']['azimuth_bins'])


@pytest.fixture(scope='module')
def nusc(synthetic_root):
    return NuScenes(version='v1.0-trainval', dataroot=str(synthetic_root), verbose=False)


def _sensor2global(nusc, sd_token):
    sd = nusc.get('sample_data', sd_token)
    cs = nusc.get('calibrated_sensor', sd['calibrated_sensor_token'])
    pose = nusc.get('ego_pose', sd['ego_pose_token'])
    return (transform_matrix(pose['translation'], Quaternion(pose['rotation']))
            @ transform_matrix(cs['translation'], Quaternion(cs['rotation']))), cs, sd


def _lidar_global(nusc, sample):
    sd_token = sample['data']['LIDAR_TOP']
    pc = LidarPointCloud.from_file(nusc.get_sample_data_path(sd_token))
    m, _, _ = _sensor2global(nusc, sd_token)
    return pc.points, m[:3, :3] @ pc.points[:3] + m[:3, 3:4]


def _scene_index(nusc, sample):
    names = [s['name'] for s in nusc.scene]
    return names.index(nusc.get('scene', sample['scene_token'])['name'])


def test_layout_tables_and_devkit_counts(synthetic_root, nusc, cfg):
    root = Path(synthetic_root)
    for t in TABLES:
        assert (root / 'v1.0-trainval' / f'{t}.json').is_file(), t
    k = cfg['samples_per_scene']
    assert len(nusc.scene) == 2 and len(nusc.sample) == 2 * k
    assert len(nusc.sample_data) == 2 * k * 7 and len(nusc.ego_pose) == 2 * k * 7
    # Devkit split names: train scene first, then the val scene.
    assert nusc.scene[0]['name'] in splits.train and nusc.scene[1]['name'] in splits.val
    for scene in nusc.scene:
        tok, n, stamps = scene['first_sample_token'], 0, []
        while tok:
            s = nusc.get('sample', tok)
            assert set(s['data']) == set(CAMERA_NAMES) | {'LIDAR_TOP'}
            stamps.append(s['timestamp'])
            tok, n = s['next'], n + 1
        assert n == scene['nbr_samples'] == k and s['token'] == scene['last_sample_token']
        np.testing.assert_allclose(np.diff(stamps), 5e5, atol=1e4)   # 2 Hz, microseconds
    # Every instance's chain of annotations is contiguous and complete.
    for inst in nusc.instance:
        tok, chain = inst['first_annotation_token'], []
        while tok:
            chain.append(tok)
            tok = nusc.get('sample_annotation', tok)['next']
        assert len(chain) == inst['nbr_annotations'] and chain[-1] == inst['last_annotation_token']
    names = {category_to_detection_name(a['category_name']) for a in nusc.sample_annotation}
    assert set(NUSCENES_CLASSES) <= names
    for a in nusc.sample_annotation:
        assert len(a['attribute_tokens']) <= 1
        assert a['visibility_token'] in {'1', '2', '3', '4'}


def test_calibration_like_nuscenes(nusc, cfg):
    w = cfg['image_size'][1]
    by_channel = {}
    for cs in nusc.calibrated_sensor[:7]:
        by_channel[nusc.get('sensor', cs['sensor_token'])['channel']] = cs
    k_front = np.array(by_channel['CAM_FRONT']['camera_intrinsic'])
    np.testing.assert_allclose(k_front[0, 0], 1266.4 * w / 1600, rtol=1e-6)
    fov = {ch: np.degrees(2 * np.arctan(w / 2 / np.array(cs['camera_intrinsic'])[0, 0]))
           for ch, cs in by_channel.items() if ch.startswith('CAM')}
    assert all(55 < fov[c] < 70 for c in CAMERA_NAMES if c != 'CAM_BACK')
    assert fov['CAM_BACK'] > 85
    # Camera optical axis (z) points along its nominal yaw in the ego frame.
    for ch, yaw in (('CAM_FRONT', 0), ('CAM_FRONT_LEFT', 55), ('CAM_BACK', 180),
                    ('CAM_BACK_RIGHT', -110)):
        z = Quaternion(by_channel[ch]['rotation']).rotation_matrix[:, 2]
        assert np.degrees(np.arccos(z @ [np.cos(np.radians(yaw)), np.sin(np.radians(yaw)), 0])) < 2
    # LIDAR_TOP is turned by ~ -90 deg: its +x is the ego's right.
    x = Quaternion(by_channel['LIDAR_TOP']['rotation']).rotation_matrix[:, 0]
    assert x @ [0, -1, 0] > 0.99


def test_ego_moves_and_cameras_have_own_poses(nusc):
    s0, s1 = nusc.sample[0], nusc.sample[1]
    p0 = nusc.get('ego_pose', nusc.get('sample_data', s0['data']['LIDAR_TOP'])['ego_pose_token'])
    p1 = nusc.get('ego_pose', nusc.get('sample_data', s1['data']['LIDAR_TOP'])['ego_pose_token'])
    step = np.linalg.norm(np.subtract(p1['translation'], p0['translation']))
    assert 1.0 < step < 6.5            # 3..11 m/s ego speed at 2 Hz
    back = nusc.get('sample_data', s1['data']['CAM_BACK'])
    assert back['timestamp'] != s1['timestamp']      # triggered by the sweep


def test_lidar_ground_objects_and_num_lidar_pts(nusc, cfg):
    """Ground returns lie at z = 0 (global), object returns inside their own
    box (devkit ``points_in_box``), and ``num_lidar_pts`` is the devkit count."""
    checked_objects = 0
    for sample in nusc.sample:
        raw, pts = _lidar_global(nusc, sample)
        assert raw.shape[0] == 4          # devkit drops the ring column on load
        scan = np.fromfile(nusc.get_sample_data_path(sample['data']['LIDAR_TOP']),
                           np.float32).reshape(-1, 5)
        assert set(np.unique(scan[:, 4])) <= set(range(32))
        # The world model gives each return's label; rendering it again
        # must give exactly the file's points.
        si = _scene_index(nusc, sample)
        layout = gen.scene_layout(cfg['seed'], si, cfg['samples_per_scene'])
        lidar = gen.scene_rig(cfg['seed'], si, cfg['image_size'], cfg['num_cams'])[-1]
        k = [s['token'] for s in nusc.sample if s['scene_token'] == sample['scene_token']]
        k = k.index(sample['token'])
        t_us = int(gen.keyframe_times_us(cfg['seed'], si, cfg['samples_per_scene'])[k])
        sweep, _ = gen.lidar_scan_at(layout, lidar, t_us, cfg['seed'], si, k,
                                     bins=cfg['lidar_azimuth_bins'])
        np.testing.assert_array_equal(sweep.points, scan)
        ground = sweep.obj == LABEL_GROUND
        assert ground.mean() > 0.05     # a bus passing close by hides most of it
        np.testing.assert_allclose(pts[2, ground], 0.0, atol=0.06)
        assert np.abs(pts[2, ground]).mean() < 0.02
        assert np.all(np.linalg.norm(scan[:, :3], axis=1) <= 70.0 + 0.1)
        anns = {nusc.get('sample_annotation', a)['instance_token']: a for a in sample['anns']}
        for a_tok in sample['anns']:
            ann = nusc.get('sample_annotation', a_tok)
            box = nusc.get_box(a_tok)
            inside = points_in_box(box, pts)
            assert inside.sum() == ann['num_lidar_pts']
        for obj in np.unique(sweep.obj[sweep.obj >= 0]):
            inst = gen.make_token(cfg['seed'], si, 'instance', int(obj))
            box = nusc.get_box(anns[inst])
            mine = pts[:, sweep.obj == obj]
            # Range noise (1.5 cm) may push a return just out of its box.
            if mine.shape[1] >= 10:
                assert points_in_box(box, mine).mean() > 0.85
            loose = Box(box.center, box.wlh + 0.12, box.orientation)
            assert points_in_box(loose, mine).all()
            checked_objects += 1
        assert (sweep.obj == LABEL_CLUTTER).any()
    assert checked_objects > 20


def test_velocity_is_displacement_over_time(nusc, cfg):
    layouts = [gen.scene_layout(cfg['seed'], i, cfg['samples_per_scene']) for i in range(2)]
    n_moving = n_parked = 0
    for ann in nusc.sample_annotation:
        v = nusc.box_velocity(ann['token'])
        sample = nusc.get('sample', ann['sample_token'])
        si = _scene_index(nusc, sample)
        obj = [o for o in layouts[si].objects
               if gen.make_token(cfg['seed'], si, 'instance', o.index) == ann['instance_token']][0]
        if ann['prev'] or ann['next']:
            # (rtol: the devkit subtracts 1.5e9 s timestamps in float64)
            np.testing.assert_allclose(v[:2], obj.velocity, rtol=1e-5, atol=1e-6)
            np.testing.assert_allclose(v[2], 0.0, atol=1e-9)
        attrs = [nusc.get('attribute', t)['name'] for t in ann['attribute_tokens']]
        speed = np.hypot(*obj.velocity)
        if attrs in (['vehicle.parked'], ['vehicle.stopped'], ['pedestrian.standing'],
                     ['cycle.without_rider']):
            assert speed == 0.0
            n_parked += 1
        elif attrs in (['vehicle.moving'], ['pedestrian.moving']):
            assert speed > 0.3
            n_moving += 1
        # Heading of moving objects follows their velocity.
        if speed > 0:
            yaw = Quaternion(ann['rotation']).yaw_pitch_roll[0]
            assert np.cos(yaw - np.arctan2(obj.velocity[1], obj.velocity[0])) > 0.999
    assert n_moving > 5 and n_parked > 5


def _box_pixels(nusc, ann_tok, cam_sd_token, velocity):
    """Filled polygon of the projected box at the camera's trigger time."""
    sd = nusc.get('sample_data', cam_sd_token)
    sample = nusc.get('sample', sd['sample_token'])
    box = nusc.get_box(ann_tok)
    box.translate(np.r_[velocity, 0.0] * (sd['timestamp'] - sample['timestamp']) * 1e-6)
    m, cs, _ = _sensor2global(nusc, cam_sd_token)
    corners = np.linalg.inv(m) @ np.vstack([box.corners(), np.ones(8)])
    if (corners[2] < 0.2).any():
        return None
    uv = np.array(cs['camera_intrinsic']) @ corners[:3]
    uv = (uv[:2] / uv[2]).T
    mask = np.zeros((sd['height'], sd['width']), np.uint8)
    cv2.fillConvexPoly(mask, np.round(cv2.convexHull(uv.astype(np.float32))).astype(np.int32), 1)
    return cv2.dilate(mask, np.ones((3, 3), np.uint8)).astype(bool)


def test_boxes_project_where_the_objects_are(nusc, cfg):
    """Every visible pixel of an object (rendered again from the world model)
    lies inside its annotated box projected with the devkit calibration; the
    JPEG on disk is that rendering."""
    sample = nusc.sample[1]
    si = _scene_index(nusc, sample)
    layout = gen.scene_layout(cfg['seed'], si, cfg['samples_per_scene'])
    cams = gen.scene_rig(cfg['seed'], si, cfg['image_size'], cfg['num_cams'])[:-1]
    t_us = int(gen.keyframe_times_us(cfg['seed'], si, cfg['samples_per_scene'])[1])
    anns = {nusc.get('sample_annotation', a)['instance_token']: a for a in sample['anns']}
    checked = 0
    for ci, cam in enumerate(cams):
        out, _, _ = gen.camera_frame(layout, cam, t_us, cfg['image_size'], cfg['seed'], si, 1, ci)
        sd_tok = sample['data'][cam.channel]
        jpg = cv2.imread(nusc.get_sample_data_path(sd_tok)).astype(np.float32)
        assert np.abs(jpg - out.image).mean() < 4.0
        for obj in np.unique(out.instance[out.instance >= 0]):
            inst = gen.make_token(cfg['seed'], si, 'instance', int(obj))
            if inst not in anns:
                continue                  # beyond the annotation range
            poly = _box_pixels(nusc, anns[inst], sd_tok, layout.objects[obj].velocity)
            if poly is None:
                continue
            pix = out.instance == obj
            assert poly[pix].mean() > 0.99, (cam.channel, obj)
            checked += 1
    assert checked > 10


def test_segmentor_file(synthetic_root, nusc, cfg):
    images = load_instances2d(Path(synthetic_root) / 'instances2d' / 'segmentor.json')
    cam_files = {sd['filename'] for sd in nusc.sample_data if sd['fileformat'] == 'jpg'}
    assert set(images) == cam_files
    entries = [e for v in images.values() for e in v]
    assert len(entries) > 50
    for path, es in images.items():
        for e in es:
            m = decode_mask(e['segmentation'])
            assert m.shape == cfg['image_size'] and m.any()
            ys, xs = np.nonzero(m)
            assert e['bbox'] == [xs.min(), ys.min(), xs.max() + 1, ys.max() + 1]
            assert 0 < e['score'] < 1 and NUSCENES_CLASSES[e['label']] == e['category']


def test_determinism_and_seed(tmp_path):
    kw = dict(num_scenes=1, samples_per_scene=2, image_size=(48, 88), progress=False,
              lidar_azimuth_bins=180, num_cams=2)
    a = gen.make_synthetic_world(tmp_path / 'a', seed=5, **kw)
    b = gen.make_synthetic_world(tmp_path / 'b', seed=5, **kw)
    c = gen.make_synthetic_world(tmp_path / 'c', seed=6, **kw)
    files = sorted(p.relative_to(a) for p in a.rglob('*') if p.is_file())
    assert files == sorted(p.relative_to(b) for p in b.rglob('*') if p.is_file())
    for f in files:
        assert (a / f).read_bytes() == (b / f).read_bytes(), f
    assert (a / 'v1.0-trainval/sample.json').read_bytes() != \
        (c / 'v1.0-trainval/sample.json').read_bytes()


def test_output_folder_rules(tmp_path, monkeypatch):
    kw = dict(num_scenes=1, samples_per_scene=1, image_size=(32, 64), progress=False,
              lidar_azimuth_bins=90, num_cams=1)
    out = tmp_path / 'w'
    out.mkdir()
    (out / 'junk.txt').write_text('x')
    with pytest.raises(ValueError, match='overwrite'):
        gen.make_synthetic_world(out, **kw)
    # --overwrite replaces only a world this generator wrote: a folder of
    # the user's files is refused and left as it is
    with pytest.raises(ValueError, match='not a synthetic world'):
        gen.make_synthetic_world(out, overwrite=True, **kw)
    assert sorted(p.name for p in out.iterdir()) == ['junk.txt']
    (out / 'junk.txt').unlink()
    gen.make_synthetic_world(out, **kw)
    assert gen.is_synthetic_world(out)
    # an info file the user wrote is kept (refused); one that create-data
    # wrote into the world (registered in its manifest) is the world's
    (out / 'nuscenes_infos_train.pkl').write_bytes(b'infos of this world')
    with pytest.raises(ValueError, match=r'did not write: nuscenes_infos_train'
                       r'\.pkl; nothing was deleted'):
        gen.make_synthetic_world(out, overwrite=True, seed=1, **kw)
    gen.register_derived_files(out, [out / 'nuscenes_infos_train.pkl'])
    gen.make_synthetic_world(out, overwrite=True, seed=1, **kw)
    assert (out / 'v1.0-trainval/scene.json').is_file()
    assert not (out / 'nuscenes_infos_train.pkl').exists()
    (out / 'samples' / 'notes.txt').write_text('mine')
    with pytest.raises(ValueError, match=r'samples/notes\.txt; nothing was deleted'):
        gen.make_synthetic_world(out, overwrite=True, **kw)
    assert (out / 'samples' / 'notes.txt').read_text() == 'mine'
    (out / 'samples' / 'notes.txt').unlink()

    def boom(*a, **k):
        raise RuntimeError('disk full')
    monkeypatch.setattr(gen, '_write_map', boom)
    with pytest.raises(RuntimeError, match='disk full'):
        gen.make_synthetic_world(tmp_path / 'fresh', **kw)
    assert sorted(p.name for p in tmp_path.iterdir()) == ['w']   # nothing partial left
    with pytest.raises(ValueError, match='version'):
        gen.make_synthetic_world(tmp_path / 'x', version='v2', **kw)


def test_devkit_detection_eval_scores_the_val_split(synthetic_root, nusc, tmp_path):
    """DetectionEval(eval_set='val') loads the synthetic val scene's GT and
    gives a perfect score to the GT itself."""
    from nuscenes.eval.common.loaders import load_gt
    from nuscenes.eval.detection.config import config_factory
    from nuscenes.eval.detection.data_classes import DetectionBox
    from nuscenes.eval.detection.evaluate import DetectionEval
    gt = load_gt(nusc, 'val', DetectionBox)
    val_scene = [s for s in nusc.scene if s['name'] in splits.val][0]
    val_samples = [s['token'] for s in nusc.sample if s['scene_token'] == val_scene['token']]
    assert sorted(gt.sample_tokens) == sorted(val_samples)
    results = {tok: [dict(b.serialize(), detection_score=1.0) for b in gt[tok]]
               for tok in gt.sample_tokens}
    for boxes in results.values():
        for b in boxes:
            b['velocity'] = [0.0 if np.isnan(v) else v for v in b['velocity']]
    path = tmp_path / 'results.json'
    path.write_text(json.dumps({'meta': {'use_camera': True, 'use_lidar': False},
                                'results': results}))
    ev = DetectionEval(nusc, config_factory('detection_cvpr_2019'), str(path), eval_set='val',
                       output_dir=str(tmp_path), verbose=False)
    metrics, _ = ev.evaluate()
    aps = {c: metrics.get_label_ap(c, 2.0) for c in NUSCENES_CLASSES}
    present = {b.detection_name for tok in ev.gt_boxes.sample_tokens for b in ev.gt_boxes[tok]}
    assert len(present) >= 6
    for c in present:
        assert aps[c] > 0.99, (c, aps[c])
