"""The value checks of ``utils/validation.py`` added for issue 23 (arrays,
rigid transforms, integers, polygons, uncompressed RLE, checkpoint keys,
batch-norm variances, optimizer state)."""
import math

import numpy as np
import pytest
import torch

from iabev_plugin.utils.validation import (check_array, check_finite_state_dict,
                                           check_integer, check_optimizer_state,
                                           check_polygons, check_rigid,
                                           check_state_dict_keys,
                                           check_uncompressed_rle)


def test_check_array_names_shape_and_element():
    assert check_array([[1, 2], [3, 4]], 'm', (2, 2)).dtype == np.float64
    assert check_array([1, 2, 3], 'v', (None,)).shape == (3,)
    with pytest.raises(ValueError, match=r'cam2img: expected a 3x3 array, '
                                         r'got shape \[2, 3\]'):
        check_array([[1, 2, 3], [4, 5, 6]], 'cam2img', (3, 3))
    with pytest.raises(ValueError, match=r'element \[1, 0\] is nan'):
        check_array([[1, 2], [math.nan, 4]], 'm', (2, 2))
    for bad in ([['a', 'b']], ['1', '0'], [True, False], [[1, 2], [3]]):
        with pytest.raises(ValueError, match='expected numbers'):
            check_array(bad, 'm')
    assert np.isnan(check_array([math.nan], 'v', finite=False)[0])


def test_check_rigid():
    c, s = math.cos(0.3), math.sin(0.3)
    pose = [[c, -s, 0, 1], [s, c, 0, 2], [0, 0, 1, 3], [0, 0, 0, 1]]
    np.testing.assert_allclose(check_rigid(pose, 'p'), pose)
    with pytest.raises(ValueError, match='last row'):
        check_rigid(np.zeros((4, 4)), 'ego2global')
    scaled = np.array(pose)
    scaled[:3, :3] *= 2
    with pytest.raises(ValueError, match='not orthonormal'):
        check_rigid(scaled, 'p')
    mirrored = np.eye(4)
    mirrored[0, 0] = -1                  # orthonormal, determinant -1
    with pytest.raises(ValueError, match='determinant'):
        check_rigid(mirrored, 'p')


def test_check_integer():
    assert check_integer(np.int64(3), 'k', low=1) == 3
    for bad in (1.5, True, '3', None):
        with pytest.raises(ValueError, match='k: expected an integer'):
            check_integer(bad, 'k')
    with pytest.raises(ValueError, match=r'>= 1, got 0'):
        check_integer(0, 'k', low=1)


def test_check_polygons():
    check_polygons([[0, 0, 4, 0, 4, 3]], 'r')
    for bad, text in (([], 'non-empty'), ([[]], 'at least 3'),
                      ([[0, 0, 1, 1, 2]], 'at least 3'),
                      ([[0, 0, 1, 'a', 2, 2]], 'expected a number'),
                      ([[0, 0, 1, math.nan, 2, 2]], 'finite')):
        with pytest.raises(ValueError, match=text):
            check_polygons(bad, 'r')


def test_check_uncompressed_rle():
    assert check_uncompressed_rle({'size': [2, 3], 'counts': [1, 4, 1]},
                                  'r') == (2, 3)
    with pytest.raises(ValueError, match='cover 5 pixels'):
        check_uncompressed_rle({'size': [2, 3], 'counts': [1, 4]}, 'r')
    with pytest.raises(ValueError, match='integers >= 0'):
        check_uncompressed_rle({'size': [2, 3], 'counts': [7, -1]}, 'r')
    with pytest.raises(ValueError, match='differs from the image'):
        check_uncompressed_rle({'size': [2, 3], 'counts': [6]}, 'r', (3, 2))


def test_state_dict_checks():
    bn = torch.nn.BatchNorm1d(2).state_dict()
    check_finite_state_dict(bn, 'ck')
    with pytest.raises(ValueError, match=r"keys must be parameter names "
                                         r"\(strings\).*type int"):
        check_state_dict_keys({0: torch.zeros(1)}, 'ck')
    bn['running_var'][1] = -0.5
    with pytest.raises(ValueError, match=r"ck: 1 batch-norm variance.*"
                                         r"'running_var'"):
        check_finite_state_dict(bn, 'ck')
    bn['running_var'][1] = math.inf
    with pytest.raises(ValueError, match='NaN or infinite'):
        check_finite_state_dict(bn, 'ck')


def test_check_optimizer_state():
    model = torch.nn.Linear(2, 1)
    opt = torch.optim.Adam(model.parameters(), lr=0.1)
    model(torch.ones(1, 2)).sum().backward()
    opt.step()
    state = opt.state_dict()
    check_optimizer_state({'optimizer': state}, 'ck')
    check_optimizer_state({}, 'ck')                      # no optimizer: fine
    check_optimizer_state({'optimizer': {'a': state, 'b': state}}, 'ck')
    state['state'][0]['exp_avg_sq'][0, 0] = math.nan
    with pytest.raises(ValueError, match=r'optimizer\.state\.0\.exp_avg_sq'):
        check_optimizer_state({'optimizer': state}, 'ck')
    state['state'][0]['exp_avg_sq'][0, 0] = 0.0
    state['param_groups'][0]['lr'] = -1.0
    with pytest.raises(ValueError, match=r'param_groups\[0\]\.lr'):
        check_optimizer_state({'optimizer': state}, 'ck')
