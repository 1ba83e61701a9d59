"""NuScenesDetectionMetric and ``iabev evaluate`` on an info file built from
devkit boxes, against the nuscenes-devkit on the original global boxes.

The info file is written from the global boxes with pyquaternion / devkit
``Box`` operations (independent of the metric's own frame code); the metric
gets LiDAR-frame predictions and must give back the same global boxes in its
results JSON and the devkit's numbers."""
import argparse
import json
import pickle

import numpy as np
import pytest
import torch
from mmengine.evaluator import Evaluator
from mmengine.structures import BaseDataElement, InstanceData
from nuscenes.eval.common.config import config_factory
from nuscenes.eval.common.data_classes import EvalBoxes
from nuscenes.eval.detection.data_classes import DetectionBox
from nuscenes.utils.data_classes import Box
from pyquaternion import Quaternion

from iabev_plugin.commands import evaluate as evaluate_cmd
from iabev_plugin.datasets.converters.infos import INFO_VERSION
from iabev_plugin.datasets.converters.nuscenes_converter import \
    ATTRIBUTE_NAMES as INFO_ATTRIBUTES
from iabev_plugin.evaluation.nuscenes_eval import TP_METRICS
from iabev_plugin.registry import METRICS
from iabev_plugin.structures.classes import CATEGORY_TO_CLASS, NUSCENES_CLASSES
from nuscenes_fakes import (assert_summaries_agree, devkit_evaluate,
                            random_scene)

EXACT = 1e-9
CLASS_TO_CATEGORY = {c: k for k, c in reversed(CATEGORY_TO_CLASS.items())}
LIDAR2EGO_ROT = Quaternion(axis=[0, 0, 1], angle=np.pi / 2 + 0.01)
LIDAR2EGO_T = np.array([0.94, 0.01, 1.84])


def _matrix(q: Quaternion, t) -> list:
    m = np.eye(4)
    m[:3, :3] = q.rotation_matrix
    m[:3, 3] = t
    return m.tolist()


def _to_lidar(box: DetectionBox, ego_q: Quaternion, ego_t) -> np.ndarray:
    """(9,) LiDAR-frame box of a global DetectionBox via devkit Box ops."""
    b = Box(box.translation, box.size, Quaternion(box.rotation),
            velocity=(*box.velocity, 0.0))
    b.translate(-np.asarray(ego_t))
    b.rotate(ego_q.inverse)
    b.translate(-LIDAR2EGO_T)
    b.rotate(LIDAR2EGO_ROT.inverse)
    heading = b.orientation.rotation_matrix[:, 0]
    w, l, h = b.wlh
    return np.array([*b.center, l, w, h, np.arctan2(heading[1], heading[0]),
                     *b.velocity[:2]])


