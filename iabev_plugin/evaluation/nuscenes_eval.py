"""nuScenes detection evaluation in vectorised numpy, number for number the
nuscenes-devkit's ``DetectionEval`` (``detection_cvpr_2019`` configuration).

Everything here works on *columnar* boxes (:class:`EvalBoxArrays`) in the
GLOBAL frame, the frame of the official results JSON and of the database's
``sample_annotation`` records.  The devkit rules that are reproduced exactly:

* filtering (``filter_eval_boxes``): a box is kept when its BEV distance to the
  ego pose of the sample's LIDAR_TOP ``sample_data`` (global-frame x/y
  difference, ``add_center_dist``) is *strictly* below its class range, when
  its ``num_pts`` (LiDAR + radar points, -1 = unknown for predictions) is not 0,
  and, for bicycles and motorcycles, when its centre is in no bicycle rack of
  the sample (racks are optional here, see :func:`filter_boxes`);
* matching (``accumulate``): predictions of one class are visited by
  descending score (ties: the later box first, as the devkit's reversed
  ``sorted((score, index))``); each takes the closest not-yet-taken GT of its
  class in its sample (BEV centre distance, first GT in the sample's order on
  ties) and is a true positive when that distance is strictly below the
  threshold;
* the 101-point precision / confidence interpolation over recall, the
  NaN-aware cumulative mean of the TP errors re-sampled at the interpolated
  confidences, ``calc_ap`` (bins past ``min_recall``, precision clipped at
  ``min_precision``) and ``calc_tp`` (bins past ``min_recall`` up to the last
  bin with non-zero confidence, 1.0 when there is none);
* TP errors: translation = BEV centre distance, scale = 1 - IoU of the aligned
  boxes, orientation = yaw difference (period pi for barrier, 2 pi otherwise),
  velocity = L2 of the (vx, vy) difference (NaN GT velocity -> NaN, ignored by
  the cumulative mean), attribute = 1 - accuracy (NaN when the GT has none);
  traffic_cone has no AOE / AVE / AAE and barrier no AVE / AAE (NaN);
* summary: mAP = mean over classes of the mean over thresholds, mean TP errors
  = NaN-mean over classes, NDS = (w * mAP + sum(max(0, 1 - err))) / (w + 5).

The matching is the only sequential part of the devkit.  Here it runs in
"rounds": candidate pairs (same sample, same class, distance below the largest
threshold) are computed once; predictions of different (threshold, sample,
class) groups never compete for a GT, so round ``r`` resolves the ``r``-th
candidate-holding prediction of *every* group at once.  The number of rounds is
the largest number of such predictions in one group, not the number of boxes.
"""
from __future__ import annotations

import dataclasses
import time
from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np

# The devkit's detection classes, in its order (``detection/constants.py``);
# labels in :class:`EvalBoxArrays` index this tuple.
DETECTION_NAMES: Tuple[str, ...] = (
    'car', 'truck', 'bus', 'trailer', 'construction_vehicle', 'pedestrian',
    'motorcycle', 'bicycle', 'traffic_cone', 'barrier')
# The devkit's attribute names, in its order; attributes index this tuple and
# ``NO_ATTRIBUTE`` stands for the devkit's empty attribute name ''.
ATTRIBUTE_NAMES: Tuple[str, ...] = (
    'pedestrian.moving', 'pedestrian.sitting_lying_down', 'pedestrian.standing',
    'cycle.with_rider', 'cycle.without_rider', 'vehicle.moving',
    'vehicle.parked', 'vehicle.stopped')
NO_ATTRIBUTE = -1
# Number of points unknown (every prediction): never removed by the
# zero-points filter.
UNKNOWN_NUM_PTS = -1

TP_METRICS: Tuple[str, ...] = (
    'trans_err', 'scale_err', 'orient_err', 'vel_err', 'attr_err')
TP_METRIC_NAMES: Dict[str, str] = {
    'trans_err': 'mATE', 'scale_err': 'mASE', 'orient_err': 'mAOE',
    'vel_err': 'mAVE', 'attr_err': 'mAAE'}
# TP errors the devkit does not define for a class (reported as NaN).
UNDEFINED_TP_METRICS: Dict[str, Tuple[str, ...]] = {
    'traffic_cone': ('attr_err', 'vel_err', 'orient_err'),
    'barrier': ('attr_err', 'vel_err'),
}
# Classes whose orientation is only defined up to 180 degrees.
HALF_PERIOD_CLASSES: Tuple[str, ...] = ('barrier',)
# Classes dropped when their centre lies in a bicycle rack.
BIKE_RACK_CLASSES: Tuple[str, ...] = ('bicycle', 'motorcycle')
# Recall sampling of ``DetectionMetricData`` (0, 0.01, ..., 1).
NUM_RECALL_BINS = 101
# Candidate pairs evaluated per chunk while building the distance pairs
# (bounds the temporary memory to a few tens of MB).
_PAIR_CHUNK = 1 << 21


