"""InstanceDepthLoss: the paper's equations against a per-object Python loop,
the max-vote target on hand-made outliers and ties, in-box point selection,
gradcheck in float64, empty cases, autocast, and a loss that falls."""
import math
from collections import Counter

import numpy as np
import pytest
import torch

from iabev_plugin.structures.object_pixels import ObjectPixels
from iabev_plugin.models.losses import InstanceDepthLoss
from iabev_plugin.models.losses.instance_depth_loss import (
    instance_depth_loss, max_vote_depth, object_cell_depth)
from iabev_plugin.registry import MODELS

BINS = (2.0, 58.0, 0.5)
TINY_BINS = (2.0, 6.0, 1.0)   # 4 bins, centres 2.5 .. 5.5


def make_objects(owner, gt_index, stride):
    """ObjectPixels from a dense (M, h, w) owner map (-1 background)."""
    owner = torch.as_tensor(owner)
    m, h, w = owner.shape
    flat = owner.reshape(-1)
    pixel_index = (flat >= 0).nonzero()[:, 0]
    object_id = flat[pixel_index]
    o = len(gt_index)
    image = torch.zeros(o, dtype=torch.int64)
    image[object_id] = pixel_index // (h * w)
    return ObjectPixels(
        m, (h, w), stride, pixel_index=pixel_index, object_id=object_id,
        image_index=image, label=torch.zeros(o, dtype=torch.int64),
        group=torch.zeros(o, dtype=torch.int64), box_hw=torch.ones(o, 2),
        box=torch.zeros(o, 4), score=torch.ones(o),
        gt_index=torch.as_tensor(gt_index, dtype=torch.int64)).validate()


def random_case(seed, m=3, h=4, w=5, stride=4, num_obj=7):
    g = torch.Generator().manual_seed(seed)
    owner = torch.full((m, h, w), -1, dtype=torch.int64)
    for o in range(num_obj):
        i = int(torch.randint(0, m, (1,), generator=g))
        cells = torch.randperm(h * w, generator=g)[:int(
            torch.randint(1, 6, (1,), generator=g))]
        owner[i].view(-1)[cells] = o
    present = sorted(set(owner[owner >= 0].tolist()))
    remap = torch.full((num_obj,), -1, dtype=torch.int64)
    remap[present] = torch.arange(len(present))
    owner = torch.where(owner >= 0, remap[owner.clamp(min=0)], owner)
    gt_index = torch.randint(-1, 3, (len(present),), generator=g)
    hh, ww = h * stride, w * stride
    depth = 1.0 + torch.rand(m, hh, ww, generator=g) * 64.0  # some < 2, >= 58
    depth = depth * (torch.rand(m, hh, ww, generator=g) < 0.35)
    box = torch.randint(-1, 3, (m, hh, ww), generator=g)
    # the first object gets no LiDAR point at all
    cells = (owner == 0).nonzero()
    for i, y, x in cells.tolist():
        depth[i, y * stride:(y + 1) * stride, x * stride:(x + 1) * stride] = 0
    logits = torch.randn(m, int((BINS[1] - BINS[0]) / BINS[2]), h, w,
                         generator=g) * 2.0
    return make_objects(owner, gt_index, stride), logits, depth, box


def loss_by_loop(logits, objects, depth, box, bins, match_gt_box,
                 rel_reading='as_printed', unit='metre', penalty='square',
                 delta=1.0):
    """The paper's equations, object by object, pixel by pixel (float64)."""
    start, stop, step = bins
    d = logits.shape[1]
    centres = np.array([start + (k + 0.5) * step for k in range(d)])
    h, w = objects.feat_hw
    s = objects.stride
    abs_terms, rel_terms = [], []
    for o in range(objects.num_objects):
        gt_box = int(objects.gt_index[o])
        gts, preds = [], []
        for p in (objects.object_id == o).nonzero()[:, 0].tolist():
            img, cell = divmod(int(objects.pixel_index[p]), h * w)
            y, x = divmod(cell, w)
            dd = depth[img, y * s:(y + 1) * s, x * s:(x + 1) * s].double()
            bb = box[img, y * s:(y + 1) * s, x * s:(x + 1) * s]
            ok = (bb == gt_box) if (match_gt_box and gt_box >= 0) else bb >= 0
            vals = dd[ok & (dd > 0)]
            if not len(vals):
                continue
            v = float(vals.min())
            if not start <= v < stop:
                continue
            prob = torch.softmax(logits[img, :, y, x].double(), 0).numpy()
            gts.append(v)
            preds.append(float((prob * centres).sum()))
        if not gts:
            continue
        votes = Counter(int(math.floor((v - start) / step)) for v in gts)
        top = max(votes.values())
        best = min(k for k, c in votes.items() if c == top)
        d_gt = np.mean([v for v in gts
                        if int(math.floor((v - start) / step)) == best])
        gts, preds = np.array(gts), np.array(preds)
        scale = 1.0
        if unit == 'bin':
            gts, preds, d_gt = gts / step, preds / step, d_gt / step
        elif unit == 'log':
            gts, preds, d_gt = np.log(gts), np.log(preds), math.log(d_gt)
        elif unit == 'relative':
            scale = d_gt

        def pen(r):
            r = r / scale
            if penalty == 'square':
                return r ** 2
            if penalty == 'l1':
                return np.abs(r)
            a = np.abs(r)
            return np.where(a < delta, 0.5 * r ** 2, delta * (a - 0.5 * delta))

        abs_terms.append(np.mean(pen(d_gt - preds)))
        ref = d_gt if rel_reading == 'as_printed' else preds.mean()
        rel_terms.append(np.mean(pen((ref - preds) - (d_gt - gts))))
    if not abs_terms:
        return 0.0, 0.0, 0
    return float(np.mean(abs_terms)), float(np.mean(rel_terms)), len(abs_terms)


