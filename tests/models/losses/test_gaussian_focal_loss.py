"""GaussianFocalLoss against the formula written out in float64 numpy."""
import numpy as np
import pytest
import torch

from iabev_plugin.models.losses import GaussianFocalLoss
from iabev_plugin.registry import MODELS


def _direct(pred, target, alpha=2.0, gamma=4.0, eps=1e-12):
    p, t = pred.astype(np.float64), target.astype(np.float64)
    out = np.where(t == 1,
                   -np.log(p + eps) * (1 - p) ** alpha,
                   -np.log(1 - p + eps) * p ** alpha * (1 - t) ** gamma)
    return out


def _inputs(seed=0):
    rng = np.random.default_rng(seed)
    pred = rng.uniform(0.01, 0.99, (2, 3, 8, 9)).astype(np.float32)
    target = rng.uniform(0, 0.95, (2, 3, 8, 9)).astype(np.float32)
    target[0, 1, 2, 3] = target[1, 2, 5, 5] = target[1, 0, 0, 0] = 1.0
    return pred, target


def test_matches_direct_formula_all_reductions():
    pred, target = _inputs()
    ref = _direct(pred, target)
    p, t = torch.from_numpy(pred), torch.from_numpy(target)
    loss = MODELS.build(dict(type='iabev.GaussianFocalLoss', reduction='none'))
    np.testing.assert_allclose(loss(p, t).numpy(), ref, rtol=1e-5, atol=1e-7)
    mean = GaussianFocalLoss(reduction='mean', loss_weight=2.0)
    assert float(mean(p, t)) == pytest.approx(2 * ref.mean(), rel=1e-5)
    assert float(mean(p, t, avg_factor=3.0)) == pytest.approx(
        2 * ref.sum() / 3.0, rel=1e-5)
    assert float(mean(p, t, reduction_override='sum')) == pytest.approx(
        2 * ref.sum(), rel=1e-5)
    w = np.random.default_rng(1).uniform(0, 1, pred.shape).astype(np.float32)
    assert float(mean(p, t, torch.from_numpy(w), avg_factor=3.0)) == \
        pytest.approx(2 * (ref * w).sum() / 3.0, rel=1e-5)


def test_peaks_and_background_behaviour():
    loss = GaussianFocalLoss(reduction='none')
    # A perfect prediction costs (almost) nothing, a confident miss a lot.
    t = torch.tensor([1.0, 0.0, 0.5])
    assert loss(torch.tensor([1.0, 0.0, 0.0]), t).abs().max() < 1e-6
    bad = loss(torch.tensor([0.01, 0.99, 0.99]), t)
    assert (bad > 0.2).all()
    # Gradient is finite even at the saturated ends thanks to eps.
    p = torch.tensor([0.0, 1.0, 0.3], requires_grad=True)
    loss(p, torch.tensor([1.0, 0.0, 0.2])).sum().backward()
    assert torch.isfinite(p.grad).all()


def test_bad_arguments():
    with pytest.raises(ValueError, match='reduction'):
        GaussianFocalLoss(reduction='avg')
    with pytest.raises(ValueError, match='match'):
        GaussianFocalLoss()(torch.zeros(3), torch.zeros(4))