@dataclasses.dataclass(frozen=True)
class DetectionEvalConfig:
    """The devkit's ``DetectionConfig``; defaults = ``detection_cvpr_2019``.

    ``class_range`` is ordered: its order is the order of the per-class
    results (as the devkit's ``class_names``).
    """
    class_range: Dict[str, float] = dataclasses.field(default_factory=lambda: {
        'car': 50, 'truck': 50, 'bus': 50, 'trailer': 50,
        'construction_vehicle': 50, 'pedestrian': 40, 'motorcycle': 40,
        'bicycle': 40, 'traffic_cone': 30, 'barrier': 30})
    dist_fcn: str = 'center_distance'
    dist_ths: Tuple[float, ...] = (0.5, 1.0, 2.0, 4.0)
    dist_th_tp: float = 2.0
    min_recall: float = 0.1
    min_precision: float = 0.1
    max_boxes_per_sample: int = 500
    mean_ap_weight: int = 5

    def __post_init__(self) -> None:
        if set(self.class_range) != set(DETECTION_NAMES):
            raise ValueError(
                f'class_range: expected exactly the classes {DETECTION_NAMES}, '
                f'got {tuple(self.class_range)}')
        if self.dist_th_tp not in self.dist_ths:
            raise ValueError(f'dist_th_tp {self.dist_th_tp} must be one of '
                             f'dist_ths {self.dist_ths}')
        if self.dist_fcn != 'center_distance':
            raise ValueError(f'dist_fcn: only center_distance is supported, '
                             f'got {self.dist_fcn!r}')
        if not (0 <= self.min_precision < 1 and 0 <= self.min_recall <= 1):
            raise ValueError('min_precision must be in [0, 1), min_recall in '
                             f'[0, 1], got {self.min_precision}, '
                             f'{self.min_recall}')

    @property
    def class_names(self) -> Tuple[str, ...]:
        return tuple(self.class_range)

    def serialize(self) -> dict:
        """The devkit's ``DetectionConfig.serialize`` layout."""
        return {'class_range': dict(self.class_range),
                'dist_fcn': self.dist_fcn,
                'dist_ths': list(self.dist_ths),
                'dist_th_tp': self.dist_th_tp,
                'min_recall': self.min_recall,
                'min_precision': self.min_precision,
                'max_boxes_per_sample': self.max_boxes_per_sample,
                'mean_ap_weight': self.mean_ap_weight}

    @classmethod
    def deserialize(cls, content: dict) -> 'DetectionEvalConfig':
        return cls(class_range=dict(content['class_range']),
                   dist_fcn=content['dist_fcn'],
                   dist_ths=tuple(content['dist_ths']),
                   dist_th_tp=content['dist_th_tp'],
                   min_recall=content['min_recall'],
                   min_precision=content['min_precision'],
                   max_boxes_per_sample=content['max_boxes_per_sample'],
                   mean_ap_weight=content['mean_ap_weight'])


