"""NuScenesTemporalDataset and CBGSDataset.

Hand-made info files check the frame linking, filtering and errors; the
synthetic nuScenes DB (session fixtures) checks every matrix against the
nuScenes-devkit's own chain (pyquaternion poses + ``view_points``)."""
import pickle

import cv2
import numpy as np
import pytest
import torch
from pyquaternion import Quaternion

import iabev_plugin  # noqa: F401
from iabev_plugin.datasets import CBGSDataset, NuScenesTemporalDataset
from iabev_plugin.structures.classes import CAMERA_NAMES, NUSCENES_CLASSES

CATS = {c: i for i, c in enumerate(NUSCENES_CLASSES)}


# ---------------------------------------------------------------------------
# hand-made info files
# ---------------------------------------------------------------------------
def pose(q: Quaternion, t) -> np.ndarray:
    m = np.eye(4)
    m[:3, :3] = q.rotation_matrix
    m[:3, 3] = t
    return m


def make_info(i, scene, prev_idx, rng, instances, cams=CAMERA_NAMES,
              root=None):
    ego_q = Quaternion(axis=[0, 0, 1], angle=0.1 * i)
    ego = pose(ego_q, [10.0 + 2 * i, 5.0 - i, 0.1])
    lidar2ego = pose(Quaternion(axis=[0, 0, 1], angle=-np.pi / 2), [0.9, 0, 1.8])
    images = {}
    for n, cam in enumerate(cams):
        cam2ego = pose(Quaternion(axis=[0, 0, 1], angle=n) *
                       Quaternion(axis=[1, 0, 0], angle=-np.pi / 2),
                       [1.0, 0.1 * n, 1.5])
        # camera sampled 10 ms later than the LiDAR: its own ego pose
        ego_cam = pose(ego_q, [10.0 + 2 * i + 0.02, 5.0 - i, 0.1])
        rel = f'samples/{cam}/f{i}.png'
        if root is not None:
            (root / 'samples' / cam).mkdir(parents=True, exist_ok=True)
            cv2.imwrite(str(root / rel),
                        rng.integers(0, 255, (90, 160, 3), dtype=np.uint8))
        images[cam] = dict(
            img_path=rel, cam2img=[[80.0, 0, 79.5], [0, 80.0, 44.5], [0, 0, 1]],
            cam2ego=cam2ego.tolist(),
            lidar2cam=(np.linalg.inv(ego_cam @ cam2ego) @ ego
                       @ lidar2ego).tolist(),
            sample_data_token=f'sd{i}{cam}', timestamp=i * 0.5 + 0.01)
    lidar_path = f'samples/LIDAR_TOP/f{i}.pcd.bin'
    if root is not None:
        (root / 'samples' / 'LIDAR_TOP').mkdir(parents=True, exist_ok=True)
        pts = np.c_[rng.uniform(-30, 30, (2000, 3)), np.zeros((2000, 2))]
        pts.astype(np.float32).tofile(root / lidar_path)
    return dict(
        sample_idx=i, token=f'tok{i}', timestamp=i * 0.5,
        scene_token=scene, scene_name=f'scene-{scene}', prev_idx=prev_idx,
        prev_token=f'tok{prev_idx}' if prev_idx >= 0 else '',
        ego2global=ego.tolist(),
        lidar_points=dict(lidar_path=lidar_path, num_pts_feats=5,
                          lidar2ego=lidar2ego.tolist()),
        lidar_sweeps=[], images=images, instances=instances,
        cam_instances={c: [] for c in cams})


def inst(cat, valid=True, token='i', label=None, vel=(1.0, 2.0)):
    return dict(bbox_3d=[5.0, 1.0, 0.0, 4.0, 2.0, 1.5, 0.3],
                velocity=list(vel), bbox_label_3d=CATS[cat] if label is None
                else label, bbox_3d_isvalid=valid, num_lidar_pts=int(valid),
                num_radar_pts=0, attr_label=0, instance_token=token,
                ann_token='a', visibility=4)