def build_infos(nusc, gt: EvalBoxes, tokens) -> dict:
    """Our info layout (with ``category_name`` on instances) of the scene."""
    data_list = []
    for i, token in enumerate(tokens):
        pose = nusc.get('ego_pose', f'ep-{token}')
        ego_q, ego_t = Quaternion(pose['rotation']), pose['translation']
        instances = []
        for box in gt[token]:
            arr = _to_lidar(box, ego_q, ego_t)
            instances.append({
                'bbox_3d': arr[:7].tolist(), 'velocity': arr[7:].tolist(),
                'bbox_label_3d': NUSCENES_CLASSES.index(box.detection_name),
                'bbox_3d_isvalid': box.num_pts > 0,
                'num_lidar_pts': box.num_pts, 'num_radar_pts': 0,
                'attr_label': INFO_ATTRIBUTES.index(box.attribute_name or
                                                    'None'),
                'instance_token': f'inst-{token}-{len(instances)}',
                'ann_token': f'ann-{token}-{len(instances)}',
                'visibility': 4,
                'category_name': CLASS_TO_CATEGORY[box.detection_name]})
        for ann_tok in nusc.get('sample', token)['anns']:     # bicycle racks
            ann = nusc.get('sample_annotation', ann_tok)
            rack = DetectionBox(sample_token=token,
                                translation=ann['translation'],
                                size=ann['size'], rotation=ann['rotation'])
            arr = _to_lidar(rack, ego_q, ego_t)
            instances.append({
                'bbox_3d': arr[:7].tolist(), 'velocity': [np.nan, np.nan],
                'bbox_label_3d': -1, 'bbox_3d_isvalid': True,
                'num_lidar_pts': 5, 'num_radar_pts': 0,
                'attr_label': INFO_ATTRIBUTES.index('None'),
                'instance_token': ann_tok, 'ann_token': ann_tok,
                'visibility': 4, 'category_name': ann['category_name']})
        data_list.append({
            'sample_idx': i, 'token': token, 'timestamp': float(i),
            'scene_token': 'scene', 'scene_name': 'scene-0001',
            'prev_idx': -1, 'prev_token': '',
            'ego2global': _matrix(ego_q, ego_t),
            'lidar_points': {'lidar_path': f'samples/LIDAR_TOP/{i}.bin',
                             'num_pts_feats': 5,
                             'lidar2ego': _matrix(LIDAR2EGO_ROT,
                                                  LIDAR2EGO_T)},
            'lidar_sweeps': [], 'images': {}, 'instances': instances,
            'cam_instances': {}})
    return {'metainfo': {
        'dataset': 'nuscenes', 'version': 'v1.0-trainval',
        'info_version': INFO_VERSION,
        'categories': {c: i for i, c in enumerate(NUSCENES_CLASSES)},
        'box_convention': 'gravity_center'}, 'data_list': data_list}


def data_samples(nusc, pred: EvalBoxes, tokens, as_elements=False):
    out = []
    for i, token in enumerate(tokens):
        pose = nusc.get('ego_pose', f'ep-{token}')
        boxes = [_to_lidar(b, Quaternion(pose['rotation']),
                           pose['translation']) for b in pred[token]]
        inst = {'bboxes_3d': torch.tensor(np.reshape(boxes, (-1, 9))),
                'scores_3d': torch.tensor([b.detection_score
                                           for b in pred[token]]),
                'labels_3d': torch.tensor([NUSCENES_CLASSES.index(
                    b.detection_name) for b in pred[token]], dtype=torch.long)}
        if as_elements:
            out.append(BaseDataElement(
                metainfo={'token': token, 'sample_idx': i},
                pred_instances_3d=InstanceData(**inst)))
        else:
            out.append({'token': token, 'sample_idx': i,
                        'pred_instances_3d': inst})
    return out


def expected_attribute(name, velocity):
    """mmdet3d's rule, restated."""
    moving = np.hypot(*velocity) > 0.2
    vehicles = ('car', 'construction_vehicle', 'bus', 'truck', 'trailer')
    if moving and name in vehicles:
        return 'vehicle.moving'
    if moving and name in ('bicycle', 'motorcycle'):
        return 'cycle.with_rider'
    if not moving and name == 'pedestrian':
        return 'pedestrian.standing'
    if not moving and name == 'bus':
        return 'vehicle.stopped'
    return {'car': 'vehicle.parked', 'pedestrian': 'pedestrian.moving',
            'trailer': 'vehicle.parked', 'truck': 'vehicle.parked',
            'bus': 'vehicle.moving', 'motorcycle': 'cycle.without_rider',
            'construction_vehicle': 'vehicle.parked',
            'bicycle': 'cycle.without_rider', 'barrier': '',
            'traffic_cone': ''}[name]


@pytest.fixture(scope='module')
def scene(tmp_path_factory):
    nusc, gt, pred, tokens = random_scene(3, n_samples=20)
    tokens = tokens + ['s3-empty']           # a sample without any box
    nusc.add_sample('s3-empty', (5.0, 5.0, 0.0), (1.0, 0.0, 0.0, 0.0))
    gt.add_boxes('s3-empty', [])
    pred.add_boxes('s3-empty', [])
    root = tmp_path_factory.mktemp('nusc_metric')
    infos_path = root / 'infos_val.pkl'
    with open(infos_path, 'wb') as f:
        pickle.dump(build_infos(nusc, gt, tokens), f)
    return nusc, gt, pred, tokens, infos_path, root