# ----------------------------------------------------------------------------
# Boxes
# ----------------------------------------------------------------------------
@dataclasses.dataclass
class EvalBoxArrays:
    """Boxes of many samples as columns, global frame.

    The row order matters as it does in the devkit: predictions of equal score
    are visited later-row-first, and GT of equal distance earlier-row-first
    within a sample.  Keep rows in the results' sample order, each sample's
    boxes in its list order.

    Attributes:
        sample: (N,) int64 index of the box's sample (into the caller's
            sample token list).
        translation: (N, 3) float64 box centre (gravity centre), metres.
        size: (N, 3) float64 (w, l, h), metres.
        yaw: (N,) float64 heading about +z from +x, radians.
        velocity: (N, 2) float64 (vx, vy) m/s, NaN = unknown.
        label: (N,) int64 index into :data:`DETECTION_NAMES`.
        score: (N,) float64 detection score (-1 for GT).
        attribute: (N,) int64 index into :data:`ATTRIBUTE_NAMES`,
            :data:`NO_ATTRIBUTE` for none.
        num_pts: (N,) int64 LiDAR + radar points, -1 = unknown.
        ego_dist: (N,) float64 BEV distance to the sample's ego pose.
    """
    sample: np.ndarray
    translation: np.ndarray
    size: np.ndarray
    yaw: np.ndarray
    velocity: np.ndarray
    label: np.ndarray
    score: np.ndarray
    attribute: np.ndarray
    num_pts: np.ndarray
    ego_dist: np.ndarray

    def __post_init__(self) -> None:
        n = len(self.sample)
        shapes = {'sample': (n,), 'translation': (n, 3), 'size': (n, 3),
                  'yaw': (n,), 'velocity': (n, 2), 'label': (n,),
                  'score': (n,), 'attribute': (n,), 'num_pts': (n,),
                  'ego_dist': (n,)}
        for name, shape in shapes.items():
            value = getattr(self, name)
            if np.shape(value) != shape:
                raise ValueError(f'EvalBoxArrays.{name}: expected shape '
                                 f'{shape}, got {np.shape(value)}')
        if n and (self.label.min() < 0 or
                  self.label.max() >= len(DETECTION_NAMES)):
            raise ValueError('EvalBoxArrays.label: expected indices into '
                             f'{DETECTION_NAMES}')

    def __len__(self) -> int:
        return len(self.sample)

    @classmethod
    def empty(cls) -> 'EvalBoxArrays':
        return cls.from_columns(sample=np.zeros(0), translation=np.zeros(
            (0, 3)), size=np.ones((0, 3)), yaw=np.zeros(0),
            velocity=np.zeros((0, 2)), label=np.zeros(0))

    @classmethod
    def from_columns(cls, *, sample, translation, size, yaw, velocity, label,
                     score=None, attribute=None, num_pts=None,
                     ego_dist=None) -> 'EvalBoxArrays':
        """Build with dtype conversion and defaults (score -1, no attribute,
        unknown points, ego distance 0)."""
        n = len(sample)
        f64 = lambda x: np.asarray(x, dtype=np.float64)  # noqa: E731
        i64 = lambda x: np.asarray(x, dtype=np.int64)  # noqa: E731
        return cls(
            sample=i64(sample).reshape(n),
            translation=f64(translation).reshape(n, 3),
            size=f64(size).reshape(n, 3), yaw=f64(yaw).reshape(n),
            velocity=f64(velocity).reshape(n, 2),
            label=i64(label).reshape(n),
            score=np.full(n, -1.0) if score is None else f64(score),
            attribute=np.full(n, NO_ATTRIBUTE, np.int64) if attribute is None
            else i64(attribute),
            num_pts=np.full(n, UNKNOWN_NUM_PTS, np.int64) if num_pts is None
            else i64(num_pts),
            ego_dist=np.zeros(n) if ego_dist is None else f64(ego_dist))

    def select(self, index: np.ndarray) -> 'EvalBoxArrays':
        """Rows ``index`` (bool mask or int indices), same order."""
        return EvalBoxArrays(**{f.name: getattr(self, f.name)[index]
                                for f in dataclasses.fields(self)})

    @staticmethod
    def concatenate(parts: Sequence['EvalBoxArrays']) -> 'EvalBoxArrays':
        if not parts:
            return EvalBoxArrays.empty()
        return EvalBoxArrays(**{
            f.name: np.concatenate([getattr(p, f.name) for p in parts])
            for f in dataclasses.fields(EvalBoxArrays)})


@dataclasses.dataclass
class BikeRacks:
    """Bicycle-rack boxes (global frame) used by the devkit's filter.

    Attributes:
        sample: (R,) int64 sample index.
        translation: (R, 3) centre.
        size: (R, 3) (w, l, h).
        rotation: (R, 3, 3) box-to-global rotation matrices.
    """
    sample: np.ndarray
    translation: np.ndarray
    size: np.ndarray
    rotation: np.ndarray


def quaternion_yaw(q: np.ndarray) -> np.ndarray:
    """Yaw of the box x axis in the x-y plane (devkit ``quaternion_yaw``).

    Args:
        q: (N, 4) quaternions (w, x, y, z), normalised here as pyquaternion's
            ``rotation_matrix`` does.

    Returns:
        (N,) yaw in (-pi, pi].
    """
    q = np.asarray(q, dtype=np.float64).reshape(-1, 4)
    q = q / np.linalg.norm(q, axis=1, keepdims=True)
    w, x, y, z = q.T
    # First column of the rotation matrix = image of the box x axis.
    return np.arctan2(2.0 * (x * y + w * z), 1.0 - 2.0 * (y * y + z * z))


def quaternion_to_matrix(q: np.ndarray) -> np.ndarray:
    """(N, 4) quaternions (w, x, y, z) -> (N, 3, 3) rotation matrices."""
    q = np.asarray(q, dtype=np.float64).reshape(-1, 4)
    q = q / np.linalg.norm(q, axis=1, keepdims=True)
    w, x, y, z = q.T
    return np.stack([
        1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
        2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
        2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
    ], -1).reshape(-1, 3, 3)