@pytest.mark.parametrize('match_gt_box', [True, False])
@pytest.mark.parametrize('seed', [0, 1, 2])
def test_losses_equal_per_object_loop(seed, match_gt_box):
    objects, logits, depth, box = random_case(seed)
    loss = InstanceDepthLoss(BINS, match_gt_box=match_gt_box)
    got = loss(logits, objects, depth, box)
    ref_abs, ref_rel, n_used = loss_by_loop(logits, objects, depth, box, BINS,
                                            match_gt_box)
    assert 0 < n_used < objects.num_objects   # some objects have no depth
    assert got['loss_abs'].item() == pytest.approx(0.5 * ref_abs, rel=1e-5)
    assert got['loss_rel'].item() == pytest.approx(2.0 * ref_rel, rel=1e-5)
    # (B, N, H, W) maps are accepted too
    again = loss(logits, objects, depth.view(1, *depth.shape),
                 box.view(1, *box.shape))
    # the same elements in the same order through the same kernels: bitwise
    assert torch.equal(again['loss_abs'], got['loss_abs'])


def test_max_vote_discards_outliers_and_breaks_ties_to_the_nearer_bin():
    # object 0: five points in [20, 20.5) and two calibration outliers at 45 m
    # object 1: two votes in bin [10, 10.5) and two in [30, 30.5) -> nearer
    # object 2: only out-of-range depths -> no target
    # object 3: one in-range point among out-of-range ones
    depth = torch.tensor([20.05, 45.1, 20.1, 20.2, 20.3, 45.2, 20.45,
                          30.2, 10.1, 30.4, 10.3,
                          1.5, 58.0, 70.0,
                          1.0, 33.3, 99.0])
    obj = torch.tensor([0, 0, 0, 0, 0, 0, 0, 1, 1, 1, 1, 2, 2, 2, 3, 3, 3])
    target, count = max_vote_depth(depth, obj, torch.ones(17, dtype=bool), 4,
                                   BINS)
    assert target[0].item() == pytest.approx(np.mean([20.05, 20.1, 20.2, 20.3,
                                                      20.45]))
    assert target[1].item() == pytest.approx(10.2)
    assert target[3].item() == pytest.approx(33.3)
    assert count.tolist() == [7, 4, 0, 1]
    assert target[2].item() == 0.0
    # the valid mask removes voters: without the 20 m points the outliers win
    valid = torch.ones(17, dtype=bool)
    valid[[0, 2, 3, 4, 6]] = False
    target, count = max_vote_depth(depth, obj, valid, 4, BINS)
    assert target[0].item() == pytest.approx(45.15)
    assert count[0].item() == 2


def test_outlier_case_through_the_loss():
    """Seven cells of one object, one point each; uniform logits make every
    prediction the mean bin centre (30 m)."""
    depths = [20.05, 20.1, 20.2, 20.3, 20.45, 45.1, 45.2]
    s = 2
    owner = torch.full((1, 1, 7), 0)
    depth = torch.zeros(1, s, 7 * s)
    box = torch.full((1, s, 7 * s), -1)
    for j, v in enumerate(depths):
        depth[0, 1, j * s] = v
        box[0, 1, j * s] = 4
    objects = make_objects(owner, [4], s)
    logits = torch.zeros(1, 112, 1, 7, requires_grad=True)
    out = InstanceDepthLoss(BINS)(logits, objects, depth, box)
    d_gt = np.mean(depths[:5])
    assert out['loss_abs'].item() == pytest.approx(0.5 * (d_gt - 30.0) ** 2,
                                                   rel=1e-5)
    assert out['loss_rel'].item() == pytest.approx(
        2.0 * np.mean((np.array(depths) - 30.0) ** 2), rel=1e-5)
    (out['loss_abs'] + out['loss_rel']).backward()
    assert torch.isfinite(logits.grad).all() and logits.grad.abs().sum() > 0