def write_infos(path, data_list, **meta):
    metainfo = dict(dataset='nuscenes', version='v1.0-trainval',
                    info_version='1.1', categories=CATS,
                    box_convention='gravity_center')
    metainfo.update(meta)
    with open(path, 'wb') as f:
        pickle.dump(dict(metainfo=metainfo, data_list=data_list), f)
    return str(path)


@pytest.fixture
def hand_infos(tmp_path):
    """Scene A: frames 0-2; scene B: frames 3-4.  Frame 1 has only an
    invalid car and a non-detection object; frame 4 a pedestrian and a car."""
    rng = np.random.default_rng(0)
    data = [
        make_info(0, 'A', -1, rng, [inst('car', token='c0'),
                                    inst('truck', token='t0', vel=(np.nan,) * 2)],
                  root=tmp_path),
        make_info(1, 'A', 0, rng, [inst('car', valid=False), inst('car', label=-1)],
                  root=tmp_path),
        make_info(2, 'A', 1, rng, [inst('bus'), inst('pedestrian')],
                  root=tmp_path),
        make_info(3, 'B', -1, rng, [inst('barrier')], root=tmp_path),
        make_info(4, 'B', 3, rng, [inst('pedestrian'), inst('car')],
                  root=tmp_path),
    ]
    return write_infos(tmp_path / 'infos.pkl', data), tmp_path, data


def test_frames_are_linked_within_scenes(hand_infos):
    path, root, raw = hand_infos
    ds = NuScenesTemporalDataset(path, data_root=str(root),
                                 filter_empty_gt=False)
    assert len(ds) == 5
    for i in range(5):
        item = ds.get_data_info(i)
        prev_idx = raw[i]['prev_idx']
        assert item['prev_is_self'] == (prev_idx < 0)
        prev_k = prev_idx if prev_idx >= 0 else i
        assert item['prev']['token'] == raw[prev_k]['token']
        assert item['prev']['scene_token'] == item['scene_token']
        # a static global point: LiDAR(T-1) coords -> prev2cur -> LiDAR(T)
        x = np.array([3.0, -7.0, 1.2])
        to_lidar = {}
        for k in {i, prev_k}:
            ego = np.array(raw[k]['ego2global'])
            l2e = np.array(raw[k]['lidar_points']['lidar2ego'])
            q_e = Quaternion(matrix=ego[:3, :3])
            q_l = Quaternion(matrix=l2e[:3, :3])
            to_lidar[k] = q_l.inverse.rotate(
                q_e.inverse.rotate(x - ego[:3, 3]) - l2e[:3, 3])
        np.testing.assert_allclose(
            item['prev2cur'] @ np.append(to_lidar[prev_k], 1.0),
            np.append(to_lidar[i], 1.0), atol=1e-9)
        if prev_idx < 0:
            np.testing.assert_allclose(item['prev2cur'], np.eye(4), atol=1e-12)
            np.testing.assert_allclose(item['cur2prev_cam'],
                                       np.tile(np.eye(4), (6, 1, 1)), atol=1e-9)