def matrix_to_quaternion(rot: np.ndarray) -> np.ndarray:
    """(N, 3, 3) rotation matrices -> (N, 4) unit quaternions (w, x, y, z)
    with w >= 0 (Shepperd's method: the largest diagonal term is pivot)."""
    rot = np.asarray(rot, dtype=np.float64).reshape(-1, 3, 3)
    m = rot
    tr = m[:, 0, 0] + m[:, 1, 1] + m[:, 2, 2]
    # Candidate 4 * component^2 of each of w, x, y, z.
    cand = np.stack([1 + tr, 1 + 2 * m[:, 0, 0] - tr,
                     1 + 2 * m[:, 1, 1] - tr, 1 + 2 * m[:, 2, 2] - tr], 1)
    pivot = cand.argmax(1)
    s = np.sqrt(np.maximum(cand[np.arange(len(m)), pivot], 0.0)) * 2  # 4|c|
    q = np.empty((len(m), 4))
    off = {  # the products 4*c_i*c_j read from the matrix
        'wx': m[:, 2, 1] - m[:, 1, 2], 'wy': m[:, 0, 2] - m[:, 2, 0],
        'wz': m[:, 1, 0] - m[:, 0, 1], 'xy': m[:, 0, 1] + m[:, 1, 0],
        'xz': m[:, 0, 2] + m[:, 2, 0], 'yz': m[:, 1, 2] + m[:, 2, 1]}
    rows = [
        (s / 4, off['wx'] / s, off['wy'] / s, off['wz'] / s),
        (off['wx'] / s, s / 4, off['xy'] / s, off['xz'] / s),
        (off['wy'] / s, off['xy'] / s, s / 4, off['yz'] / s),
        (off['wz'] / s, off['xz'] / s, off['yz'] / s, s / 4)]
    with np.errstate(divide='ignore', invalid='ignore'):
        for p, row in enumerate(rows):
            sel = pivot == p
            q[sel] = np.stack([c[sel] for c in row], 1)
    q[q[:, 0] < 0] *= -1
    return q / np.linalg.norm(q, axis=1, keepdims=True)


def yaw_to_quaternion(yaw: np.ndarray) -> np.ndarray:
    """(N,) yaw about +z -> (N, 4) quaternions (w, x, y, z)."""
    yaw = np.asarray(yaw, dtype=np.float64)
    return np.stack([np.cos(yaw / 2), np.zeros_like(yaw), np.zeros_like(yaw),
                     np.sin(yaw / 2)], -1)


def ego_distance(translation: np.ndarray,
                 ego_translation: np.ndarray) -> np.ndarray:
    """BEV distance from box centres to ego positions, both global (devkit
    ``add_center_dist`` + ``EvalBox.ego_dist``).

    Args:
        translation: (N, 3) box centres.
        ego_translation: (N, 3) translation of each box's sample ego pose
            (the LIDAR_TOP ``sample_data``'s pose).
    """
    d = np.asarray(translation, np.float64)[:, :2] - \
        np.asarray(ego_translation, np.float64)[:, :2]
    return np.sqrt(np.sum(d ** 2, axis=1))


# ----------------------------------------------------------------------------
# Filtering
# ----------------------------------------------------------------------------
def _in_bike_rack(boxes: EvalBoxArrays, racks: BikeRacks) -> np.ndarray:
    """(N,) bool: bicycle / motorcycle centre inside a rack of its sample
    (``points_in_box``: closed intervals along the rack's axes)."""
    out = np.zeros(len(boxes), bool)
    cycle = np.isin(boxes.label, [DETECTION_NAMES.index(c)
                                  for c in BIKE_RACK_CLASSES])
    if not len(racks.sample) or not cycle.any():
        return out
    idx = np.flatnonzero(cycle)
    order = np.argsort(racks.sample, kind='stable')
    rs = racks.sample[order]
    lo = np.searchsorted(rs, boxes.sample[idx], 'left')
    n = np.searchsorted(rs, boxes.sample[idx], 'right') - lo
    pb = np.repeat(idx, n)
    pr = order[np.repeat(lo, n) + _ragged_arange(n)]
    local = np.einsum('pji,pj->pi', racks.rotation[pr],
                      boxes.translation[pb] - racks.translation[pr])
    half = racks.size[pr][:, [1, 0, 2]] / 2           # (l, w, h) / 2
    inside = np.all(np.abs(local) <= half, axis=1)
    out[pb[inside]] = True
    return out


def filter_boxes(boxes: EvalBoxArrays, cfg: DetectionEvalConfig,
                 bike_racks: Optional[BikeRacks] = None) -> EvalBoxArrays:
    """The devkit's ``filter_eval_boxes``: class range, zero points, racks.

    ``bike_racks=None`` skips the bicycle-rack rule (there is no rack data).
    """
    rng = np.array([cfg.class_range[name] for name in DETECTION_NAMES],
                   dtype=np.float64)
    keep = boxes.ego_dist < rng[boxes.label]
    keep &= boxes.num_pts != 0
    if bike_racks is not None:
        keep &= ~_in_bike_rack(boxes, bike_racks)
    return boxes.select(keep)


