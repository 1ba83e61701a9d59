"""InstanceParser: hand-made masks (coverage threshold, small-object switch,
overlap by score / by box bottom (no GT read), filters, groups, empty images), a brute-force
loop on random masks, and real pipeline output on the synthetic world."""
import numpy as np
import pytest
import torch
from mmengine.structures import InstanceData

from iabev_plugin.models.depth import InstanceParser
from iabev_plugin.structures import ObjectPixels
from iabev_plugin.registry import MODELS
from iabev_plugin.structures.classes import class_to_group
from iabev_plugin.structures.data_sample import CameraGeometry, Det3DDataSample


def mask_box(mask):
    """Box of a mask's pixels, pixel centres at integers."""
    ys, xs = np.nonzero(np.asarray(mask))
    return [xs.min() - 0.5, ys.min() - 0.5, xs.max() + 0.5, ys.max() + 0.5]


def make_sample(masks, scores=None, labels=None, frame_index=None,
                img_index=None, gt_index=None, boxes=None):
    masks = torch.as_tensor(np.asarray(masks, dtype=bool))
    k = len(masks)
    sample = Det3DDataSample()
    sample.instances_2d = InstanceData(
        masks=masks,
        boxes=torch.tensor(boxes if boxes is not None else
                           [mask_box(m) for m in masks],
                           dtype=torch.float32).view(k, 4),
        scores=torch.tensor(scores if scores is not None else [1.0] * k,
                            dtype=torch.float32),
        labels=torch.tensor(labels if labels is not None else [0] * k),
        frame_index=torch.tensor(frame_index if frame_index is not None
                                 else [0] * k),
        img_index=torch.tensor(img_index if img_index is not None
                               else [0] * k),
        gt_index=torch.tensor(gt_index if gt_index is not None
                              else [-1] * k))
    return sample


def rect(hw, y0, y1, x0, x1):
    m = np.zeros(hw, bool)
    m[y0:y1, x0:x1] = True
    return m


def test_registered_and_validates_args():
    parser = MODELS.build(dict(type='iabev.InstanceParser', stride=8))
    assert isinstance(parser, InstanceParser) and parser.stride == 8
    with pytest.raises(ValueError, match='mask_threshold'):
        InstanceParser(mask_threshold=0.0)
    with pytest.raises(ValueError, match='overlap'):
        InstanceParser(overlap='area')
    with pytest.raises(ValueError, match='do not cover'):
        InstanceParser(groups=(('car',),))


def test_cell_coverage_threshold():
    hw = (8, 8)
    m = np.zeros(hw, bool)
    m[0:2, 0:4] = True          # cell (0, 0): 8 / 16 = 0.5
    m[0:2, 4:7] = True          # cell (0, 1): 6 / 16
    m[0, 7] = True              #              + 1 = 7 / 16
    m[4:8, 0:4] = True          # cell (1, 0): 16 / 16
    m[4:7, 4:8] = True          # cell (1, 1): 12 / 16 = 0.75
    sample = make_sample([m])
    got = {}
    for thr in (0.5, 0.75, 1.0):
        obj = InstanceParser(stride=4, mask_threshold=thr, min_size=0)(
            [sample], 0, 1, hw).validate()
        got[thr] = obj.dense_mask()[0].numpy()
    np.testing.assert_array_equal(got[0.5], [[1, 0], [1, 1]])
    np.testing.assert_array_equal(got[0.75], [[0, 0], [1, 1]])
    np.testing.assert_array_equal(got[1.0], [[0, 0], [1, 0]])


def test_small_object_keeps_its_best_cell_only_with_the_switch():
    hw = (16, 16)
    m = rect(hw, 2, 4, 6, 9)    # 2 x 3 px: 4 px in cell (0, 0), 2 in (0, 1)
    sample = make_sample([m])
    obj = InstanceParser(stride=8, min_size=0)([sample], 0, 1, hw).validate()
    assert obj.num_objects == 1
    np.testing.assert_array_equal(obj.dense_mask()[0].numpy(),
                                  [[1, 0], [0, 0]])
    off = InstanceParser(stride=8, min_size=0, keep_best_cell=False)(
        [sample], 0, 1, hw)
    assert off.num_objects == 0 and off.num_pixels == 0
    # an object that reaches the threshold somewhere gets no extra cell
    big = rect(hw, 0, 8, 0, 8) | rect(hw, 8, 10, 8, 10)
    obj = InstanceParser(stride=8, min_size=0)([make_sample([big])], 0, 1, hw)
    np.testing.assert_array_equal(obj.dense_mask()[0].numpy(),
                                  [[1, 0], [0, 0]])