def test_in_box_point_selection():
    """One cell: a non-box point at 3 m, a point of box 1 at 8 m and of box
    0 (the object's) at 12 m."""
    depth = torch.zeros(1, 4, 4)
    box = torch.full((1, 4, 4), -1)
    depth[0, 0, 0], box[0, 0, 0] = 3.0, -1
    depth[0, 1, 1], box[0, 1, 1] = 8.0, 1
    depth[0, 2, 2], box[0, 2, 2] = 12.0, 0
    own = make_objects(torch.zeros(1, 1, 1, dtype=torch.int64), [0], 4)
    unknown = make_objects(torch.zeros(1, 1, 1, dtype=torch.int64), [-1], 4)
    assert object_cell_depth(own, depth, box, True).tolist() == [12.0]
    assert object_cell_depth(own, depth, box, False).tolist() == [8.0]
    assert object_cell_depth(unknown, depth, box, True).tolist() == [8.0]
    other = make_objects(torch.zeros(1, 1, 1, dtype=torch.int64), [2], 4)
    assert object_cell_depth(other, depth, box, True).tolist() == [0.0]


def test_gradcheck_float64():
    g = torch.Generator().manual_seed(5)
    owner = torch.tensor([[[0, 0, -1], [1, 1, 1]], [[-1, 2, 2], [3, -1, 2]]])
    objects = make_objects(owner, [0, -1, 1, 0], 2)
    depth = (2.0 + 4.0 * torch.rand(2, 4, 6, generator=g)) * \
        (torch.rand(2, 4, 6, generator=g) < 0.6)
    box = torch.randint(-1, 2, (2, 4, 6), generator=g)
    logits = torch.randn(2, 4, 2, 3, generator=g, dtype=torch.float64,
                         requires_grad=True)
    n_used = loss_by_loop(logits.detach(), objects, depth, box, TINY_BINS,
                          True)[2]
    assert n_used >= 2

    def fn(x):
        return instance_depth_loss(x, objects, depth, box, TINY_BINS, True)

    out = fn(logits)
    assert out[0].dtype == torch.float64
    assert torch.autograd.gradcheck(fn, (logits,), eps=1e-6, atol=1e-6)


def test_empty_and_depthless_cases_give_zero_losses_with_gradients():
    loss = InstanceDepthLoss(BINS)
    logits = torch.randn(2, 112, 2, 3, requires_grad=True)
    depth = torch.rand(2, 8, 12) * 50
    box = torch.zeros(2, 8, 12, dtype=torch.int64)
    no_depth = make_objects(torch.tensor([[[0, 0, -1], [1, -1, -1]],
                                          [[-1] * 3, [-1] * 3]]), [0, 0], 4)
    cases = [(ObjectPixels.empty(2, (2, 3), 4), depth, box),
             (no_depth, torch.zeros_like(depth), box),
             (no_depth, depth, torch.full_like(box, -1)),
             (no_depth, depth + 60.0, box)]              # out of range
    for objects, d, b in cases:
        out = loss(logits, objects, d, b)
        total = out['loss_abs'] + out['loss_rel']
        assert out['loss_abs'].item() == 0.0 and out['loss_rel'].item() == 0.0
        assert total.requires_grad
        logits.grad = None
        total.backward()
        assert logits.grad is not None and (logits.grad == 0).all()


def test_float32_under_autocast():
    objects, logits, depth, box = random_case(3)
    ref = InstanceDepthLoss(BINS)(logits.bfloat16().float(), objects, depth,
                                  box)
    with torch.autocast('cpu', dtype=torch.bfloat16):
        got = InstanceDepthLoss(BINS)(logits.bfloat16(), objects, depth, box)
    for key in ('loss_abs', 'loss_rel'):
        assert got[key].dtype == torch.float32
        assert got[key].item() == pytest.approx(ref[key].item(), rel=1e-6)


def test_loss_falls_when_fitting_logits():
    objects, logits, depth, box = random_case(4)
    logits = logits.clone().requires_grad_(True)
    loss = MODELS.build(dict(type='iabev.InstanceDepthLoss'))
    opt = torch.optim.Adam([logits], lr=0.2)
    first = None
    for _ in range(40):
        out = loss(logits, objects, depth, box)
        total = out['loss_abs'] + out['loss_rel']
        first = total.item() if first is None else first
        opt.zero_grad()
        total.backward()
        opt.step()
    assert total.item() < 0.2 * first