def check_max_boxes(pred: EvalBoxArrays, cfg: DetectionEvalConfig,
                    sample_tokens: Optional[Sequence[str]] = None) -> None:
    """Raise like the devkit's loader when a sample has too many boxes."""
    if not len(pred):
        return
    counts = np.bincount(pred.sample)
    worst = int(counts.argmax())
    if counts[worst] > cfg.max_boxes_per_sample:
        name = sample_tokens[worst] if sample_tokens is not None else worst
        raise ValueError(
            f'sample {name}: {counts[worst]} predicted boxes, the nuScenes '
            f'evaluation allows at most {cfg.max_boxes_per_sample} per sample')


# ----------------------------------------------------------------------------
# Matching
# ----------------------------------------------------------------------------
def _ragged_arange(counts: np.ndarray) -> np.ndarray:
    """concatenate([arange(c) for c in counts]) without a Python loop."""
    counts = np.asarray(counts, np.int64)
    total = int(counts.sum())
    starts = np.cumsum(counts) - counts
    return np.arange(total, dtype=np.int64) - np.repeat(starts, counts)


def prediction_order(pred: EvalBoxArrays) -> np.ndarray:
    """Row indices by descending score, ties later row first (the devkit's
    ``[i for (v, i) in sorted((v, i) for ...)][::-1]``)."""
    return np.lexsort((np.arange(len(pred)), pred.score))[::-1]


def _candidate_pairs(gt: EvalBoxArrays, pred: EvalBoxArrays,
                     max_dist: float
                     ) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
    """All (pred, gt) pairs of one sample and class closer than ``max_dist``.

    Returns:
        pred index (P,), gt index (P,), BEV centre distance (P,).
    """
    n_cls = len(DETECTION_NAMES)
    key_g = gt.sample * n_cls + gt.label
    key_p = pred.sample * n_cls + pred.label
    order_g = np.argsort(key_g, kind='stable')
    sorted_g = key_g[order_g]
    lo = np.searchsorted(sorted_g, key_p, 'left')
    cnt = np.searchsorted(sorted_g, key_p, 'right') - lo
    out_p, out_g, out_d = [], [], []
    cum = np.cumsum(cnt)
    start = 0
    while start < len(pred):
        # Chunk of predictions whose pair count stays below the budget.
        base = cum[start - 1] if start else 0
        stop = int(np.searchsorted(cum, base + _PAIR_CHUNK, 'right'))
        stop = max(stop, start + 1)
        c = cnt[start:stop]
        pp = np.repeat(np.arange(start, stop), c)
        pg = order_g[np.repeat(lo[start:stop], c) + _ragged_arange(c)]
        diff = pred.translation[pp, :2] - gt.translation[pg, :2]
        dist = np.sqrt(diff[:, 0] * diff[:, 0] + diff[:, 1] * diff[:, 1])
        close = dist < max_dist
        out_p.append(pp[close])
        out_g.append(pg[close])
        out_d.append(dist[close])
        start = stop
    if not out_p:
        return (np.zeros(0, np.int64),) * 2 + (np.zeros(0),)
    return np.concatenate(out_p), np.concatenate(out_g), np.concatenate(out_d)


def match_boxes(gt: EvalBoxArrays, pred: EvalBoxArrays,
                dist_ths: Sequence[float]) -> np.ndarray:
    """Greedy matching of the devkit's ``accumulate`` at every threshold.

    Returns:
        (T, len(pred)) int64 index of the matched GT row, -1 for a false
        positive, for each threshold of ``dist_ths``.
    """
    n_t, n_p, n_g = len(dist_ths), len(pred), len(gt)
    match = np.full((n_t, n_p), -1, np.int64)
    if not n_p or not n_g:
        return match
    cp, cg, cd = _candidate_pairs(gt, pred, max(dist_ths))
    rank = np.empty(n_p, np.int64)
    rank[prediction_order(pred)] = np.arange(n_p)
    # Replicate candidate pairs per threshold they qualify for.
    ths = np.asarray(dist_ths, np.float64)
    ok = cd[None, :] < ths[:, None]                      # (T, P)
    pt, pi = np.nonzero(ok)
    pp, pg, pd = cp[pi], cg[pi], cd[pi]
    if not len(pp):
        return match
    owner = pt * n_p + pp                                # (threshold, pred)
    slot = pt * n_g + pg                                 # (threshold, gt)
    # Competing predictions: same threshold, sample and class.
    n_groups_per_t = (int(pred.sample.max()) + 1) * len(DETECTION_NAMES)
    u_owner = np.unique(owner)
    u_t, u_p = u_owner // n_p, u_owner % n_p
    u_group = u_t * n_groups_per_t + pred.sample[u_p] * \
        len(DETECTION_NAMES) + pred.label[u_p]
    o = np.lexsort((rank[u_p], u_group))
    g_sorted = u_group[o]
    new_group = np.r_[True, g_sorted[1:] != g_sorted[:-1]]
    group_start = np.flatnonzero(new_group)
    counts = np.diff(np.r_[group_start, len(o)])
    u_round = np.empty(len(o), np.int64)
    u_round[o] = _ragged_arange(counts)
    pair_round = u_round[np.searchsorted(u_owner, owner)]
    # Within a round: each owner's candidates by distance, then GT row (the
    # devkit keeps the first of equal distances in the sample's GT order).
    s = np.lexsort((pg, pd, owner, pair_round))
    owner, slot, pg, pair_round = owner[s], slot[s], pg[s], pair_round[s]
    bounds = np.searchsorted(pair_round, np.arange(counts.max() + 1))
    taken = np.zeros(n_t * n_g, bool)
    flat = match.reshape(-1)
    for r in range(len(bounds) - 1):
        lo, hi = bounds[r], bounds[r + 1]
        free = np.flatnonzero(~taken[slot[lo:hi]]) + lo
        if not len(free):
            continue
        own = owner[free]
        first = np.r_[True, own[1:] != own[:-1]]
        chosen = free[first]
        taken[slot[chosen]] = True
        flat[owner[chosen]] = pg[chosen]
    return match