# Two masks sharing the whole 2 x 2 grid at threshold 0.5: A covers rows
# 0-11 (bottom y2 = 11.5), B rows 4-15 (y2 = 15.5).
_HW = (16, 16)
_A = rect(_HW, 0, 12, 0, 16)
_B = rect(_HW, 4, 16, 0, 16)


def test_overlap_by_score():
    parser = InstanceParser(stride=8, overlap='score')
    obj = parser([make_sample([_A, _B], scores=[0.9, 0.5])], 0, 1, _HW)
    assert obj.num_objects == 1 and obj.num_pixels == 4
    assert obj.score.tolist() == [pytest.approx(0.9)]
    obj = parser([make_sample([_A, _B], scores=[0.5, 0.9])], 0, 1, _HW)
    assert obj.score.tolist() == [pytest.approx(0.9)]
    assert obj.box[0].tolist() == mask_box(_B)


def test_overlap_by_box_bottom_without_gt():
    parser = InstanceParser(stride=8, overlap='box_bottom')
    obj = parser([make_sample([_A, _B], scores=[0.9, 0.5])], 0, 1, _HW)
    # B reaches lower in the image: nearer, it wins although less confident
    assert obj.num_objects == 1 and obj.box[0].tolist() == mask_box(_B)
    # one cell contested (lower left): each keeps its uncontested cells
    a2 = rect(_HW, 0, 12, 0, 8)           # cells (0, 0) and (1, 0)
    b2 = rect(_HW, 8, 16, 0, 16)          # cells (1, 0) and (1, 1)
    obj = parser([make_sample([a2, b2], scores=[0.9, 0.5])], 0, 1, _HW)
    assert obj.score.tolist() == pytest.approx([0.9, 0.5])
    np.testing.assert_array_equal(obj.dense_object_map()[0].numpy(),
                                  [[0, -1], [1, 1]])


def _with_gt(sample, centres, bda_shift=0.0, prev_shift=0.0):
    """Identity cameras (camera = LiDAR frame), GT boxes at ``centres``."""
    m = len(centres)
    boxes = torch.zeros(m, 9)
    boxes[:, :3] = torch.tensor(centres, dtype=torch.float32)
    boxes[:, 3:6] = 1.0
    sample.gt_instances_3d = InstanceData(bboxes_3d=boxes,
                                          labels_3d=torch.zeros(m).long())
    eye = torch.eye(4)
    bda, prev2cur = eye.clone(), eye.clone()
    bda[0, 3] = bda_shift
    prev2cur[0, 3] = prev_shift
    sample.geometry = CameraGeometry(
        cam2img=eye.expand(2, 1, 4, 4).clone(),
        cam2lidar=eye.expand(2, 1, 4, 4).clone(),
        img_aug=eye.expand(2, 1, 4, 4).clone(), bda=bda, prev2cur=prev2cur,
        cur2prev_cam=eye.expand(1, 4, 4).clone())
    return sample


def test_overlap_reads_no_ground_truth():
    """The default rule reads only the instances: GT boxes that say A is the
    nearer object (5 m against 20 m) change nothing, B (lower box bottom)
    wins; the parser output is identical with GT, without GT, and with the GT
    boxes reordered."""
    parser = InstanceParser(stride=8)
    assert parser.overlap == 'box_bottom'
    plain = make_sample([_A, _B], scores=[0.5, 0.9], gt_index=[0, 1])
    with_gt = _with_gt(make_sample([_A, _B], scores=[0.5, 0.9],
                                   gt_index=[0, 1]),
                       [[5.0, 0, 0], [20.0, 0, 0]])
    swapped = _with_gt(make_sample([_A, _B], scores=[0.5, 0.9],
                                   gt_index=[0, 1]),
                       [[20.0, 0, 0], [5.0, 0, 0]])
    outs = [parser([s], 0, 1, _HW) for s in (plain, with_gt, swapped)]
    assert outs[0].box[0].tolist() == mask_box(_B)
    for other in outs[1:]:
        for name in ('pixel_index', 'object_id', 'image_index', 'label',
                     'box', 'score'):
            torch.testing.assert_close(getattr(other, name),
                                       getattr(outs[0], name), rtol=0, atol=0)


