"""Depth BCE loss: min-pool against a loop, targets against BEVDepth's own
label code (re-written here), the loss against numpy, float32 under autocast,
saturated and empty cases, and a loss that falls when a DepthNet trains."""
import numpy as np
import pytest
import torch
import torch.nn.functional as F

from iabev_plugin.models.depth import DepthNet
from iabev_plugin.models.losses import (DepthBCELoss, depth_bce_loss,
                                        depth_bin_targets, downsample_depth_min)
from iabev_plugin.registry import MODELS
from iabev_plugin.structures.depth_bins import num_depth_bins

TINY_BINS = (2.0, 6.0, 1.0)  # 4 bins


def _sparse_depth(m, h, w, max_depth, seed=0, density=0.3):
    g = torch.Generator().manual_seed(seed)
    depth = torch.rand(m, h, w, generator=g) * max_depth
    return depth * (torch.rand(m, h, w, generator=g) < density)


def bevdepth_targets(gt, ds, dbound):
    """BEVDepth's ``get_downsampled_gt_depth`` (its algorithm, re-typed)."""
    bn, h, w = gt.shape
    d = int((dbound[1] - dbound[0]) / dbound[2])
    g = gt.view(bn, h // ds, ds, w // ds, ds, 1).permute(0, 1, 3, 5, 2, 4)
    g = g.contiguous().view(-1, ds * ds)
    g = torch.where(g == 0.0, 1e5 * torch.ones_like(g), g)
    g = torch.min(g, dim=-1).values.view(bn, h // ds, w // ds)
    g = (g - (dbound[0] - dbound[2])) / dbound[2]
    g = torch.where((g < d + 1) & (g >= 0.0), g, torch.zeros_like(g))
    return F.one_hot(g.long(), num_classes=d + 1).view(-1, d + 1)[:, 1:].float()


def test_min_pool_equals_loop():
    gt = _sparse_depth(3, 8, 12, 60.0, density=0.05)
    got = downsample_depth_min(gt, 4)
    ref = torch.zeros(3, 2, 3)
    for m in range(3):
        for i in range(2):
            for j in range(3):
                patch = gt[m, 4 * i:4 * i + 4, 4 * j:4 * j + 4]
                vals = [v for v in patch.flatten().tolist() if v > 0]
                ref[m, i, j] = min(vals) if vals else 0.0
    assert (ref == 0).any() and (ref > 0).any()
    torch.testing.assert_close(got, ref)


def test_targets_equal_bevdepth_labels():
    gt = _sparse_depth(4, 32, 48, 70.0, seed=1, density=0.05)
    target, valid = depth_bin_targets(gt, (2.0, 58.0, 0.5), downsample=16)
    assert target.shape == (4, 112, 2, 3)
    ref = bevdepth_targets(gt, 16, (2.0, 58.0, 0.5))
    torch.testing.assert_close(target.permute(0, 2, 3, 1).reshape(-1, 112), ref)
    torch.testing.assert_close(valid.flatten(), ref.sum(1) > 0)


def _numpy_loss(logits, gt, bins, ds):
    """Direct float64 BCE of softmax(logits) against one-hot bins."""
    logits = logits.double().numpy()
    gt = gt.numpy()
    m, d, h, w = logits.shape
    start, _, step = bins
    p = np.exp(logits - logits.max(1, keepdims=True))
    p /= p.sum(1, keepdims=True)
    total, count = 0.0, 0
    for a in range(m):
        for i in range(h):
            for j in range(w):
                patch = gt[a, i * ds:(i + 1) * ds, j * ds:(j + 1) * ds]
                patch = patch[patch > 0]
                if patch.size == 0:
                    continue
                k = int(np.floor((patch.min() - start) / step))
                if not 0 <= k < d:
                    continue
                y = np.zeros(d)
                y[k] = 1.0
                q = p[a, :, i, j]
                total += -(y * np.log(q) + (1 - y) * np.log(1 - q)).sum()
                count += 1
    return total / max(count, 1), count


def test_loss_equals_numpy_bce():
    # cells (2 x 2 pixels): a nearest point in every bin, one cell beyond the
    # range, one out of range below, two empty
    gt = torch.zeros(2, 4, 4)
    gt[0, 0, 0], gt[0, 1, 1] = 2.3, 4.9       # cell (0, 0, 0): min 2.3 -> bin 0
    gt[0, 0, 2] = 3.7                         # cell (0, 0, 1): bin 1
    gt[0, 3, 0], gt[0, 2, 1] = 5.5, 4.2       # cell (0, 1, 0): min 4.2 -> bin 2
    gt[0, 3, 3] = 5.99                        # cell (0, 1, 1): bin 3
    gt[1, 0, 0] = 6.5                         # cell (1, 0, 0): beyond the range
    gt[1, 1, 3] = 1.2                         # cell (1, 0, 1): below the range
    logits = torch.randn(2, 4, 2, 2, generator=torch.Generator().manual_seed(3)) * 2
    ref, count = _numpy_loss(logits, gt, TINY_BINS, 2)
    assert count == 4
    got = depth_bce_loss(logits, gt, TINY_BINS, downsample=2)
    assert got.dtype == torch.float32
    assert got.item() == pytest.approx(ref, rel=1e-5)
    probs = depth_bce_loss(logits.softmax(1), gt, TINY_BINS, downsample=2,
                           pred_type='probs')
    assert probs.item() == pytest.approx(ref, rel=1e-5)
    module = MODELS.build(dict(type='iabev.DepthBCELoss', loss_weight=3.0,
                               depth_bins=TINY_BINS, downsample=2))
    assert module(logits, gt.view(1, 2, 4, 4)).item() == pytest.approx(3 * ref, rel=1e-5)


def test_float32_under_bf16_autocast():
    gt = _sparse_depth(2, 8, 8, 7.0, seed=4, density=0.5)
    conv = torch.nn.Conv2d(3, 4, 1)
    x = torch.randn(2, 3, 2, 2)
    loss_fn = DepthBCELoss(loss_weight=1.0, depth_bins=TINY_BINS, downsample=4)
    with torch.autocast(device_type='cpu', dtype=torch.bfloat16):
        logits = conv(x)
        loss = loss_fn(logits, gt)
    assert logits.dtype == torch.bfloat16
    assert loss.dtype == torch.float32
    ref = loss_fn(logits.detach().float(), gt)
    assert loss.item() == pytest.approx(ref.item(), rel=1e-6)
    loss.backward()
    assert conv.weight.grad is not None and torch.isfinite(conv.weight.grad).all()


def test_saturated_and_empty_cases_stay_finite():
    gt = torch.zeros(1, 4, 4)
    gt[0, 0, 0] = 3.5  # bin 1 in the first cell
    logits = torch.zeros(1, 4, 2, 2, requires_grad=True)
    with torch.no_grad():
        logits[0, 3] = 1000.0   # a confidently wrong, saturated softmax
    loss = depth_bce_loss(logits, gt, TINY_BINS, downsample=2)
    loss.backward()
    assert torch.isfinite(loss) and loss.item() > 100
    assert torch.isfinite(logits.grad).all() and logits.grad[0, 1, 0, 0] < 0
    empty = torch.randn(1, 4, 2, 2, requires_grad=True)
    loss = depth_bce_loss(empty, torch.zeros(1, 4, 4), TINY_BINS, downsample=2)
    loss.backward()
    assert loss.item() == 0.0 and torch.all(empty.grad == 0)


def test_shape_checks():
    with pytest.raises(ValueError, match='gt_depth'):
        depth_bce_loss(torch.zeros(2, 4, 2, 2), torch.zeros(2, 8, 8), TINY_BINS, 2)
    with pytest.raises(ValueError, match='bins'):
        depth_bce_loss(torch.zeros(2, 5, 2, 2), torch.zeros(2, 4, 4), TINY_BINS, 2)
    with pytest.raises(ValueError, match='multiple'):
        downsample_depth_min(torch.zeros(1, 5, 4), 2)


@pytest.mark.main_pass_only(reason='a training trend: its margin dwarfs '
                            'kernel rounding; the AVX2 / thread passes '
                            'add nothing')
def test_loss_falls_when_depth_net_trains():
    torch.manual_seed(0)
    bins, ds = (2.0, 10.0, 1.0), 4
    net = DepthNet(in_channels=8, mid_channels=16, context_channels=4,
                   depth_channels=num_depth_bins(bins))
    loss_fn = DepthBCELoss(depth_bins=bins, downsample=ds)
    x = torch.randn(4, 8, 4, 6)
    mlp_input = torch.randn(2, 2, 27)
    gt = _sparse_depth(4, 16, 24, 10.0, seed=5, density=0.3)
    opt = torch.optim.Adam(net.parameters(), lr=3e-3)
    losses = []
    for _ in range(25):
        loss = loss_fn(net(x, mlp_input)['depth_logits'], gt)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    assert np.mean(losses[-5:]) < 0.6 * losses[0]