# ----------------------------------------------------------------------------
# Metric data (the devkit's DetectionMetricData)
# ----------------------------------------------------------------------------
@dataclasses.dataclass
class MetricData:
    """Interpolated curves of one class at one threshold, each (101,)."""
    recall: np.ndarray
    precision: np.ndarray
    confidence: np.ndarray
    trans_err: np.ndarray
    vel_err: np.ndarray
    scale_err: np.ndarray
    orient_err: np.ndarray
    attr_err: np.ndarray

    @classmethod
    def no_predictions(cls) -> 'MetricData':
        ones = np.ones(NUM_RECALL_BINS)
        return cls(recall=np.linspace(0, 1, NUM_RECALL_BINS),
                   precision=np.zeros(NUM_RECALL_BINS),
                   confidence=np.zeros(NUM_RECALL_BINS),
                   trans_err=ones.copy(), vel_err=ones.copy(),
                   scale_err=ones.copy(), orient_err=ones.copy(),
                   attr_err=ones.copy())

    @property
    def max_recall_ind(self) -> int:
        """Last bin with non-zero confidence (0 when there is none)."""
        non_zero = np.nonzero(self.confidence)[0]
        return int(non_zero[-1]) if len(non_zero) else 0

    def serialize(self) -> dict:
        return {f.name: getattr(self, f.name).tolist()
                for f in dataclasses.fields(self)}


def cummean(x: np.ndarray) -> np.ndarray:
    """NaN-aware running mean; all-NaN -> ones (devkit ``cummean``)."""
    nan = np.isnan(x)
    if nan.all():
        return np.ones(len(x))
    sum_vals = np.nancumsum(x.astype(float))
    count_vals = np.cumsum(~nan)
    return np.divide(sum_vals, count_vals, out=np.zeros_like(sum_vals),
                     where=count_vals != 0)


def angle_diff(x: np.ndarray, y: np.ndarray, period: float) -> np.ndarray:
    """Signed smallest angle from ``y`` to ``x`` (devkit ``angle_diff``)."""
    diff = np.mod(x - y + period / 2, period) - period / 2
    return np.where(diff > np.pi, diff - 2 * np.pi, diff)


def tp_errors(gt: EvalBoxArrays, pred: EvalBoxArrays, gt_idx: np.ndarray,
              pred_idx: np.ndarray, class_name: str) -> Dict[str, np.ndarray]:
    """Per-match TP errors (the devkit's ``match_data``), each (M,)."""
    g_t, p_t = gt.translation[gt_idx], pred.translation[pred_idx]
    d = p_t[:, :2] - g_t[:, :2]
    trans = np.sqrt(d[:, 0] * d[:, 0] + d[:, 1] * d[:, 1])
    v = pred.velocity[pred_idx] - gt.velocity[gt_idx]
    vel = np.sqrt(v[:, 0] * v[:, 0] + v[:, 1] * v[:, 1])
    g_s, p_s = gt.size[gt_idx], pred.size[pred_idx]
    if (g_s <= 0).any() or (p_s <= 0).any():
        raise ValueError(f'{class_name}: box sizes must be > 0 (the devkit '
                         'asserts it for every matched pair)')
    inter = np.prod(np.minimum(g_s, p_s), axis=1)
    scale = 1 - inter / (np.prod(g_s, axis=1) + np.prod(p_s, axis=1) - inter)
    period = np.pi if class_name in HALF_PERIOD_CLASSES else 2 * np.pi
    orient = np.abs(angle_diff(gt.yaw[gt_idx], pred.yaw[pred_idx], period))
    g_a, p_a = gt.attribute[gt_idx], pred.attribute[pred_idx]
    attr = np.where(g_a == NO_ATTRIBUTE, np.nan, 1.0 - (g_a == p_a))
    return {'trans_err': trans, 'vel_err': vel, 'scale_err': scale,
            'orient_err': orient, 'attr_err': attr}


