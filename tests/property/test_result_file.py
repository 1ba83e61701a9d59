"""Property: ``iabev evaluate`` on generated mutations of a results JSON.

The base file holds perfect predictions (the GT boxes of the val infos), so
its mAP is known without our metric: 1 for every class that has GT.  Each
case changes one field of one box (or the file's structure) to a generated
value.  A value the nuScenes results format allows (the spec below, written
from the devkit's ``EvalBox`` rules, not from our reader) must give exit 0
and, for fields that do not move a box (score in (0, 1], attribute,
velocity, the order of the boxes), the same mAP; any other value must give
exit != 0 and one line naming the results file and the field.
"""
from __future__ import annotations

import json
import math
import shutil

import numpy as np
import pytest
from hypothesis import given, strategies as st

from helpers import Base, bad_scalars, check_outcome, checksums, run_cli

FIELDS = {'translation': 3, 'size': 3, 'rotation': 4, 'velocity': 2}
DETECTION_NAMES = ('car', 'truck', 'bus', 'trailer', 'construction_vehicle',
                   'pedestrian', 'motorcycle', 'bicycle', 'traffic_cone',
                   'barrier')


def spec_valid(field: str, value) -> bool:
    """Is ``value`` allowed for ``field`` (devkit EvalBox / DetectionBox)?"""
    if field in FIELDS:
        if not isinstance(value, list) or len(value) != FIELDS[field] or \
                not all(isinstance(v, (int, float)) and not isinstance(v, bool)
                        for v in value):
            return False
        arr = np.asarray(value, np.float64)
        if field == 'velocity':              # NaN = unknown, never infinite
            return not np.isinf(arr).any()
        if not np.isfinite(arr).all():
            return False
        if field == 'size':
            return bool((arr > 0).all())
        if field == 'rotation':
            return bool(np.abs(arr).sum() > 0)
        return True
    if field == 'detection_score':
        return isinstance(value, (int, float)) and not isinstance(
            value, bool) and math.isfinite(value)
    if field == 'detection_name':
        return value in DETECTION_NAMES
    return True


@pytest.fixture(scope='module')
def base(synthetic_infos, tmp_path_factory):
    """Perfect predictions of the val infos, and their mAP."""
    from iabev_plugin.datasets.converters import load_infos
    from iabev_plugin.evaluation.nuscenes_format import (ATTRIBUTE_NAMES,
                                                         DETECTION_NAMES as DN,
                                                         infos_to_gt)
    infos = load_infos(synthetic_infos['val'])
    tokens, gt, _, _ = infos_to_gt(infos)
    results = {t: [] for t in tokens}
    # the devkit's GT filter (class range, boxes without points): keep only
    # the boxes it scores, so that the perfect predictions have AP 1
    ranges = {'car': 50, 'truck': 50, 'bus': 50, 'trailer': 50,
              'construction_vehicle': 50, 'pedestrian': 40, 'motorcycle': 40,
              'bicycle': 40, 'traffic_cone': 30, 'barrier': 30}
    kept = [k for k in range(len(gt.sample)) if gt.num_pts[k] != 0
            and gt.ego_dist[k] < ranges[DN[gt.label[k]]]]
    for k in kept:
        yaw = float(gt.yaw[k])
        results[tokens[gt.sample[k]]].append({
            'sample_token': tokens[gt.sample[k]],
            'translation': gt.translation[k].tolist(),
            'size': gt.size[k].tolist(),
            'rotation': [math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)],
            'velocity': np.nan_to_num(gt.velocity[k]).tolist(),
            'detection_name': DN[gt.label[k]],
            'detection_score': 0.5 + 0.4 * (k % 2),
            'attribute_name': (ATTRIBUTE_NAMES[gt.attribute[k]]
                               if gt.attribute[k] < len(ATTRIBUTE_NAMES)
                               else '')})
    assert sum(map(len, results.values())) > 0
    doc = {'meta': {'use_camera': True, 'use_lidar': False},
           'results': results}
    root = tmp_path_factory.mktemp('results_base')
    (root / 'base.json').write_text(json.dumps(doc))
    rc = run_cli(['evaluate', root / 'base.json', '--infos',
                  synthetic_infos['val'], '--out', root / 'm'])
    assert rc.rc == 0, rc.err
    summary = json.loads((root / 'm' / 'metrics_summary.json').read_text())
    present = {DN[gt.label[k]] for k in kept}
    for name in present:       # independent oracle: perfect boxes, AP 1
        assert summary['mean_dist_aps'][name] == pytest.approx(1.0)
    return Base(doc=doc, summary=summary, infos=synthetic_infos['val'])