def run_metric(scene, backend_dir, as_elements):
    nusc, gt, pred, tokens, infos_path, _ = scene
    metric = METRICS.build(dict(type='iabev.NuScenesDetectionMetric',
                                ann_file=str(infos_path),
                                jsonfile_prefix=str(backend_dir)))
    samples = data_samples(nusc, pred, tokens, as_elements)
    if as_elements:
        evaluator = Evaluator(metric)
        evaluator.process(samples[:7])
        evaluator.process(samples[7:])
        return evaluator.evaluate(len(samples))
    metric.process(None, samples)
    return metric.compute_metrics(metric.results)


def test_results_json_is_global_and_official(scene):
    nusc, gt, pred, tokens, _, root = scene
    run_metric(scene, root / 'json', as_elements=False)
    with open(root / 'json' / 'results_nusc.json') as f:
        data = json.load(f)
    assert data['meta']['use_camera'] is True
    assert list(data['results']) == tokens
    assert data['results']['s3-empty'] == []
    for token in tokens:
        ours = data['results'][token]
        ref = sorted(pred[token], key=lambda b: -b.detection_score)
        assert len(ours) == len(ref)
        for o, r in zip(ours, ref):
            assert o['sample_token'] == token
            assert o['detection_name'] == r.detection_name
            assert o['detection_score'] == pytest.approx(r.detection_score)
            np.testing.assert_allclose(o['translation'], r.translation,
                                       atol=1e-9)
            np.testing.assert_allclose(o['size'], r.size, atol=1e-9)
            np.testing.assert_allclose(o['velocity'], r.velocity, atol=1e-9)
            dyaw = Quaternion(o['rotation']).yaw_pitch_roll[0] - \
                Quaternion(r.rotation).yaw_pitch_roll[0]
            assert abs(np.arctan2(np.sin(dyaw), np.cos(dyaw))) < 1e-9
            assert np.linalg.norm(o['rotation']) == pytest.approx(1.0)
            assert o['attribute_name'] == expected_attribute(
                o['detection_name'], o['velocity'])
    # Nothing but the final files is left behind.
    assert sorted(p.name for p in (root / 'json').iterdir()) == [
        'metrics_details.json', 'metrics_summary.json', 'results_nusc.json']


@pytest.mark.parametrize('as_elements', [False, True])
def test_metric_matches_devkit(scene, as_elements):
    nusc, gt, pred, tokens, _, root = scene
    out_dir = root / f'metric_{as_elements}'
    flat = run_metric(scene, out_dir, as_elements)
    # Reference: the devkit on the original global GT and on the predictions
    # as the devkit loads them from our file (their order and attributes).
    with open(out_dir / 'results_nusc.json') as f:
        loaded = EvalBoxes.deserialize(json.load(f)['results'], DetectionBox)
    ref, _ = devkit_evaluate(nusc, gt, loaded)
    prefix = 'NuScenes/' if as_elements else ''
    assert flat[f'{prefix}mAP'] == pytest.approx(ref['mean_ap'], abs=EXACT)
    assert flat[f'{prefix}NDS'] == pytest.approx(ref['nd_score'], abs=EXACT)
    names = {'trans_err': 'mATE', 'scale_err': 'mASE', 'orient_err': 'mAOE',
             'vel_err': 'mAVE', 'attr_err': 'mAAE'}
    for m in TP_METRICS:
        assert flat[f'{prefix}{names[m]}'] == pytest.approx(
            ref['tp_errors'][m], abs=EXACT)
    for c, ap in ref['mean_dist_aps'].items():
        assert flat[f'{prefix}{c}_AP'] == pytest.approx(ap, abs=EXACT)
        assert flat[f'{prefix}{c}_AP_dist_0.5'] == pytest.approx(
            ref['label_aps'][c][0.5], abs=EXACT)
    assert np.isnan(flat[f'{prefix}traffic_cone_AOE'])
    # The written summary is the devkit's layout with the same numbers.
    with open(out_dir / 'metrics_summary.json') as f:
        summary = json.load(f)
    assert set(summary) == set(ref) | {'meta'}
    ref_json = json.loads(json.dumps(ref))       # float keys -> strings
    assert_summaries_agree(ref_json, summary, EXACT)
    assert summary['cfg'] == config_factory('detection_cvpr_2019').serialize()