def test_fields_groups_filters_and_image_index():
    hw = (16, 32)
    masks = [rect(hw, 0, 12, 0, 6), rect(hw, 2, 16, 16, 32),
             rect(hw, 0, 8, 0, 8), rect(hw, 8, 16, 8, 16),
             rect(hw, 0, 3, 24, 32),       # 3 px high: below min_size 4
             rect(hw, 8, 16, 0, 8)]        # score below 0.3
    labels = [1, 4, 9, 0, 0, 8]            # truck, trailer, cone, car, ...
    scores = [0.8, 0.3, 0.7, 0.95, 0.9, 0.29]
    img_index = [2, 2, 0, 1, 1, 1]
    frame_index = [0, 0, 0, 0, 0, 0]
    s0 = make_sample(masks[:2], scores[:2], labels[:2], frame_index[:2],
                     img_index[:2], [4, 5])
    s1 = make_sample(masks[2:], scores[2:], labels[2:], frame_index[2:],
                     img_index[2:], [0, 1, 2, 3])
    obj = InstanceParser(stride=8)([s0, s1], 0, 3, hw).validate()
    assert obj.num_images == 6 and obj.feat_hw == (2, 4)
    # ordered by image (b * 3 + n), then by score
    assert obj.image_index.tolist() == [2, 2, 3, 4]
    assert obj.label.tolist() == [1, 4, 9, 0]
    assert obj.score.tolist() == pytest.approx([0.8, 0.3, 0.7, 0.95])
    assert obj.gt_index.tolist() == [4, 5, 0, 1]
    assert obj.group.tolist() == [1, 2, 5, 0]
    lookup = class_to_group()
    assert obj.group.tolist() == [lookup[v] for v in obj.label.tolist()]
    np.testing.assert_allclose(obj.box_hw.numpy(),
                               [[12 / 16, 6 / 32], [14 / 16, 16 / 32],
                                [8 / 16, 8 / 32], [8 / 16, 8 / 32]])
    np.testing.assert_array_equal(obj.box.numpy(),
                                  [mask_box(masks[i]) for i in range(4)])
    dense = obj.dense_object_map()
    assert (dense[[0, 1, 5]] == -1).all()
    np.testing.assert_array_equal(dense[2].numpy(),
                                  [[0, -1, 1, 1], [-1, -1, 1, 1]])
    np.testing.assert_array_equal(dense[4].numpy(),
                                  [[-1, -1, -1, -1], [-1, 3, -1, -1]])
    # pixel_group follows the object
    assert obj.pixel_group().tolist() == [
        obj.group[o].item() for o in obj.object_id.tolist()]


def test_max_objects_keeps_highest_scores_per_image():
    hw = (16, 16)
    masks = [rect(hw, 0, 8, 0, 8), rect(hw, 0, 8, 8, 16),
             rect(hw, 8, 16, 0, 8), rect(hw, 8, 16, 8, 16)]
    s = make_sample(masks, scores=[0.4, 0.9, 0.6, 0.5], img_index=[0, 0, 0, 1])
    obj = InstanceParser(stride=8, max_objects=2)([s], 0, 2, hw)
    assert obj.image_index.tolist() == [0, 0, 1]
    assert obj.score.tolist() == pytest.approx([0.9, 0.6, 0.5])


def test_empty_images_and_batches():
    hw = (16, 16)
    parser = InstanceParser(stride=8)
    none = Det3DDataSample()                       # no instances_2d at all
    zero = make_sample(np.zeros((0,) + hw, bool))  # K = 0
    one = make_sample([rect(hw, 0, 8, 0, 8)], frame_index=[1])
    for batch in ([none], [zero], [none, zero], [one]):
        obj = parser(batch, 0, 6, hw).validate()
        assert isinstance(obj, ObjectPixels)
        assert obj.num_objects == 0 and obj.num_pixels == 0
        assert obj.num_images == 6 * len(batch) and obj.feat_hw == (2, 2)
        assert obj.dense_mask().shape == (6 * len(batch), 2, 2)
    obj = parser([none, one], 1, 6, hw)
    assert obj.image_index.tolist() == [6] and obj.num_pixels == 1