def class_metric_data(gt: EvalBoxArrays, pred: EvalBoxArrays,
                      class_name: str, order: np.ndarray,
                      match: np.ndarray) -> MetricData:
    """The devkit's ``accumulate`` for one class and threshold.

    Args:
        order: (K,) this class's prediction rows in visiting order.
        match: (K,) matched GT row of each, -1 = false positive.
    """
    label = DETECTION_NAMES.index(class_name)
    npos = int(np.count_nonzero(gt.label == label))
    is_tp = match >= 0
    if npos == 0 or not is_tp.any():
        return MetricData.no_predictions()
    tp = np.cumsum(is_tp).astype(float)
    fp = np.cumsum(~is_tp).astype(float)
    conf = pred.score[order]
    prec = tp / (fp + tp)
    rec = tp / float(npos)
    rec_interp = np.linspace(0, 1, NUM_RECALL_BINS)
    prec = np.interp(rec_interp, rec, prec, right=0)
    conf_interp = np.interp(rec_interp, rec, conf, right=0)
    errors = tp_errors(gt, pred, match[is_tp], order[is_tp], class_name)
    match_conf = conf[is_tp]
    resampled = {
        key: np.interp(conf_interp[::-1], match_conf[::-1],
                       cummean(value)[::-1])[::-1]
        for key, value in errors.items()}
    return MetricData(recall=rec_interp, precision=prec,
                      confidence=conf_interp, **resampled)


def calc_ap(md: MetricData, min_recall: float, min_precision: float) -> float:
    """Devkit ``calc_ap``: mean clipped precision past ``min_recall``."""
    prec = np.copy(md.precision)[round(100 * min_recall) + 1:]
    prec -= min_precision
    prec[prec < 0] = 0
    return float(np.mean(prec)) / (1.0 - min_precision)


def calc_tp(md: MetricData, min_recall: float, metric_name: str) -> float:
    """Devkit ``calc_tp``: mean error from past ``min_recall`` to max recall."""
    first_ind = round(100 * min_recall) + 1
    last_ind = md.max_recall_ind
    if last_ind < first_ind:
        return 1.0
    return float(np.mean(getattr(md, metric_name)[first_ind:last_ind + 1]))


# ----------------------------------------------------------------------------
# Summary (the devkit's DetectionMetrics)
# ----------------------------------------------------------------------------
@dataclasses.dataclass
class DetectionResult:
    """Per-class APs and TP errors plus the devkit's derived summary."""
    cfg: DetectionEvalConfig
    label_aps: Dict[str, Dict[float, float]]
    label_tp_errors: Dict[str, Dict[str, float]]
    metric_data: Dict[Tuple[str, float], MetricData]
    eval_time: float = 0.0

    @property
    def mean_dist_aps(self) -> Dict[str, float]:
        return {c: float(np.mean(list(d.values())))
                for c, d in self.label_aps.items()}

    @property
    def mean_ap(self) -> float:
        return float(np.mean(list(self.mean_dist_aps.values())))

    @property
    def tp_errors(self) -> Dict[str, float]:
        with np.errstate(all='ignore'):
            return {m: float(np.nanmean([self.label_tp_errors[c][m]
                                         for c in self.cfg.class_names]))
                    for m in TP_METRICS}

    @property
    def tp_scores(self) -> Dict[str, float]:
        return {m: max(0.0, 1.0 - e) for m, e in self.tp_errors.items()}

    @property
    def nd_score(self) -> float:
        total = self.cfg.mean_ap_weight * self.mean_ap + \
            float(np.sum(list(self.tp_scores.values())))
        return total / float(self.cfg.mean_ap_weight + len(TP_METRICS))

    def serialize(self) -> dict:
        """``metrics_summary.json`` content, the devkit's layout (without
        ``meta``, which the caller adds from the results file)."""
        return {'label_aps': {c: dict(d) for c, d in self.label_aps.items()},
                'mean_dist_aps': self.mean_dist_aps,
                'mean_ap': self.mean_ap,
                'label_tp_errors': {c: dict(d) for c, d in
                                    self.label_tp_errors.items()},
                'tp_errors': self.tp_errors,
                'tp_scores': self.tp_scores,
                'nd_score': self.nd_score,
                'eval_time': self.eval_time,
                'cfg': self.cfg.serialize()}

    def serialize_details(self) -> dict:
        """``metrics_details.json`` content (devkit layout)."""
        return {f'{c}:{th}': md.serialize()
                for (c, th), md in self.metric_data.items()}


