"""DepthMetric vs the metrics written out directly over all pixels at once."""
import numpy as np
import pytest
import torch
from mmengine.evaluator import Evaluator
from mmengine.structures import BaseDataElement

from iabev_plugin.registry import METRICS


def reference(pred, gt, box):
    """The paper's formulas over the concatenated valid pixels."""
    out = {}
    for tag, sel in (('', gt > 0), ('fg_', (gt > 0) & (box >= 0))):
        p, g = pred[sel].astype(np.float64), gt[sel].astype(np.float64)
        d = np.log(p) - np.log(g)
        out[f'{tag}SILog'] = 100 * np.sqrt(np.mean(d ** 2) - np.mean(d) ** 2)
        out[f'{tag}AbsRel'] = np.mean(np.abs(p - g) / g)
        out[f'{tag}SqRel'] = np.mean((p - g) ** 2 / g)
        out[f'{tag}log10'] = np.mean(np.abs(np.log10(p) - np.log10(g)))
        out[f'{tag}RMSE'] = np.sqrt(np.mean((p - g) ** 2))
        out[f'{tag}num_pixels'] = int(sel.sum())
    return out


def random_sample(rng, n=3, h=16, w=24):
    gt = rng.uniform(1, 60, (n, h, w)).astype(np.float32)
    gt[rng.random((n, h, w)) < 0.7] = 0                      # sparse LiDAR
    box = np.where(rng.random((n, h, w)) < 0.3,
                   rng.integers(0, 5, (n, h, w)), -1).astype(np.int64)
    # Errors grow with depth and differ between foreground and background.
    pred = gt * np.exp(rng.normal(0.05, 0.2, (n, h, w))) + \
        rng.uniform(0, 1, (n, h, w))
    pred = np.where(gt > 0, pred, rng.uniform(1, 60, (n, h, w)))
    return pred.astype(np.float32), gt, box


def test_depth_metric_matches_direct_formula():
    rng = np.random.default_rng(0)
    samples = [random_sample(rng) for _ in range(5)]
    metric = METRICS.build(dict(type='iabev.DepthMetric'))
    evaluator = Evaluator(metric)
    for i in range(0, 5, 2):                # batches of 2, 2, 1
        evaluator.process([BaseDataElement(
            pred_depth=torch.from_numpy(p), gt_depth=torch.from_numpy(g),
            gt_depth_box=torch.from_numpy(b)) for p, g, b in samples[i:i + 2]])
    got = evaluator.evaluate(len(samples))
    ref = reference(*(np.stack([s[k] for s in samples]) for k in range(3)))
    assert set(got) == {f'depth/{k}' for k in ref}
    for k, v in ref.items():
        assert got[f'depth/{k}'] == pytest.approx(v, rel=1e-9), k
    # Pixel-weighted, not the mean of per-image values.
    per_image = np.mean([reference(*s)['SILog'] for s in samples])
    assert abs(per_image - ref['SILog']) > 1e-3
    assert ref['fg_num_pixels'] < ref['num_pixels']


def test_depth_metric_rejects_bad_shapes():
    metric = METRICS.build(dict(type='iabev.DepthMetric'))
    with pytest.raises(ValueError, match='gt_depth_box'):
        metric.process(None, [{'pred_depth': np.ones((2, 4, 4)),
                               'gt_depth': np.ones((2, 4, 4)),
                               'gt_depth_box': np.ones((2, 4, 5))}])
    with pytest.raises(KeyError, match='pred_depth'):
        metric.process(None, [{'gt_depth': np.ones((2, 4, 4))}])


def test_constant_baseline_scores_the_mean_predictor():
    """const_* keys equal the metrics of a prediction that is the mean GT
    depth everywhere, computed directly."""
    import numpy as np
    import torch

    from iabev_plugin.evaluation import DepthMetric

    rng = np.random.default_rng(3)
    samples, all_gt, all_fg = [], [], []
    for _ in range(3):
        gt = np.where(rng.random((2, 5, 7)) < 0.4, rng.uniform(2, 50, (2, 5, 7)), 0)
        box = np.where(rng.random((2, 5, 7)) < 0.3, 1, -1)
        pred = rng.uniform(2, 50, (2, 5, 7))
        samples.append(dict(pred_depth=torch.tensor(pred), gt_depth=torch.tensor(gt),
                            gt_depth_box=torch.tensor(box)))
        all_gt.append(gt[gt > 0])
        all_fg.append(box[gt > 0] >= 0)
    metric = DepthMetric(constant_baseline=True)
    metric.process(None, samples)
    out = metric.compute_metrics(metric.results)
    g = np.concatenate(all_gt)
    fg = np.concatenate(all_fg)
    c = g.mean()
    assert abs(out['const_depth'] - c) < 1e-5
    assert abs(out['const_AbsRel'] - np.mean(np.abs(c - g) / g)) < 1e-6
    assert abs(out['const_RMSE'] - np.sqrt(np.mean((c - g) ** 2))) < 1e-5
    gf = g[fg]
    assert abs(out['const_fg_AbsRel'] - np.mean(np.abs(c - gf) / gf)) < 1e-6
    # the model's own numbers are still there and differ from the baseline
    assert out['AbsRel'] != out['const_AbsRel']