def _cli(argv):
    parser = argparse.ArgumentParser()
    sub = parser.add_subparsers()
    evaluate_cmd.add_parser(sub)
    args = parser.parse_args(['evaluate', *argv])
    return args.func(args)


def test_cli_evaluate(scene, capsys):
    nusc, gt, pred, tokens, infos_path, root = scene
    results = root / 'ext_results.json'
    serial = pred.serialize()
    results.write_text(json.dumps({'meta': {'use_camera': True},
                                   'results': serial}))
    out = root / 'cli_out'
    assert _cli([str(results), '--infos', str(infos_path),
                 '--out', str(out)]) == 0
    printed = capsys.readouterr().out
    assert 'NDS:' in printed and 'Per-class results:' in printed
    summary = json.loads((out / 'metrics_summary.json').read_text())
    ref, _ = devkit_evaluate(nusc, gt, pred)
    assert_summaries_agree(json.loads(json.dumps(ref)), summary, EXACT)
    assert summary['meta'] == {'use_camera': True}
    details = json.loads((out / 'metrics_details.json').read_text())
    assert set(details) == {f'{c}:{th}' for c in ref['label_aps']
                            for th in (0.5, 1.0, 2.0, 4.0)}


def test_cli_evaluate_rejects_bad_tokens(scene):
    nusc, gt, pred, tokens, infos_path, root = scene
    serial = pred.serialize()
    unknown = dict(serial, **{'not-a-sample': []})
    missing = {t: v for t, v in serial.items() if t != tokens[0]}
    for name, content, match in (('unknown', unknown, 'not in the GT'),
                                 ('missing', missing, 'no entry for 1')):
        path = root / f'{name}.json'
        path.write_text(json.dumps({'meta': {}, 'results': content}))
        with pytest.raises(KeyError, match=match):
            _cli([str(path), '--infos', str(infos_path),
                  '--out', str(root / name)])
        assert not (root / name / 'metrics_summary.json').exists()
    with pytest.raises(FileNotFoundError, match='does not exist'):
        _cli([str(root / 'nope.json'), '--infos', str(infos_path),
              '--out', str(root / 'nope')])
    with pytest.raises(ValueError, match='--data-root'):
        _cli([str(root / 'nope.json'), '--backend', 'devkit',
              '--out', str(root / 'nope')])


def test_metric_rejects_unknown_token(scene, tmp_path):
    _, _, _, _, infos_path, _ = scene
    metric = METRICS.build(dict(type='iabev.NuScenesDetectionMetric',
                                ann_file=str(infos_path)))
    metric.process(None, [{'token': 'bogus', 'sample_idx': 0,
                           'pred_instances_3d': {
                               'bboxes_3d': torch.zeros(0, 9),
                               'scores_3d': torch.zeros(0),
                               'labels_3d': torch.zeros(0, dtype=torch.long)}}])
    with pytest.raises(KeyError, match='bogus'):
        metric.compute_metrics(metric.results)


def test_metric_classes_are_known_names_and_the_datasets(tmp_path):
    """An evaluator's ``classes`` with a typo, or another order than the
    dataset's, would score every box under another name: refused."""
    from iabev_plugin.evaluation.nuscenes_metric import NuScenesDetectionMetric
    ann = str(tmp_path / 'infos.pkl')
    with pytest.raises(ValueError, match=r"classes: unknown class names "
                                         r"\['ufo'\]"):
        NuScenesDetectionMetric(ann, classes=['car', 'ufo'])
    with pytest.raises(ValueError, match=r"\['car'\] given more than once"):
        NuScenesDetectionMetric(ann, classes=['car', 'car'])
    metric = NuScenesDetectionMetric(ann, classes=['car', 'pedestrian'])
    metric.dataset_meta = {'classes': ['pedestrian', 'car']}
    with pytest.raises(ValueError, match=r"differ from the dataset's classes "
                                         r"\['pedestrian', 'car'\]"):
        metric._class_names()
    metric.dataset_meta = {'classes': ['car', 'pedestrian']}
    assert metric._class_names() == ('car', 'pedestrian')
