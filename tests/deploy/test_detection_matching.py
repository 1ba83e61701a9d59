"""The order-independent detection comparison of the export tests can fail:
it accepts near-tie swaps and nothing else."""
import pytest
import torch
from mmengine.structures import InstanceData

from detection_matching import assert_same_detections


def _dets(scores, labels, boxes):
    d = InstanceData()
    d.scores_3d = torch.tensor(scores, dtype=torch.float32)
    d.labels_3d = torch.tensor(labels)
    d.bboxes_3d = torch.tensor(boxes, dtype=torch.float32)
    return d


REF = _dets([0.9, 0.5, 0.5, 0.2, 0.8], [0, 0, 0, 0, 1],
            [[1.0, 2.0], [3.0, 4.0], [-5.0, 6.0], [7.0, 8.0], [9.0, 1.0]])


def test_a_near_tie_in_another_order_matches():
    # ranks 1 and 2 swapped, scores 1e-8 apart
    res = _dets([0.9, 0.5 + 1e-8, 0.5, 0.2, 0.8], [0, 0, 0, 0, 1],
                [[1.0, 2.0], [-5.0, 6.0], [3.0, 4.0], [7.0, 8.0],
                 [9.0, 1.0]])
    assert assert_same_detections(res, REF, 1e-6, 1e-4,
                                  label_groups=[[0], [1]]) == 5


def test_a_swap_at_the_ranking_cut_is_a_tie():
    # the last of label 0 swapped for another candidate of equal score
    res = _dets([0.9, 0.5, 0.5, 0.2, 0.8], [0, 0, 0, 0, 1],
                [[1.0, 2.0], [3.0, 4.0], [-5.0, 6.0], [0.0, 0.0],
                 [9.0, 1.0]])
    assert assert_same_detections(res, REF, 1e-6, 1e-4,
                                  label_groups=[[0], [1]]) == 4


@pytest.mark.parametrize('change', ['label', 'box', 'score', 'mid_rank'])
def test_a_real_difference_fails(change):
    scores = [0.9, 0.5, 0.5, 0.2, 0.8]
    labels = [0, 0, 0, 0, 1]
    boxes = [[1.0, 2.0], [3.0, 4.0], [-5.0, 6.0], [7.0, 8.0], [9.0, 1.0]]
    if change == 'label':
        labels[4] = 0
    elif change == 'box':
        boxes[1][0] += 1e-3
    elif change == 'score':
        scores[0] += 1e-5
    else:   # a candidate replaced far from the cut: not a tie
        boxes[0] = [0.0, 0.0]
    with pytest.raises(AssertionError):
        assert_same_detections(_dets(scores, labels, boxes), REF, 1e-6,
                               1e-4, label_groups=[[0], [1]])