def test_class_mapping_and_gt_filtering(hand_infos):
    path, root, _ = hand_infos
    ds = NuScenesTemporalDataset(path, data_root=str(root),
                                 metainfo=dict(classes=('pedestrian', 'car')))
    # frame 1: only an invalid car and a label -1 box -> empty -> dropped;
    # frame 3: only a barrier (not configured) -> dropped
    assert [ds.get_data_info(i)['token'] for i in range(len(ds))] == \
        ['tok0', 'tok2', 'tok4']
    assert ds.metainfo['classes'] == ('pedestrian', 'car')
    assert ds.get_data_info(0)['gt_labels_3d'].tolist() == [1]
    assert ds.get_data_info(1)['gt_labels_3d'].tolist() == [0]
    assert ds.get_data_info(2)['gt_labels_3d'].tolist() == [0, 1]
    # frame 2's previous frame (frame 1) is kept as its T-1 although filtered
    assert ds.get_data_info(1)['prev']['token'] == 'tok1'
    assert ds.get_cat_ids(2) == {0, 1}
    # unknown velocity -> 0, box columns (x, y, z, l, w, h, yaw, vx, vy)
    full = NuScenesTemporalDataset(path, data_root=str(root))
    np.testing.assert_allclose(full.get_data_info(0)['gt_bboxes_3d'],
                               [[5, 1, 0, 4, 2, 1.5, 0.3, 1, 2],
                                [5, 1, 0, 4, 2, 1.5, 0.3, 0, 0]])
    assert full.get_data_info(0)['gt_labels_3d'].tolist() == [0, 1]
    # test mode keeps empty frames; use_valid_flag=False keeps the invalid car
    test = NuScenesTemporalDataset(path, data_root=str(root), test_mode=True)
    assert len(test) == 5 and len(test.get_data_info(1)['gt_labels_3d']) == 0
    keep = NuScenesTemporalDataset(path, data_root=str(root),
                                   use_valid_flag=False, filter_empty_gt=False)
    assert keep.get_data_info(1)['gt_labels_3d'].tolist() == [0]


def test_bad_info_files(hand_infos, tmp_path):
    path, root, raw = hand_infos
    rng = np.random.default_rng(1)
    five = [make_info(0, 'A', -1, rng, [inst('car')], cams=CAMERA_NAMES[:5])]
    five_path = write_infos(tmp_path / 'infos5.pkl', five)
    with pytest.raises(ValueError, match='infos5.pkl') as err:
        NuScenesTemporalDataset(five_path)
    assert "['CAM_BACK_RIGHT']" in str(err.value)
    # a config asking for fewer cameras than the file has is fine
    ds = NuScenesTemporalDataset(path, data_root=str(root),
                                 cameras=CAMERA_NAMES[:2])
    assert ds.get_data_info(0)['cam2img'].shape == (2, 4, 4)
    old = tmp_path / 'v1.pkl'
    with open(old, 'wb') as f:
        pickle.dump(dict(infos=raw, metadata=dict(version='v1.0-trainval')), f)
    with pytest.raises(ValueError, match='v1'):
        NuScenesTemporalDataset(str(old))
    with pytest.raises(FileNotFoundError, match='missing.pkl'):
        NuScenesTemporalDataset(str(tmp_path / 'missing.pkl'))
    with pytest.raises(ValueError, match='wheelchair'):
        NuScenesTemporalDataset(path, metainfo=dict(classes=('car', 'wheelchair')))
    mixed = [dict(r) for r in raw]
    mixed[3] = dict(raw[3], prev_idx=2)        # scene B frame linked to A
    with pytest.raises(ValueError, match='another scene'):
        NuScenesTemporalDataset(write_infos(tmp_path / 'mixed.pkl', mixed))


def test_pipeline_through_dataset(hand_infos):
    path, root, _ = hand_infos
    pipeline = [dict(type='iabev.LoadMultiViewImages'),
                dict(type='iabev.LoadLidarPoints'),
                dict(type='iabev.ImageAug3D', final_dim=(48, 96),
                     test_mode=True),
                dict(type='iabev.BEVAug', test_mode=True),
                dict(type='iabev.PointsToDepthMaps'),
                dict(type='iabev.LoadInstances2D'),
                dict(type='iabev.PackTemporalInputs')]
    ds = NuScenesTemporalDataset(path, data_root=str(root), pipeline=pipeline,
                                 test_mode=True)
    out = ds[2]
    assert out['inputs']['imgs'].shape == (2, 6, 3, 48, 96)
    s = out['data_samples']
    assert s.metainfo['token'] == 'tok2' and s.metainfo['prev_token'] == 'tok1'
    assert s.metainfo['sample_idx'] == 2
    np.testing.assert_allclose(s.geometry['cur2prev_cam'],
                               ds.get_data_info(2)['cur2prev_cam'], atol=1e-5)


