"""match_by_centre_distance: nuScenes' greedy rule on closed-form cases and
against a brute-force reference (every score order resolved by hand)."""
import itertools

import numpy as np
import pytest
import torch

from iabev_plugin.evaluation.centre_matching import match_by_centre_distance


def _boxes(xy):
    xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
    return np.concatenate([xy, np.ones((len(xy), 5))], axis=1)   # (N, 7)


def test_distance_threshold_and_class():
    gt, gl = _boxes([[0, 0], [10, 0]]), np.array([0, 1])
    # 1.9 m from GT 0 (same class), 2.1 m from GT 1, and one of a wrong class
    pred = _boxes([[1.9, 0], [10, 2.1], [0, 0.5]])
    out = match_by_centre_distance(gt, gl, pred, np.array([0, 1, 2]),
                                   np.array([0.5, 0.9, 0.7]))
    assert out == dict(gt=2, matched=1, unmatched_predictions=2)


def test_one_gt_takes_one_prediction_the_higher_score_first():
    gt, gl = _boxes([[0, 0], [3, 0]]), np.array([0, 0])
    # the higher-scored prediction at 1.4 m takes GT 1 (nearest), the other
    # (at 1.5 of GT 0 and 1.5 of GT 1) then gets GT 0
    pred = _boxes([[1.5, 0], [1.6, 0]])
    out = match_by_centre_distance(gt, gl, pred, np.array([0, 0]),
                                   np.array([0.2, 0.8]))
    assert out == dict(gt=2, matched=2, unmatched_predictions=0)
    # a single GT: the second prediction is unmatched
    out = match_by_centre_distance(gt[:1], gl[:1], pred, np.array([0, 0]),
                                   np.array([0.2, 0.8]))
    assert out == dict(gt=1, matched=1, unmatched_predictions=1)


def test_empty_and_torch_inputs():
    empty = np.zeros((0, 7))
    assert match_by_centre_distance(empty, np.zeros(0, int), empty,
                                    np.zeros(0, int), np.zeros(0)) == \
        dict(gt=0, matched=0, unmatched_predictions=0)
    out = match_by_centre_distance(torch.tensor(_boxes([[0, 0]])),
                                   torch.tensor([3]),
                                   torch.tensor(_boxes([[0.5, 0.5]])),
                                   torch.tensor([3]), torch.tensor([0.1]))
    assert out['matched'] == 1


def _brute_force(gt, gl, pred, pl, ps, max_dist):
    """The rule written out: walk predictions by descending score (ties by
    index), each takes the nearest free same-class GT within max_dist."""
    order = sorted(range(len(ps)), key=lambda j: (-ps[j], j))
    free = set(range(len(gt)))
    matched = 0
    for j in order:
        cands = [(np.hypot(*(gt[i, :2] - pred[j, :2])), i) for i in free
                 if gl[i] == pl[j]]
        if cands:
            d, i = min(cands)
            if d < max_dist:
                free.remove(i)
                matched += 1
    return matched


@pytest.mark.parametrize('seed', range(20))
def test_matches_the_brute_force_rule(seed):
    rng = np.random.default_rng(seed)
    m, n = rng.integers(0, 8, size=2)
    gt = _boxes(rng.uniform(-5, 5, (m, 2)))
    pred = _boxes(rng.uniform(-5, 5, (n, 2)))
    gl, pl = rng.integers(0, 3, m), rng.integers(0, 3, n)
    ps = rng.choice([0.3, 0.5, 0.9], n)             # ties on purpose
    out = match_by_centre_distance(gt, gl, pred, pl, ps, max_dist=2.0)
    assert out['matched'] == _brute_force(gt, gl, pred, pl, ps, 2.0)
    assert out['gt'] == m and out['unmatched_predictions'] == n - out['matched']


@pytest.mark.parametrize('kw,match', [
    (dict(gt_labels=np.zeros(2, int)), 'gt_boxes \\(1\\) and gt_labels \\(2\\)'),
    (dict(pred_scores=np.zeros((1, 1))), 'pred_scores: expected 1 dimension'),
    (dict(max_dist=0.0), 'max_dist: expected > 0'),
])
def test_bad_input_is_named(kw, match):
    args = dict(gt_boxes=_boxes([[0, 0]]), gt_labels=np.zeros(1, int),
                pred_boxes=_boxes([[0, 0]]), pred_labels=np.zeros(1, int),
                pred_scores=np.ones(1))
    args.update(kw)
    with pytest.raises(ValueError, match=match):
        match_by_centre_distance(**args)
