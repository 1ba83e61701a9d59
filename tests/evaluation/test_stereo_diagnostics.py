"""Stereo diagnostics against numbers worked out by hand on a small case."""

import pytest
import torch

from iabev_plugin.evaluation.stereo_diagnostics import StereoDiagnostics
from iabev_plugin.structures.object_pixels import ObjectPixels

BINS = (2.0, 42.0, 1.0)   # 40 bins, centres 2.5 .. 41.5


def _case():
    """One sample, 2 cameras, 1x2 cells of stride 2; object 0 (GT box 0,
    static) owns cells (cam 0, x 0) and (cam 0, x 1), object 1 (GT box 1,
    moving) owns (cam 1, x 0); cell (cam 1, x 1) is background."""
    objects = ObjectPixels(
        2, (1, 2), 2, pixel_index=torch.tensor([0, 1, 2]),
        object_id=torch.tensor([0, 0, 1]), image_index=torch.tensor([0, 1]),
        label=torch.zeros(2, dtype=torch.long),
        group=torch.zeros(2, dtype=torch.long), box_hw=torch.ones(2, 2),
        box=torch.zeros(2, 4), score=torch.ones(2),
        gt_index=torch.tensor([0, 1])).validate()
    depth = torch.zeros(2, 2, 4)
    box = torch.full((2, 2, 4), -1)
    depth[0, 0, 0], box[0, 0, 0] = 10.0, 0       # cell 0: d = 10
    depth[0, 1, 3], box[0, 1, 3] = 20.0, 0       # cell 1: d = 20
    depth[0, 1, 2], box[0, 1, 2] = 25.0, 1       # another box's point: ignored
    depth[1, 0, 1], box[1, 0, 1] = 30.0, 1       # cell 2: d = 30
    # round 0 covers all three cells over [2.5, 41.5]; cell 0 settles; round 1
    # covers cells 1, 2 over [15, 25] (cell 2's d = 30 lies outside: a miss)
    record = [dict(object_pixel=torch.tensor([0, 1, 2]),
                   hypotheses=torch.linspace(2.5, 41.5, 12).expand(3, 12),
                   filtered=torch.tensor([True, False, False])),
              dict(object_pixel=torch.tensor([1, 2]),
                   hypotheses=torch.linspace(15.0, 25.0, 20).expand(2, 20),
                   filtered=torch.tensor([True, False]))]
    stereo = dict(mu=torch.tensor([11.0, 20.0, 24.0]),
                  sigma=torch.tensor([0.5, 0.8, 3.0]),
                  final_round=torch.tensor([0, 1, 1]), record=record)
    # mono logits: one-hot-ish at bin 9 (9.5 m) everywhere; final: bin 19
    mono = torch.full((2, 40, 1, 2), -50.0)
    mono[:, 7] = 50.0
    final = torch.full((2, 40, 1, 2), -50.0)
    final[:, 19] = 50.0
    out = dict(objects=objects, stereo=stereo, mono_logits=mono,
               depth_logits=final)
    velocity = [torch.tensor([[0.0, 0.0], [5.0, 0.0]])]
    return out, depth, box, velocity


def test_numbers_by_hand():
    out, depth, box, vel = _case()
    diag = StereoDiagnostics(BINS)
    diag.update(out, depth, box, vel, num_cams=2)
    res = diag.compute()
    d = [10.0, 20.0, 30.0]
    mu = [11.0, 20.0, 24.0]
    a = res['all']
    assert a['cells'] == 3
    assert a['mu_AbsRel'] == pytest.approx(sum(abs(m - g) / g
                                               for m, g in zip(mu, d)) / 3)
    assert a['range_miss'] == pytest.approx(1 / 3)
    assert a['settled_round_0'] == pytest.approx(1 / 3)
    assert a['settled_round_1'] == pytest.approx(1 / 3)
    assert a['unsettled'] == pytest.approx(1 / 3)
    assert a['mono_AbsRel'] == pytest.approx(sum(abs(9.5 - g) / g
                                                 for g in d) / 3, rel=1e-5)
    assert a['final_AbsRel'] == pytest.approx(sum(abs(21.5 - g) / g
                                                  for g in d) / 3, rel=1e-5)
    assert a['median_sigma'] == pytest.approx(0.8)
    assert res['static']['cells'] == 2 and res['moving']['cells'] == 1
    assert res['moving']['range_miss'] == 1.0
    assert res['static']['mu_AbsRel'] == pytest.approx((0.1 + 0.0) / 2)
    assert res['moving']['mu_AbsRel'] == pytest.approx(6 / 30)


def test_no_stereo_adds_nothing():
    out, depth, box, vel = _case()
    diag = StereoDiagnostics(BINS)
    diag.update(dict(out, stereo=None), depth, box, vel, num_cams=2)
    assert diag.compute() == {}