# ---------------------------------------------------------------------------
# CBGS
# ---------------------------------------------------------------------------
class _Labels:
    """A stand-in dataset: sample i has classes ``labels[i]``."""

    def __init__(self, labels, num_classes):
        self.labels = labels
        self.metainfo = dict(classes=tuple(range(num_classes)))

    def full_init(self):
        pass

    def get_cat_ids(self, idx):
        return set(self.labels[idx])

    def __len__(self):
        return len(self.labels)

    def __getitem__(self, idx):
        return idx


def test_cbgs_balances_classes():
    rng = np.random.default_rng(0)
    # class 0 in 90 % of samples, class 3 in 2 %, class 4 never
    labels = []
    for _ in range(500):
        s = set()
        if rng.random() < 0.9:
            s.add(0)
        if rng.random() < 0.3:
            s.add(1)
        if rng.random() < 0.1:
            s.add(2)
        if rng.random() < 0.02:
            s.add(3)
        labels.append(s)
    ds = CBGSDataset(_Labels(labels, 5), seed=3)
    per_class = ds.class_sample_indices()
    total = sum(len(v) for v in per_class.values())
    present = [c for c in range(5) if per_class[c]]
    assert present == [0, 1, 2, 3]
    per_draw = int(total / 4)
    assert len(ds) == 4 * per_draw
    # each class's draw is a block of per_draw indices all containing it
    for k, c in enumerate(present):
        block = ds.sample_indices[k * per_draw:(k + 1) * per_draw]
        assert all(c in labels[i] for i in block)
    # after resampling, the rare class is seen about as often as ~1/4 of draws
    counts = np.zeros(5)
    for i in ds.sample_indices:
        for c in labels[i]:
            counts[c] += 1
    assert counts[3] >= per_draw and counts[3] / len(ds) > 0.2
    assert ds.sample_indices == CBGSDataset(_Labels(labels, 5), seed=3).sample_indices
    assert ds.sample_indices != CBGSDataset(_Labels(labels, 5), seed=4).sample_indices
    assert ds[5] == ds.sample_indices[5]
    with pytest.raises(ValueError, match='no sample'):
        CBGSDataset(_Labels([set(), set()], 3))


def test_cbgs_on_dataset_config(hand_infos):
    path, root, _ = hand_infos
    ds = CBGSDataset(dict(type='iabev.NuScenesTemporalDataset', ann_file=path,
                          data_root=str(root)))
    # car 2x (frames 0, 4), truck 1, bus 1, pedestrian 2, barrier 1 -> 7 / 5
    assert len(ds) == 5 * int(7 / 5)
    assert ds.metainfo['classes'] == NUSCENES_CLASSES
    assert ds.get_data_info(0)['token'] in {'tok0', 'tok4'}


# ---------------------------------------------------------------------------
# the synthetic nuScenes DB vs the devkit
# ---------------------------------------------------------------------------
TEST_FINAL = (64, 128)       # not the rendered 96x176: a real resize + crop


@pytest.fixture(scope='module')
def devkit(synthetic_infos):
    from nuscenes.nuscenes import NuScenes
    return NuScenes('v1.0-trainval', str(synthetic_infos['root']),
                    verbose=False)


def _devkit_to_sensor(nusc, sd_token, pts_global):
    """Global (P, 3) -> sensor frame of a sample_data, by its quaternions."""
    sd = nusc.get('sample_data', sd_token)
    cs = nusc.get('calibrated_sensor', sd['calibrated_sensor_token'])
    ep = nusc.get('ego_pose', sd['ego_pose_token'])
    p = pts_global.T - np.array(ep['translation'])[:, None]
    p = Quaternion(ep['rotation']).inverse.rotation_matrix @ p
    p = p - np.array(cs['translation'])[:, None]
    return (Quaternion(cs['rotation']).inverse.rotation_matrix @ p).T, cs


def _global_points(nusc, sample, rng):
    corners = [nusc.get_box(a).corners().T for a in sample['anns']]
    return np.concatenate(corners + [rng.uniform([-60, -60, -2], [60, 60, 4],
                                                 (200, 3)) +
                                     np.array(nusc.get('ego_pose', nusc.get(
                                         'sample_data', sample['data']['LIDAR_TOP'])
                                         ['ego_pose_token'])['translation'])])


