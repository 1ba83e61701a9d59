"""Order-independent comparison of two detectors' ranked outputs (imported
by name: pytest puts this folder on sys.path).

Two computations of the same detector (the export graph and eager predict,
onnxruntime and torch) agree on the heat maps only to ~1e-6: their
convolutions run other kernels (batching, layouts, ISA, thread count).
Candidates whose scores are closer than that (on the tiny models they are
~1e-8 apart, hundreds of them sit near sigmoid(bias)) come out of top-k in
another order, so comparing the outputs position by position tests the
CPU's tie order, not the detector.  The candidates are therefore matched as
sets: one-to-one, same label, scores within ``score_atol``, boxes within
``box_atol`` (a maximum bipartite matching, so that two near-identical
candidates cannot both claim one partner).  A candidate may stay unmatched
only where a near-tie can legitimately swap it for another: at the end of
its task's ranking (the top-K / ``post_max_size`` cut), its score within
``score_atol`` of the last kept score.
"""
from typing import Optional, Sequence

import numpy as np
import torch
from scipy.optimize import linear_sum_assignment


def _match(a_scores, a_boxes, b_scores, b_boxes, score_atol, box_atol):
    """Maximum one-to-one matching of compatible candidates: index pairs."""
    if not len(a_scores) or not len(b_scores):
        return np.zeros(0, int), np.zeros(0, int)
    close_score = np.abs(a_scores[:, None] - b_scores[None, :]) <= score_atol
    close_box = (np.abs(a_boxes[:, None, :] - b_boxes[None, :, :])
                 .max(-1) <= box_atol)
    ok = close_score & close_box
    # cost 0 for a compatible pair, 1 otherwise: the assignment of least
    # cost is a maximum matching of compatible pairs
    rows, cols = linear_sum_assignment(np.where(ok, 0.0, 1.0))
    keep = ok[rows, cols]
    return rows[keep], cols[keep]


def assert_same_detections(res, ref, score_atol: float, box_atol: float,
                           label_groups: Optional[Sequence[Sequence[int]]]
                           = None, max_tail_swaps: int = 2) -> int:
    """Assert that two ``InstanceData(bboxes_3d, scores_3d, labels_3d)`` hold
    the same detections up to the order of near-equal scores.

    Args:
        res, ref: the outputs to compare (``ref`` the reference).
        score_atol, box_atol: absolute tolerances of scores and of every box
            coordinate.
        label_groups: labels ranked together (the tasks of a CenterHead:
            each is cut at its own K); None = all labels one group.
        max_tail_swaps: most candidates per group that may be swapped at
            the end of the ranking.

    Returns:
        The number of matched candidates.
    """
    labels_res = res.labels_3d.cpu().numpy()
    labels_ref = ref.labels_3d.cpu().numpy()
    assert len(labels_res) == len(labels_ref), \
        f'{len(labels_res)} detections against {len(labels_ref)}'
    if label_groups is None:
        label_groups = [sorted(set(labels_ref) | set(labels_res))]
    seen = set()
    for group in label_groups:
        seen.update(int(g) for g in group)
    stray = (set(labels_ref.tolist()) | set(labels_res.tolist())) - seen
    assert not stray, f'labels {sorted(stray)} are in no label group'
    matched = 0
    for group in label_groups:
        group = np.asarray(list(group))
        sel_a = np.isin(labels_res, group)
        sel_b = np.isin(labels_ref, group)
        a_s = res.scores_3d.detach().double().cpu().numpy()[sel_a]
        b_s = ref.scores_3d.detach().double().cpu().numpy()[sel_b]
        a_b = res.bboxes_3d.detach().double().cpu().numpy()[sel_a]
        b_b = ref.bboxes_3d.detach().double().cpu().numpy()[sel_b]
        a_l, b_l = labels_res[sel_a], labels_ref[sel_b]
        # labels must agree too: match label by label within the group
        pairs_a, pairs_b = [], []
        for label in np.union1d(a_l, b_l):
            ia = np.flatnonzero(a_l == label)
            ib = np.flatnonzero(b_l == label)
            r, c = _match(a_s[ia], a_b[ia], b_s[ib], b_b[ib], score_atol,
                          box_atol)
            pairs_a.append(ia[r])
            pairs_b.append(ib[c])
        pairs_a = np.concatenate(pairs_a) if pairs_a else np.zeros(0, int)
        pairs_b = np.concatenate(pairs_b) if pairs_b else np.zeros(0, int)
        matched += len(pairs_a)
        lost_a = np.setdiff1d(np.arange(len(a_s)), pairs_a)
        lost_b = np.setdiff1d(np.arange(len(b_s)), pairs_b)
        assert len(lost_a) == len(lost_b) <= max_tail_swaps, (
            f'labels {group.tolist()}: {len(lost_a)} / {len(lost_b)} '
            f'detections unmatched (of {len(a_s)}): scores '
            f'{a_s[lost_a].tolist()} against {b_s[lost_b].tolist()}')
        if len(lost_a):
            cut = min(a_s.min(), b_s.min())
            for side, scores in (('res', a_s[lost_a]), ('ref', b_s[lost_b])):
                assert (scores <= cut + score_atol).all(), (
                    f'labels {group.tolist()}: unmatched {side} detections '
                    f'with scores {scores.tolist()} are not ties at the '
                    f'ranking cut {cut}')
    return matched


def task_label_groups(bbox_head) -> list:
    """The global labels of every task of a CenterHead (ranked and cut
    together)."""
    return [list(labels) for labels in bbox_head._task_global_labels]

