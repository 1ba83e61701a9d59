"""Property: ``iabev evaluate`` with generated mutations of the val infos.

Each case replaces one number-bearing field of one info (a camera matrix, a
pose, a box, a velocity, a timestamp) by a generated value, or drops a key.
What the info layout allows (``docs/architecture.md``, "Info file": finite
matrices of their shape, positive focal lengths, boxes of 7 finite numbers
with sizes > 0, velocity NaN = unknown) must give exit 0 and the same
metrics when the field does not enter the metric (camera matrices); any
other value exit != 0 with one line naming the info file and the key.
"""
from __future__ import annotations

import copy
import json
import pickle

import numpy as np
import pytest
from hypothesis import given, strategies as st

from helpers import Base, bad_scalars, check_outcome, checksums, run_cli

# field -> (shape or None, where it is in an info)
MATRICES = {'cam2img': (3, 3), 'cam2ego': (4, 4), 'lidar2cam': (4, 4)}
POSES = {'ego2global': (4, 4)}


def spec_valid(field: str, value) -> bool:
    try:
        arr = np.asarray(value, np.float64)
    except (TypeError, ValueError):
        return False
    if isinstance(value, (bool, str)) or value is None:
        return False
    if field == 'cam2img':
        return arr.shape in ((3, 3), (4, 4)) and bool(
            np.isfinite(arr).all()) and arr[0, 0] > 0 and arr[1, 1] > 0
    if field in MATRICES or field in POSES:      # rigid transforms
        if arr.shape != (4, 4) or not np.isfinite(arr).all():
            return False
        rot = arr[:3, :3]
        return bool(np.allclose(arr[3], [0, 0, 0, 1], atol=1e-3)
                    and np.allclose(rot.T @ rot, np.eye(3), atol=1e-3)
                    and np.linalg.det(rot) > 0)
    if field in ('bbox_3d', 'velocity') and not (
            isinstance(value, list) and all(
                isinstance(v, (int, float)) and not isinstance(v, bool)
                for v in value)):
        return False
    if field == 'bbox_3d':
        return arr.shape == (7,) and bool(np.isfinite(arr).all()) \
            and bool((arr[3:6] > 0).all())
    if field == 'velocity':
        return arr.shape == (2,) and not np.isinf(arr).any()
    if field == 'timestamp':
        return arr.shape == () and bool(np.isfinite(arr))
    raise AssertionError(field)


@pytest.fixture(scope='module')
def base(synthetic_infos, tmp_path_factory):
    root = tmp_path_factory.mktemp('info_base')
    infos = pickle.loads(open(synthetic_infos['val'], 'rb').read())
    results = {i['token']: [] for i in infos['data_list']}
    (root / 'results.json').write_text(json.dumps(
        {'meta': {'use_camera': True}, 'results': results}))
    return Base(infos=infos, results=root / 'results.json')





def matrix_values(shape):
    n = int(np.prod(shape))
    good = st.lists(st.floats(-50, 50, allow_nan=False), min_size=n,
                    max_size=n).map(lambda v: np.reshape(v, shape).tolist())
    spoiled = st.tuples(good, st.integers(0, n - 1),
                        st.sampled_from([float('nan'), float('inf'),
                                         -float('inf')])).map(
        lambda t: np.where(np.arange(n).reshape(shape) == t[1], t[2],
                           np.asarray(t[0])).tolist())
    return st.one_of(good, spoiled, st.sampled_from(bad_scalars()),
                     st.lists(st.floats(-5, 5), min_size=0, max_size=4))


@st.composite
def mutations(draw):
    field = draw(st.sampled_from(['cam2img', 'cam2ego', 'lidar2cam',
                                  'ego2global', 'bbox_3d', 'velocity',
                                  'timestamp']))
    if field in MATRICES or field in POSES:
        value = draw(st.one_of(matrix_values((MATRICES | POSES)[field]),
                               st.just(None).map(lambda _: 'keep')))
    elif field == 'bbox_3d':
        value = draw(st.one_of(
            st.lists(st.one_of(st.floats(-60, 60), st.sampled_from(
                [float('nan'), float('inf'), 0.0, -1.0])),
                min_size=7, max_size=7),
            st.lists(st.floats(0.1, 5), min_size=5, max_size=9),
            st.sampled_from(bad_scalars())))
    elif field == 'velocity':
        value = draw(st.one_of(
            st.lists(st.floats(allow_nan=True, allow_infinity=True,
                               width=32), min_size=2, max_size=2),
            st.sampled_from(bad_scalars())))
    else:
        value = draw(st.one_of(st.floats(allow_nan=True, allow_infinity=True),
                               st.sampled_from(bad_scalars())))
    return field, value, draw(st.integers(0, 10 ** 6))


def _place(infos, field, value, pick):
    """Put ``value`` at ``field`` of one info; returns what was put there
    (``_NOTHING`` if there is no such field)."""
    data = infos['data_list']
    info = data[pick % len(data)]
    if field in MATRICES:
        cam = sorted(info['images'])[pick % len(info['images'])]
        if value == 'keep':       # a valid value: the same matrix, rewritten
            value = np.asarray(info['images'][cam][field]).tolist()
        info['images'][cam][field] = value
    elif field in POSES or field == 'timestamp':
        if value == 'keep':
            value = np.asarray(info[field]).tolist()
        info[field] = value
    else:
        with_boxes = [i for i in data if i['instances']]
        if not with_boxes:
            return _NOTHING
        inst = with_boxes[pick % len(with_boxes)]['instances']
        inst[pick % len(inst)][field] = value
    return value


_NOTHING = object()


@given(mutations())
def test_one_field_of_one_info(tmp_path_factory, base, mutation):
    field, value, pick = mutation
    tmp_path = tmp_path_factory.mktemp('i')
    infos = copy.deepcopy(base['infos'])
    value = _place(infos, field, value, pick)
    if value is _NOTHING:
        return
    path = tmp_path / 'nuscenes_infos_val.pkl'
    path.write_bytes(pickle.dumps(infos))
    before = checksums([tmp_path, base['results']])
    result = run_cli(['evaluate', base['results'], '--infos', path, '--out',
                      tmp_path / 'metrics'])
    after = checksums([tmp_path, base['results']])
    ok = spec_valid(field, value)
    check_outcome(result, expect_ok=ok, names=[str(path), field],
                  before=before, after=after,
                  allowed_new=[str(tmp_path / 'metrics')],
                  case=f'{field}={value!r}')


@given(st.sampled_from(['ego2global', 'images', 'instances', 'token',
                        'lidar_points', 'timestamp']),
       st.integers(0, 10 ** 6))
def test_missing_key(tmp_path_factory, base, key, pick):
    tmp_path = tmp_path_factory.mktemp('k')
    infos = copy.deepcopy(base['infos'])
    del infos['data_list'][pick % len(infos['data_list'])][key]
    path = tmp_path / 'nuscenes_infos_val.pkl'
    path.write_bytes(pickle.dumps(infos))
    before = checksums([tmp_path])
    result = run_cli(['evaluate', base['results'], '--infos', path, '--out',
                      tmp_path / 'metrics'])
    check_outcome(result, expect_ok=False, names=[str(path), key],
                  before=before, after=checksums([tmp_path]),
                  case=f'without {key}')