def test_matrices_match_devkit_chain(synthetic_infos, devkit):
    from nuscenes.utils.geometry_utils import view_points

    from iabev_plugin.structures.geometry import points_to_image
    pipeline = [dict(type='iabev.LoadMultiViewImages'),
                dict(type='iabev.ImageAug3D', final_dim=TEST_FINAL,
                     test_mode=True),
                dict(type='iabev.BEVAug', test_mode=True),
                dict(type='iabev.PackTemporalInputs')]
    ds = NuScenesTemporalDataset(str(synthetic_infos['val']),
                                 data_root=str(synthetic_infos['root']),
                                 pipeline=pipeline, test_mode=True)
    from iabev_plugin.datasets.transforms import ImageAug3D
    ida = ImageAug3D(final_dim=TEST_FINAL, test_mode=True)
    aug = ida.params_to_matrix(ida.sample_params(96, 176), 96, 176)
    rng = np.random.default_rng(0)
    checked = 0
    for idx in range(len(ds)):
        item = ds.get_data_info(idx)
        packed = ds[idx]['data_samples'].geometry
        sample = devkit.get('sample', item['token'])
        assert (sample['prev'] or item['token']) == item['prev']['token']
        prev_sample = devkit.get('sample', item['prev']['token'])
        x = _global_points(devkit, sample, rng)
        lidar_t, _ = _devkit_to_sensor(devkit, sample['data']['LIDAR_TOP'], x)
        lidar_p, _ = _devkit_to_sensor(devkit, prev_sample['data']['LIDAR_TOP'], x)
        np.testing.assert_allclose(
            lidar_t, lidar_p @ item['prev2cur'][:3, :3].T + item['prev2cur'][:3, 3],
            atol=1e-6)
        for n, cam in enumerate(ds.cameras):
            cam_t, cs = _devkit_to_sensor(devkit, sample['data'][cam], x)
            cam_p, cs_p = _devkit_to_sensor(devkit, prev_sample['data'][cam], x)
            front = (cam_t[:, 2] > 1.0) & (cam_p[:, 2] > 1.0)
            ref_t = view_points(cam_t[front].T, np.array(cs['camera_intrinsic']),
                                normalize=True)[:2].T
            ref_p = view_points(cam_p[front].T, np.array(cs_p['camera_intrinsic']),
                                normalize=True)[:2].T
            # LiDAR(T) -> pixel of camera n at T, and at T-1 through prev2cur
            ours_t = points_to_image(lidar_t[front], item['lidar2cam'][n],
                                     item['cam2img'][n])
            ours_p = points_to_image(
                lidar_t[front], item['prev']['lidar2cam'][n]
                @ np.linalg.inv(item['prev2cur']), item['prev']['cam2img'][n])
            np.testing.assert_allclose(ours_t[:, :2], ref_t, atol=1e-4)
            np.testing.assert_allclose(ours_p[:, :2], ref_p, atol=1e-4)
            np.testing.assert_allclose(ours_t[:, 2], cam_t[front, 2], atol=1e-6)
            # cur2prev_cam: a static point seen by camera n at T goes to where
            # camera n sees it at T-1
            c2p = item['cur2prev_cam'][n]
            np.testing.assert_allclose(cam_t @ c2p[:3, :3].T + c2p[:3, 3],
                                       cam_p, atol=1e-6)
            # the packed float32 bundle, with the documented formula
            lidar2cam = (torch.linalg.inv(packed['cam2lidar'][0, n].double())
                         @ torch.linalg.inv(packed['bda'].double()))
            q = points_to_image(torch.as_tensor(lidar_t[front]), lidar2cam,
                                packed['cam2img'][0, n].double(),
                                packed['img_aug'][0, n].double()).numpy()
            expect = ref_t @ aug[:2, :2].T + aug[:2, 3]
            np.testing.assert_allclose(q[:, :2], expect, atol=2e-2)
            checked += front.sum()
    assert checked > 1000


