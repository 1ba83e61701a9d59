"""``BEVDepthEgoFrame`` against BEVDepth's own frame, recomputed here from the
raw nuScenes records of the synthetic world (devkit tables, quaternions):
``sensor2keyego`` of ``bevdepth/datasets/nusc_det_dataset.py:425-475`` and
the GT boxes of ``get_gt`` (nusc_det_dataset.py:547-576, mean of the camera
ego poses).  Depth maps must not change (the projection stays exact)."""
import numpy as np
import pytest
from nuscenes.utils.data_classes import Box
from nuscenes.utils.geometry_utils import transform_matrix
from pyquaternion import Quaternion

from iabev_plugin.datasets import NuScenesTemporalDataset
from iabev_plugin.datasets.transforms.official_frame import (
    BEVDepthEgoFrame, mean_pose, quaternion_to_rotation, rotation_to_quaternion)

TEST_FINAL = (64, 128)
CLASSES = ('car', 'truck', 'construction_vehicle', 'bus', 'trailer',
           'barrier', 'motorcycle', 'bicycle', 'pedestrian', 'traffic_cone')
DETECTION = {
    'human.pedestrian.adult': 'pedestrian', 'human.pedestrian.child': 'pedestrian',
    'human.pedestrian.police_officer': 'pedestrian',
    'human.pedestrian.construction_worker': 'pedestrian',
    'vehicle.car': 'car', 'vehicle.motorcycle': 'motorcycle',
    'vehicle.bicycle': 'bicycle', 'vehicle.bus.bendy': 'bus',
    'vehicle.bus.rigid': 'bus', 'vehicle.truck': 'truck',
    'vehicle.construction': 'construction_vehicle', 'vehicle.trailer': 'trailer',
    'movable_object.barrier': 'barrier', 'movable_object.trafficcone': 'traffic_cone'}


@pytest.fixture(scope='module')
def devkit(synthetic_infos):
    from nuscenes.nuscenes import NuScenes
    return NuScenes('v1.0-trainval', str(synthetic_infos['root']), verbose=False)


def _pipeline(ego_frame: bool):
    steps = [dict(type='iabev.LoadMultiViewImages'),
             dict(type='iabev.LoadLidarPoints')]
    if ego_frame:
        steps.append(dict(type='iabev.BEVDepthEgoFrame'))
    return steps + [dict(type='iabev.ImageAug3D', final_dim=TEST_FINAL,
                         test_mode=True),
                    dict(type='iabev.BEVAug', test_mode=True),
                    dict(type='iabev.PointsToDepthMaps', min_depth=1.0)]


def _pose(record) -> np.ndarray:
    return transform_matrix(record['translation'], Quaternion(record['rotation']))


def official_sensor2keyego(devkit, key_sample, sweep_sample, cam):
    """camera ``cam`` of ``sweep_sample`` -> ego of the key sample's ``cam``
    image, by the quaternions (BEVDepth's chain)."""
    def records(sample):
        sd = devkit.get('sample_data', sample['data'][cam])
        return (devkit.get('calibrated_sensor', sd['calibrated_sensor_token']),
                devkit.get('ego_pose', sd['ego_pose_token']))
    sweep_cs, sweep_ep = records(sweep_sample)
    _, key_ep = records(key_sample)
    return np.linalg.inv(_pose(key_ep)) @ _pose(sweep_ep) @ _pose(sweep_cs)


def official_gt(devkit, sample):
    """instance token -> (x, y, z, l, w, h, yaw, vx, vy) in the mean camera ego frame."""
    eps = [devkit.get('ego_pose', devkit.get('sample_data', sample['data'][c])
                      ['ego_pose_token']) for c in CAMS]
    rot = np.mean([ep['rotation'] for ep in eps], 0)
    trans = np.mean([ep['translation'] for ep in eps], 0)
    out = {}
    for token in sample['anns']:
        ann = devkit.get('sample_annotation', token)
        if DETECTION.get(ann['category_name']) not in CLASSES or \
                ann['num_lidar_pts'] + ann['num_radar_pts'] <= 0:
            continue
        vel = devkit.box_velocity(token)
        box = Box(ann['translation'], ann['size'], Quaternion(ann['rotation']),
                  velocity=np.where(np.isfinite(vel), vel, 0.0))
        box.translate(-trans)
        box.rotate(Quaternion(rot).inverse)
        out[ann['instance_token']] = np.concatenate([
            box.center, np.array(box.wlh)[[1, 0, 2]],
            [box.orientation.yaw_pitch_roll[0]], box.velocity[:2]])
    return out, (rot, trans)


CAMS = ('CAM_FRONT', 'CAM_FRONT_RIGHT', 'CAM_FRONT_LEFT', 'CAM_BACK',
        'CAM_BACK_LEFT', 'CAM_BACK_RIGHT')


