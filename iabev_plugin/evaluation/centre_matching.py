"""Which ground-truth objects of one sample have a prediction: nuScenes'
matching rule (predictions by descending score, each taking the nearest
still unmatched ground-truth box of its class whose BEV centre lies within
``max_dist`` metres), counted for the demo's pictures.

The nuScenes metric (:mod:`iabev_plugin.evaluation.nuscenes_metric`)
matches the same way over a whole split and at four distances; this counts
one sample at one distance, so a picture's caption says how many of the
drawn objects were found.
"""
from __future__ import annotations

from typing import Dict, Union

import numpy as np
import torch

Array = Union[np.ndarray, torch.Tensor]


def _numpy(x: Array, name: str, ndim: int) -> np.ndarray:
    a = x.detach().cpu().numpy() if isinstance(x, torch.Tensor) \
        else np.asarray(x)
    if a.ndim != ndim:
        raise ValueError(f'{name}: expected {ndim} dimension(s), got shape '
                         f'{tuple(a.shape)}')
    return a


def match_by_centre_distance(gt_boxes: Array, gt_labels: Array,
                             pred_boxes: Array, pred_labels: Array,
                             pred_scores: Array, max_dist: float = 2.0
                             ) -> Dict[str, int]:
    """Greedy nuScenes matching of one sample's predictions to its ground
    truth by BEV centre distance.

    Args:
        gt_boxes: (M, >=2) ground-truth boxes, ``(x, y, ...)`` in metres.
        gt_labels: (M,) class indices.
        pred_boxes: (N, >=2) predicted boxes in the same frame.
        pred_labels: (N,) class indices.
        pred_scores: (N,) scores; higher first, ties in input order.
        max_dist: the largest matching centre distance (m; nuScenes' middle
            threshold 2 m by default).

    Returns:
        ``dict(gt=M, matched=K, unmatched_predictions=N - K)``.
    """
    if not max_dist > 0:
        raise ValueError(f'max_dist: expected > 0 metres, got {max_dist}')
    gt = _numpy(gt_boxes, 'gt_boxes', 2)
    gl = _numpy(gt_labels, 'gt_labels', 1)
    pb = _numpy(pred_boxes, 'pred_boxes', 2)
    pl = _numpy(pred_labels, 'pred_labels', 1)
    ps = _numpy(pred_scores, 'pred_scores', 1)
    if len(gt) != len(gl):
        raise ValueError(f'gt_boxes ({len(gt)}) and gt_labels ({len(gl)}) '
                         'differ in length')
    if not len(pb) == len(pl) == len(ps):
        raise ValueError(f'pred_boxes ({len(pb)}), pred_labels ({len(pl)}) '
                         f'and pred_scores ({len(ps)}) differ in length')
    if len(gt) and gt.shape[1] < 2 or len(pb) and pb.shape[1] < 2:
        raise ValueError('boxes: expected at least (x, y) per box')
    taken = np.zeros(len(gt), dtype=bool)
    matched = 0
    # stable: equal scores keep their input order on every machine
    for j in np.argsort(-ps.astype(np.float64), kind='stable'):
        free = np.flatnonzero(~taken & (gl == pl[j]))
        if not len(free):
            continue
        dist = np.hypot(*(gt[free, :2].astype(np.float64)
                          - pb[j, :2].astype(np.float64)).T)
        best = int(np.argmin(dist))          # first of equal distances
        if dist[best] < max_dist:
            taken[free[best]] = True
            matched += 1
    return dict(gt=int(len(gt)), matched=matched,
                unmatched_predictions=int(len(pb)) - matched)