vector_values = st.one_of(
    st.lists(st.floats(allow_nan=True, allow_infinity=True, width=32),
             min_size=0, max_size=5),
    st.lists(st.integers(-3, 3), min_size=1, max_size=5),
    st.sampled_from(bad_scalars()))
score_values = st.one_of(st.floats(allow_nan=True, allow_infinity=True),
                         st.sampled_from(bad_scalars()),
                         st.integers(0, 1))
name_values = st.one_of(st.sampled_from(DETECTION_NAMES),
                        st.sampled_from(['Car', 'spaceship', '', 'None']),
                        st.sampled_from(bad_scalars()[:4]))


@st.composite
def mutations(draw):
    field = draw(st.sampled_from(sorted(FIELDS) + ['detection_score',
                                                   'detection_name']))
    value = draw(vector_values if field in FIELDS else
                 score_values if field == 'detection_score' else name_values)
    return field, value, draw(st.integers(0, 10 ** 6))


def _write(tmp_path, doc):
    path = tmp_path / 'results_nusc.json'
    path.write_text(json.dumps(doc))      # NaN / Infinity as Python writes them
    return path


def _run(tmp_path, base, doc):
    shutil.rmtree(tmp_path / 'metrics', ignore_errors=True)
    path = _write(tmp_path, doc)
    before = checksums([tmp_path, base['infos']])
    result = run_cli(['evaluate', path, '--infos', base['infos'], '--out',
                      tmp_path / 'metrics'])
    after = checksums([tmp_path, base['infos']])
    return path, result, before, after


@given(mutations())
def test_one_field_of_one_box(tmp_path_factory, base, mutation):
    field, value, pick = mutation
    tmp_path = tmp_path_factory.mktemp('r')
    doc = json.loads(json.dumps(base['doc']))
    boxes = [b for v in doc['results'].values() for b in v]
    box = boxes[pick % len(boxes)]
    box[field] = value
    ok = spec_valid(field, value)
    path, result, before, after = _run(tmp_path, base, doc)
    check_outcome(result, expect_ok=ok, names=[str(path), field],
                  before=before, after=after,
                  allowed_new=[str(tmp_path / 'metrics')],
                  case=f'{field}={value!r}')
    if ok:
        summary = json.loads((tmp_path / 'metrics' /
                              'metrics_summary.json').read_text())
        assert all(math.isfinite(summary[k]) for k in ('mean_ap', 'nd_score'))
        if field in ('detection_score', 'velocity') and (
                field != 'detection_score' or 0 < value <= 1):
            # does not move a box: every perfect box stays a match
            assert summary['mean_ap'] == pytest.approx(
                base['summary']['mean_ap'])


@given(st.sampled_from(['drop-key', 'results-list', 'box-not-dict',
                        'meta-missing', 'shuffle', 'extra-key']),
       st.integers(0, 10 ** 6), st.sampled_from(
           ['sample_token', 'translation', 'size', 'rotation', 'velocity',
            'detection_name', 'detection_score', 'attribute_name']))
def test_structure(tmp_path_factory, base, kind, pick, key):
    tmp_path = tmp_path_factory.mktemp('s')
    doc = json.loads(json.dumps(base['doc']))
    tokens = list(doc['results'])
    boxes = [b for v in doc['results'].values() for b in v]
    ok, names = False, []
    if kind == 'drop-key':
        del boxes[pick % len(boxes)][key]
        names = [key]
    elif kind == 'results-list':
        doc['results'] = list(doc['results'].values())
        names = ["'results'"]
    elif kind == 'box-not-dict':
        lists = [v for v in doc['results'].values() if v]
        lists[pick % len(lists)][0] = 'a box'
        names = ['box']
    elif kind == 'meta-missing':
        del doc['meta']
        names = ["'meta'"]
    elif kind == 'shuffle':            # order of boxes and samples: same mAP
        rng = np.random.default_rng(pick)
        doc['results'] = {t: [doc['results'][t][i] for i in rng.permutation(
            len(doc['results'][t]))] for t in rng.permutation(tokens)}
        ok = True
    else:                              # unknown keys are ignored by the devkit
        boxes[pick % len(boxes)]['my_note'] = 'x'
        doc['meta']['my_meta'] = 1
        ok = True
    path, result, before, after = _run(tmp_path, base, doc)
    check_outcome(result, expect_ok=ok, names=[str(path), *names],
                  before=before, after=after,
                  allowed_new=[str(tmp_path / 'metrics')],
                  case=f'{kind} {key}')
    if ok:
        summary = json.loads((tmp_path / 'metrics' /
                              'metrics_summary.json').read_text())
        assert summary['mean_ap'] == pytest.approx(base['summary']['mean_ap'])
        assert summary['nd_score'] == pytest.approx(
            base['summary']['nd_score'])