def test_bad_shapes_raise():
    objects, logits, depth, box = random_case(0)
    loss = InstanceDepthLoss(BINS)
    with pytest.raises(ValueError, match='depth_logits'):
        loss(logits[:, :100], objects, depth, box)
    with pytest.raises(ValueError, match='depth_logits'):
        loss(logits[:2], objects, depth, box)
    with pytest.raises(ValueError, match='gt_depth'):
        loss(logits, objects, depth[:, :8], box)
    with pytest.raises(ValueError, match='gt_depth_box'):
        loss(logits, objects, depth, box.float())


@pytest.mark.parametrize('rel_reading', ['as_printed', 'instance_offset'])
@pytest.mark.parametrize('unit', ['metre', 'bin'])
def test_readings_equal_per_object_loop(rel_reading, unit):
    objects, logits, depth, box = random_case(4)
    loss = InstanceDepthLoss(BINS, rel_reading=rel_reading, unit=unit)
    got = loss(logits, objects, depth, box)
    ref_abs, ref_rel, _ = loss_by_loop(logits, objects, depth, box, BINS, True,
                                       rel_reading, unit)
    assert got['loss_abs'].item() == pytest.approx(0.5 * ref_abs, rel=1e-5)
    assert got['loss_rel'].item() == pytest.approx(2.0 * ref_rel, rel=1e-5)


def test_as_printed_rel_is_a_per_pixel_error_and_offset_ignores_a_shift():
    """As printed, L_rel reduces to (D_gt - D̂)^2: a constant shift of the
    whole object costs it; the instance-offset reading is shift-invariant."""
    objects, logits, depth, box = random_case(5)
    # depths inside [10, 40) m so that a 4 m shift (8 bins) keeps every point
    # in range and in the same vote pattern
    depth = torch.where(depth > 0, 10.0 + depth % 30.0, depth)
    shifted = torch.where(depth > 0, depth + 4.0, depth)
    for reading, invariant in (('as_printed', False), ('instance_offset', True)):
        loss = InstanceDepthLoss(BINS, rel_reading=reading,
                                 loss_abs_weight=1.0, loss_rel_weight=1.0)
        a = loss(logits, objects, depth, box)['loss_rel'].item()
        b = loss(logits, objects, shifted, box)['loss_rel'].item()
        if invariant:
            assert b == pytest.approx(a, rel=1e-4, abs=1e-6)
        else:
            assert abs(b - a) > 1.0
    with pytest.raises(ValueError, match='rel_reading'):
        InstanceDepthLoss(BINS, rel_reading='relative')


@pytest.mark.parametrize('rel_reading', ['as_printed', 'instance_offset'])
@pytest.mark.parametrize('unit,penalty', [
    ('relative', 'square'), ('log', 'square'), ('metre', 'huber'),
    ('metre', 'l1'), ('relative', 'huber'), ('log', 'l1')])
def test_error_units_and_penalties_equal_per_object_loop(rel_reading, unit,
                                                         penalty):
    objects, logits, depth, box = random_case(6)
    delta = 0.7 if unit == 'metre' else 0.05
    loss = InstanceDepthLoss(BINS, rel_reading=rel_reading, unit=unit,
                             penalty=penalty, huber_delta=delta)
    got = loss(logits, objects, depth, box)
    ref_abs, ref_rel, _ = loss_by_loop(logits, objects, depth, box, BINS, True,
                                       rel_reading, unit, penalty, delta)
    assert got['loss_abs'].item() == pytest.approx(0.5 * ref_abs, rel=1e-5)
    assert got['loss_rel'].item() == pytest.approx(2.0 * ref_rel, rel=1e-5)


def test_relative_and_robust_errors_bound_the_far_objects_gradient():
    """In metres squared, a far object's error dominates the gradient; a
    relative error weighs errors by depth and Huber / L1 bound them."""
    objects, logits, depth, box = random_case(7)
    grads = {}
    for unit, penalty in (('metre', 'square'), ('relative', 'square'),
                          ('metre', 'huber'), ('metre', 'l1')):
        x = logits.clone().requires_grad_()
        out = InstanceDepthLoss(BINS, unit=unit, penalty=penalty)(
            x, objects, depth, box)
        (out['loss_abs'] + out['loss_rel']).backward()
        grads[(unit, penalty)] = float(x.grad.norm())
    base = grads[('metre', 'square')]
    for key, g in grads.items():
        assert g > 0, key
        if key != ('metre', 'square'):
            assert g < 0.2 * base, (key, g, base)
    with pytest.raises(ValueError, match='penalty'):
        InstanceDepthLoss(BINS, penalty='cauchy')
    with pytest.raises(ValueError, match='unit'):
        InstanceDepthLoss(BINS, unit='feet')