def test_bad_inputs_raise():
    hw = (16, 16)
    parser = InstanceParser(stride=8)
    s = make_sample([rect(hw, 0, 8, 0, 8)])
    with pytest.raises(ValueError, match='multiple of the stride'):
        parser([s], 0, 1, (12, 16))
    with pytest.raises(ValueError, match='masks'):
        parser([s], 0, 1, (16, 24))
    with pytest.raises(ValueError, match='frame'):
        parser([s], 2, 1, hw)
    with pytest.raises(ValueError, match='img_index'):
        parser([make_sample([rect(hw, 0, 8, 0, 8)], img_index=[3])], 0, 2, hw)
    with pytest.raises(ValueError, match='labels'):
        parser([make_sample([rect(hw, 0, 8, 0, 8)], labels=[10])], 0, 1, hw)
    del s.instances_2d.frame_index
    with pytest.raises(KeyError, match='frame_index'):
        parser([s], 0, 1, hw)


# --------------------------------------------------------------------------
# brute force on random masks
# --------------------------------------------------------------------------
def parse_by_loop(samples, frame, num_cams, hw, stride, thr, keep_best,
                  overlap, score_thr, min_size):
    """Per object, per cell loops: returns the kept objects (image, score)
    in order and the (num_images, h, w) object map."""
    h, w = hw[0] // stride, hw[1] // stride
    objs = []
    for b, s in enumerate(samples):
        inst = s.instances_2d
        for k in range(len(inst.masks)):
            x1, y1, x2, y2 = inst.boxes[k].tolist()
            if (int(inst.frame_index[k]) != frame or
                    float(inst.scores[k]) < score_thr or
                    min(x2 - x1, y2 - y1) < min_size):
                continue
            mask = inst.masks[k].numpy()
            cover = np.zeros((h, w))
            for yy in range(h):
                for xx in range(w):
                    cover[yy, xx] = mask[yy * stride:(yy + 1) * stride,
                                         xx * stride:(xx + 1) * stride].mean()
            cells = {(yy, xx) for yy in range(h) for xx in range(w)
                     if cover[yy, xx] >= thr}
            if not cells and keep_best and cover.max() > 0:
                flat = int(np.argmax(cover))
                cells = {(flat // w, flat % w)}
            objs.append(dict(image=b * num_cams + int(inst.img_index[k]),
                             score=float(inst.scores[k]), y2=y2, cells=cells))
    # stable sort by (image, -score)
    objs = sorted(objs, key=lambda o: (o['image'], -o['score']))
    dense = np.full((len(samples) * num_cams, h, w), -1)
    for i in range(len(objs)):
        for (yy, xx) in objs[i]['cells']:
            rivals = [j for j in range(len(objs)) if
                      objs[j]['image'] == objs[i]['image'] and
                      (yy, xx) in objs[j]['cells']]
            key = [objs[j]['score'] if overlap == 'score' else objs[j]['y2']
                   for j in rivals]
            winner = rivals[int(np.argmax(key))]   # first maximum: lowest j
            dense[objs[i]['image'], yy, xx] = winner
    kept = sorted(set(dense[dense >= 0].tolist()))
    remap = {old: new for new, old in enumerate(kept)}
    dense = np.vectorize(lambda v: remap.get(v, -1))(dense)
    return [objs[i] for i in kept], dense


@pytest.mark.parametrize('overlap', ['score', 'box_bottom'])
@pytest.mark.parametrize('keep_best', [True, False])
def test_random_masks_match_loop(overlap, keep_best):
    rng = np.random.default_rng(7)
    hw, stride, num_cams = (24, 40), 8, 2
    samples = []
    for b in range(3):
        k = int(rng.integers(0, 9))
        masks, frames = [], []
        for _ in range(k):
            y0, x0 = rng.integers(0, hw[0] - 2), rng.integers(0, hw[1] - 2)
            hh, ww = rng.integers(1, 18, size=2)
            m = rect(hw, y0, y0 + hh, x0, x0 + ww) & (rng.random(hw) < 0.85)
            m[y0, x0] = True
            masks.append(m)
        scores = np.round(rng.random(k), 2).tolist()
        samples.append(make_sample(
            np.asarray(masks, bool).reshape(k, *hw), scores=scores,
            frame_index=rng.integers(0, 2, k).tolist(),
            img_index=rng.integers(0, num_cams, k).tolist()))
    parser = InstanceParser(stride=stride, mask_threshold=0.4,
                            keep_best_cell=keep_best, overlap=overlap,
                            score_thr=0.2, min_size=2.0)
    for frame in (0, 1):
        obj = parser(samples, frame, num_cams, hw).validate()
        objs, dense = parse_by_loop(samples, frame, num_cams, hw, stride, 0.4,
                                    keep_best, overlap, 0.2, 2.0)
        assert obj.image_index.tolist() == [o['image'] for o in objs]
        assert obj.score.tolist() == pytest.approx([o['score'] for o in objs])
        np.testing.assert_array_equal(obj.dense_object_map().numpy(), dense)
        assert (torch.diff(obj.pixel_index) > 0).all()
        assert (obj.pixel_counts() > 0).all()


# --------------------------------------------------------------------------
# real pipeline output (synthetic world, GT projections)
# --------------------------------------------------------------------------
@pytest.fixture(scope='module')
def synthetic_batch(synthetic_infos):
    from iabev_plugin.datasets import NuScenesTemporalDataset
    pipeline = [
        dict(type='iabev.LoadMultiViewImages'),
        dict(type='iabev.LoadLidarPoints', load_dim=5, use_dims=(0, 1, 2, 3, 4)),
        dict(type='iabev.ImageAug3D', final_dim=(96, 160),
             resize_lim=(0.95, 1.05)),
        dict(type='iabev.BEVAug'),
        dict(type='iabev.PointsToDepthMaps', min_depth=1.0),
        dict(type='iabev.LoadInstances2D', source='gt_projection'),
        dict(type='iabev.PackTemporalInputs'),
    ]
    ds = NuScenesTemporalDataset(str(synthetic_infos['train']),
                                 data_root=str(synthetic_infos['root']),
                                 pipeline=pipeline)
    return [ds[i]['data_samples'] for i in (0, len(ds) - 1)]


@pytest.mark.parametrize('stride', [16, 8])
def test_pipeline_objects_carry_their_own_box_points(synthetic_batch, stride):
    """Most object cells of a GT-matched object hold LiDAR points of that
    very box, and those points outnumber other boxes' points there."""
    samples = synthetic_batch
    num_cams = samples[0].metainfo['num_cams']
    hw = tuple(samples[0].metainfo['img_shape'])
    obj = InstanceParser(stride=stride)(samples, 0, num_cams, hw).validate()
    assert obj.num_objects >= 10
    assert (obj.gt_index >= 0).all()                  # GT projections
    box = torch.cat([s.gt_depth_box for s in samples])
    depth = torch.cat([s.gt_depth for s in samples])
    y, x = obj.pixel_yx()
    img = obj.pixel_image()
    with_own = own_points = box_points = 0
    for p in range(obj.num_pixels):
        patch = box[img[p], y[p] * stride:(y[p] + 1) * stride,
                    x[p] * stride:(x[p] + 1) * stride]
        valid = depth[img[p], y[p] * stride:(y[p] + 1) * stride,
                      x[p] * stride:(x[p] + 1) * stride] > 0
        own = (patch == obj.gt_index[obj.object_id[p]]) & valid
        with_own += bool(own.any())
        own_points += int(own.sum())
        box_points += int(((patch >= 0) & valid).sum())
    assert with_own / obj.num_pixels > 0.85
    assert own_points / box_points > 0.85
    # the T-1 frame parses too (its gt_index comes via instance tokens)
    prev = InstanceParser(stride=stride)(samples, 1, num_cams, hw).validate()
    assert prev.num_objects >= 10 and prev.num_images == obj.num_images


@pytest.mark.parametrize('stride', [1, 4, 16])
def test_cell_counts_equal_the_strided_sum(stride):
    """The two-step contiguous cell count equals the one-step reduction over
    the two strided dims (the old implementation), for bool and uint8."""
    from iabev_plugin.models.depth.instance_parser import _cell_counts
    g = torch.Generator().manual_seed(stride)
    masks = torch.rand(5, 4 * stride * 2, 6 * stride, generator=g) < 0.4
    k, img_h, img_w = masks.shape
    h, w = img_h // stride, img_w // stride
    ref = masks.view(k, h, stride, w, stride).sum(
        dim=(2, 4), dtype=torch.int32).view(k, h * w)
    for m in (masks, masks.to(torch.uint8), masks.float()):
        out = _cell_counts(m, stride)
        assert out.dtype == torch.int32 and torch.equal(out, ref)
    full = torch.ones(2, 16 * 2, 16 * 3, dtype=torch.bool)   # full cells
    assert (_cell_counts(full, 16) == 256).all()