def test_quaternion_helpers_round_trip():
    rng = np.random.default_rng(0)
    for _ in range(20):
        q = Quaternion(rng.normal(size=4)).normalised
        rot = q.rotation_matrix
        np.testing.assert_allclose(quaternion_to_rotation(q.elements), rot, atol=1e-12)
        back = rotation_to_quaternion(rot)
        assert back[0] >= 0
        np.testing.assert_allclose(abs(back @ q.elements), 1.0, atol=1e-12)
    # the mean pose is BEVDepth's np.mean of the quaternions, normalised
    # (nuScenes stores the poses of a log with continuous signs; our matrices
    # lost the sign, so mean_pose aligns them with the first: across 180 deg)
    qs = [Quaternion(axis=[0, 0, 1], degrees=a) for a in (170.0, 178.0, 185.0)]
    poses = [transform_matrix([i, 2 * i, 0], q) for i, q in enumerate(qs)]
    ref = Quaternion(np.mean([q.elements for q in qs], 0)).normalised
    np.testing.assert_allclose(mean_pose(np.stack(poses))[:3, :3],
                               ref.rotation_matrix, atol=1e-12)
    np.testing.assert_allclose(mean_pose(np.stack(poses))[:3, 3], [1, 2, 0])


def test_sample_in_bevdepths_ego_frame(synthetic_infos, devkit):
    kwargs = dict(data_root=str(synthetic_infos['root']), test_mode=True)
    ours = NuScenesTemporalDataset(str(synthetic_infos['val']),
                                   pipeline=_pipeline(True), **kwargs)
    plain = NuScenesTemporalDataset(str(synthetic_infos['val']),
                                    pipeline=_pipeline(False), **kwargs)
    assert tuple(ours.cameras) == CAMS
    checked_boxes = 0
    for idx in (0, 2):
        out, ref_out = ours[idx], plain[idx]
        sample = devkit.get('sample', out['token'])
        prev = devkit.get('sample', out['prev']['token'])
        assert out['prev_is_self'] == (idx == 0)
        for n, cam in enumerate(CAMS):
            # frame T: cam2bev before bda is sensor2keyego (= the calibration)
            np.testing.assert_allclose(
                out['cam2lidar'][n],
                official_sensor2keyego(devkit, sample, sample, cam), atol=1e-9)
            # frame T-1: prev2cur @ cam2lidar(T-1) is its sensor2keyego
            np.testing.assert_allclose(
                out['prev2cur'] @ out['prev']['cam2lidar'][n],
                official_sensor2keyego(devkit, sample, prev, cam), atol=1e-6)
        # boxes in the mean camera ego frame, as BEVDepth's get_gt
        gt, (rot, trans) = official_gt(devkit, sample)
        got = dict(zip(out['gt_instance_tokens'], out['gt_bboxes_3d']))
        assert sorted(got) == sorted(gt)
        for token, box in gt.items():
            np.testing.assert_allclose(got[token][:6], box[:6], atol=1e-5)
            assert abs(np.angle(np.exp(1j * (got[token][6] - box[6])))) < 1e-5
            # (our infos keep 2D velocities in the ~0.1 deg tilted LiDAR frame)
            np.testing.assert_allclose(got[token][7:], box[7:], atol=1e-4)
            checked_boxes += 1
        # bev2lidar takes predictions back: lidar2global @ bev2lidar is the
        # mean ego pose BEVDepth's evaluator uses
        np.testing.assert_allclose(
            out['lidar2global'] @ out['bev2lidar'],
            transform_matrix(trans, Quaternion(rot)), atol=1e-6)
        # the projection stays exact: the same depth maps
        np.testing.assert_allclose(out['gt_depth'], ref_out['gt_depth'], atol=1e-4)
        assert (out['gt_depth'] > 0).sum() > 100
        # ... and the same pixels for the moved points
        pts_cam = (out['lidar2cam'][0] @ np.c_[out['points'][:, :3],
                                              np.ones(len(out['points']))].T)
        ref_cam = (ref_out['lidar2cam'][0] @ np.c_[ref_out['points'][:, :3],
                                                  np.ones(len(out['points']))].T)
        np.testing.assert_allclose(pts_cam, ref_cam, atol=1e-4)
    assert checked_boxes > 5


def test_ego_frame_must_come_before_the_augmentation(synthetic_infos):
    ds = NuScenesTemporalDataset(
        str(synthetic_infos['val']), data_root=str(synthetic_infos['root']),
        test_mode=True, pipeline=[dict(type='iabev.BEVAug', test_mode=True)])
    with pytest.raises(ValueError, match='before'):
        BEVDepthEgoFrame()(ds[0])
    ds = NuScenesTemporalDataset(
        str(synthetic_infos['val']), data_root=str(synthetic_infos['root']),
        test_mode=True, pipeline=[])
    item = ds[0]
    item.pop('cam2ego')
    with pytest.raises(KeyError, match='cam2ego'):
        BEVDepthEgoFrame()(item)