def test_gt_boxes_match_devkit(synthetic_infos, devkit):
    """Boxes in LiDAR(T), filtered like the devkit: no-point boxes and
    non-detection categories dropped, the configured class order used."""
    from nuscenes.eval.detection.utils import category_to_detection_name
    classes = ('pedestrian', 'car', 'barrier', 'truck')
    ds = NuScenesTemporalDataset(str(synthetic_infos['train']),
                                 data_root=str(synthetic_infos['root']),
                                 metainfo=dict(classes=classes))
    total = 0
    for idx in range(len(ds)):
        item = ds.get_data_info(idx)
        sample = devkit.get('sample', item['token'])
        lidar_sd = sample['data']['LIDAR_TOP']
        _, boxes, _ = devkit.get_sample_data(lidar_sd)      # LiDAR frame
        sd = devkit.get('sample_data', lidar_sd)
        cs = devkit.get('calibrated_sensor', sd['calibrated_sensor_token'])
        ep = devkit.get('ego_pose', sd['ego_pose_token'])
        to_lidar = (Quaternion(cs['rotation']).inverse
                    * Quaternion(ep['rotation']).inverse).rotation_matrix
        ref = []
        for box in boxes:
            ann = devkit.get('sample_annotation', box.token)
            name = category_to_detection_name(ann['category_name'])
            if name not in classes or \
                    ann['num_lidar_pts'] + ann['num_radar_pts'] == 0:
                continue
            vel = to_lidar @ devkit.box_velocity(box.token)
            vel = np.where(np.isfinite(vel), vel, 0.0)
            ref.append((ann['instance_token'], classes.index(name),
                        [*box.center, box.wlh[1], box.wlh[0], box.wlh[2],
                         box.orientation.yaw_pitch_roll[0], vel[0], vel[1]]))
        ours = {t: (lab, b) for t, lab, b in zip(
            item['gt_instance_tokens'], item['gt_labels_3d'],
            item['gt_bboxes_3d'])}
        assert sorted(ours) == sorted(r[0] for r in ref)
        for token, label, box in ref:
            assert ours[token][0] == label
            got = ours[token][1]
            np.testing.assert_allclose(got[:6], box[:6], atol=1e-6)
            # (the LiDAR is tilted by ~0.1 deg: yaw conventions differ by ~1e-6)
            assert abs(np.angle(np.exp(1j * (got[6] - box[6])))) < 1e-5
            np.testing.assert_allclose(got[7:], box[7:], atol=1e-6)
        total += len(ref)
    assert total > 20


def test_depth_maps_match_devkit_projection(synthetic_infos, devkit):
    """gt_depth vs the devkit's map_pointcloud_to_image (LiDAR -> ego(t_lidar)
    -> global -> ego(t_cam) -> camera), z-buffered, after the image aug."""
    pipeline = [dict(type='iabev.LoadMultiViewImages'),
                dict(type='iabev.LoadLidarPoints'),
                dict(type='iabev.ImageAug3D', final_dim=TEST_FINAL,
                     test_mode=True),
                dict(type='iabev.BEVAug', test_mode=True),
                dict(type='iabev.PointsToDepthMaps', min_depth=1.0)]
    ds = NuScenesTemporalDataset(str(synthetic_infos['val']),
                                 data_root=str(synthetic_infos['root']),
                                 pipeline=pipeline, test_mode=True)
    out = ds[1]
    sample = devkit.get('sample', out['token'])
    h, w = TEST_FINAL
    compared = 0
    for n, cam in enumerate(ds.cameras):
        uv, depth, im = devkit.explorer.map_pointcloud_to_image(
            sample['data']['LIDAR_TOP'], sample['data'][cam], min_dist=1.0)
        a = out['img_aug'][n]
        aug = uv[:2].T @ a[:2, :2].T + a[:2, 3]
        ref = np.zeros((h, w))
        for (u, v), d in zip(aug, depth):
            col, row = int(np.floor(u + 0.5)), int(np.floor(v + 0.5))
            if 0 <= col < w and 0 <= row < h and (ref[row, col] == 0
                                                   or d < ref[row, col]):
                ref[row, col] = d
        # the devkit drops points within 1 px of the raw border: compare the
        # augmented pixels whose raw pre-image is at least 2 px inside
        v, u = np.mgrid[:h, :w]
        inv = np.linalg.inv(a)
        raw = np.stack([u.ravel(), v.ravel()], 1) @ inv[:2, :2].T + inv[:2, 3]
        inner = ((raw[:, 0] > 2) & (raw[:, 0] < im.size[0] - 3)
                 & (raw[:, 1] > 2) & (raw[:, 1] < im.size[1] - 3)).reshape(h, w)
        # the devkit works in float32 (~1e-3 px for points 2 m away): a point
        # within 1e-2 px of a pixel edge may round to either neighbour, leave
        # those pixels out
        edge = np.abs((aug + 0.5) % 1.0 - 0.5) > 0.5 - 1e-2
        for (u, v), e in zip(aug, edge):
            for du in ((-1, 0, 1) if e[0] else (0,)):
                for dv in ((-1, 0, 1) if e[1] else (0,)):
                    col, row = int(np.floor(u + 0.5)) + du, \
                        int(np.floor(v + 0.5)) + dv
                    if (e.any() and 0 <= col < w and 0 <= row < h):
                        inner[row, col] = False
        got = out['gt_depth'][n]
        np.testing.assert_allclose(got[inner], ref[inner], atol=1e-3)
        compared += (ref[inner] > 0).sum()
    assert compared > 500