def evaluate_boxes(gt: EvalBoxArrays, pred: EvalBoxArrays,
                   cfg: Optional[DetectionEvalConfig] = None,
                   bike_racks: Optional[BikeRacks] = None,
                   apply_filter: bool = True,
                   sample_tokens: Optional[Sequence[str]] = None
                   ) -> DetectionResult:
    """Full nuScenes detection evaluation of ``pred`` against ``gt``.

    Args:
        gt: GT boxes (score ignored), global frame.
        pred: predicted boxes, same sample indices as ``gt``, global frame.
        cfg: evaluation settings; ``detection_cvpr_2019`` by default.
        bike_racks: racks for the bicycle / motorcycle filter; None skips it.
        apply_filter: run :func:`filter_boxes` on both (False: the caller
            already filtered).
        sample_tokens: the token of each sample index (errors name the
            sample by its token, as the devkit does; default its index).
    """
    cfg = cfg or DetectionEvalConfig()
    start = time.time()
    check_max_boxes(pred, cfg, sample_tokens)
    if not np.isfinite(pred.score).all():
        raise ValueError('predicted detection scores must be finite')
    if apply_filter:
        gt = filter_boxes(gt, cfg, bike_racks)
        pred = filter_boxes(pred, cfg, bike_racks)
    match = match_boxes(gt, pred, cfg.dist_ths)
    order = prediction_order(pred)
    metric_data: Dict[Tuple[str, float], MetricData] = {}
    for name in cfg.class_names:
        cls_order = order[pred.label[order] == DETECTION_NAMES.index(name)]
        for t, th in enumerate(cfg.dist_ths):
            metric_data[(name, th)] = class_metric_data(
                gt, pred, name, cls_order, match[t, cls_order])
    label_aps: Dict[str, Dict[float, float]] = {}
    label_tp: Dict[str, Dict[str, float]] = {}
    for name in cfg.class_names:
        label_aps[name] = {
            th: calc_ap(metric_data[(name, th)], cfg.min_recall,
                        cfg.min_precision) for th in cfg.dist_ths}
        md = metric_data[(name, cfg.dist_th_tp)]
        label_tp[name] = {
            m: (float('nan') if m in UNDEFINED_TP_METRICS.get(name, ())
                else calc_tp(md, cfg.min_recall, m)) for m in TP_METRICS}
    return DetectionResult(cfg=cfg, label_aps=label_aps,
                           label_tp_errors=label_tp, metric_data=metric_data,
                           eval_time=time.time() - start)


def summary_to_flat(summary: dict) -> Dict[str, float]:
    """A devkit-layout ``metrics_summary`` -> flat metric dict for logging:
    ``mAP``, ``NDS``, ``mATE`` .. ``mAAE``, ``{cls}_AP``,
    ``{cls}_AP_dist_{th}``, ``{cls}_ATE`` .. ``{cls}_AAE``."""
    out: Dict[str, float] = {'mAP': float(summary['mean_ap']),
                             'NDS': float(summary['nd_score'])}
    for m, v in summary['tp_errors'].items():
        out[TP_METRIC_NAMES[m]] = float(v)
    for c, ap in summary['mean_dist_aps'].items():
        out[f'{c}_AP'] = float(ap)
    for c, d in summary['label_aps'].items():
        for th, ap in d.items():
            out[f'{c}_AP_dist_{float(th)}'] = float(ap)
    for c, d in summary['label_tp_errors'].items():
        for m, v in d.items():
            out[f'{c}_{TP_METRIC_NAMES[m][1:]}'] = float(v)
    return out


def format_summary_table(summary: dict) -> str:
    """The devkit's printed summary (mAP, TP errors, NDS, per-class table)."""
    lines: List[str] = [f"mAP: {summary['mean_ap']:.4f}"]
    for m, v in summary['tp_errors'].items():
        lines.append(f'{TP_METRIC_NAMES[m]}: {v:.4f}')
    lines.append(f"NDS: {summary['nd_score']:.4f}")
    lines.append(f"Eval time: {summary['eval_time']:.1f}s")
    lines.append('')
    lines.append('Per-class results:')
    lines.append('%-20s\t%-6s\t%-6s\t%-6s\t%-6s\t%-6s\t%-6s' % (
        'Object Class', 'AP', 'ATE', 'ASE', 'AOE', 'AVE', 'AAE'))
    tps = summary['label_tp_errors']
    for c, ap in summary['mean_dist_aps'].items():
        lines.append('%-20s\t%-6.3f\t%-6.3f\t%-6.3f\t%-6.3f\t%-6.3f\t%-6.3f' % (
            c, ap, tps[c]['trans_err'], tps[c]['scale_err'],
            tps[c]['orient_err'], tps[c]['vel_err'], tps[c]['attr_err']))
    return '\n'.join(lines)