def test_segmentor_instances_on_synthetic_world(synthetic_infos):
    """The simulated segmentor's instances get their GT box by 2D IoU."""
    pipeline = [dict(type='iabev.LoadMultiViewImages'),
                dict(type='iabev.ImageAug3D', final_dim=(96, 176),
                     test_mode=True),
                dict(type='iabev.LoadInstances2D', source='segmentor',
                     file='instances2d/segmentor.json',
                     data_root=str(synthetic_infos['root'])),
                dict(type='iabev.PackTemporalInputs')]
    ds = NuScenesTemporalDataset(str(synthetic_infos['val']),
                                 data_root=str(synthetic_infos['root']),
                                 pipeline=pipeline, test_mode=True)
    inst = ds[2]['data_samples'].instances_2d
    gt = ds[2]['data_samples'].gt_instances_3d
    cur = inst.frame_index == 0
    matched = cur & (inst.gt_index >= 0)
    assert matched.sum() >= 0.5 * cur.sum() > 0
    agree = (inst.labels[matched] == gt.labels_3d[inst.gt_index[matched]])
    assert agree.float().mean() > 0.8
    # every score is loaded (the InstanceParser filters), low ones too
    assert ((inst.scores > 0) & (inst.scores <= 1)).all()
    assert (inst.scores < 0.3).any()


def test_infos_of_a_rerendered_world_are_refused(tmp_path):
    """Same seed, another image size: the tokens match, the intrinsics do
    not; the infos' calibration fingerprint tells them apart."""
    from iabev_plugin.datasets.converters import create_nuscenes_infos
    from iabev_plugin.datasets.synthetic import make_synthetic_world
    kw = dict(num_scenes=1, num_val_scenes=0, samples_per_scene=1, num_cams=6,
              seed=2, progress=False, lidar_azimuth_bins=90)
    world = make_synthetic_world(tmp_path / 'w', image_size=(32, 64), **kw)
    paths = create_nuscenes_infos(world, 'v1.0-trainval', tmp_path / 'infos',
                                  progress=False)

    def dataset():
        return NuScenesTemporalDataset(ann_file=str(paths['train']),
                                       data_root=str(world),
                                       cameras=('CAM_FRONT',), pipeline=[])
    assert len(dataset()) == 1
    make_synthetic_world(world, image_size=(48, 96), overwrite=True, **kw)
    with pytest.raises(ValueError, match=r'nuscenes_infos_train\.pkl was made '
                       r'from another database than .*/w/v1\.0-trainval'):
        dataset()
