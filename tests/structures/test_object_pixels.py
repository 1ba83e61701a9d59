"""ObjectPixels: shape checks, per-pixel helpers and dense maps against loops,
stride changes against a brute-force re-gridding."""
import dataclasses

import numpy as np
import pytest
import torch

from iabev_plugin.structures.object_pixels import ObjectPixels


def random_objects(num_images=3, feat_hw=(4, 6), stride=8, num_objects=5,
                   seed=0):
    """Random disjoint object pixel sets (every object keeps >= 1 pixel)."""
    g = torch.Generator().manual_seed(seed)
    h, w = feat_hw
    image = torch.randint(0, num_images, (num_objects,), generator=g)
    owner = torch.full((num_images * h * w,), -1, dtype=torch.int64)
    for o in range(num_objects):
        cells = image[o] * h * w + torch.randperm(h * w, generator=g)[:4]
        owner[cells] = o
    pixel_index = (owner >= 0).nonzero()[:, 0]
    object_id = owner[pixel_index]
    present = torch.bincount(object_id, minlength=num_objects) > 0
    new_id = torch.cumsum(present.long(), 0) - 1
    o = int(present.sum())
    return ObjectPixels(
        num_images, feat_hw, stride, pixel_index=pixel_index,
        object_id=new_id[object_id], image_index=image[present],
        label=torch.randint(0, 10, (o,), generator=g),
        group=torch.randint(0, 6, (o,), generator=g),
        box_hw=torch.rand(o, 2, generator=g),
        box=torch.rand(o, 4, generator=g) * 50,
        score=torch.rand(o, generator=g),
        gt_index=torch.randint(-1, 3, (o,), generator=g))


def dense_by_loop(objects):
    h, w = objects.feat_hw
    out = np.full((objects.num_images, h, w), -1)
    for p, o in zip(objects.pixel_index.tolist(), objects.object_id.tolist()):
        img, rest = divmod(p, h * w)
        out[img, rest // w, rest % w] = o
    return out


def test_helpers_match_loops():
    obj = random_objects().validate()
    h, w = obj.feat_hw
    dense = dense_by_loop(obj)
    np.testing.assert_array_equal(obj.dense_object_map().numpy(), dense)
    np.testing.assert_array_equal(obj.dense_mask().numpy(), dense >= 0)
    y, x = obj.pixel_yx()
    img = obj.pixel_image()
    for p, (i, yy, xx) in enumerate(zip(img.tolist(), y.tolist(), x.tolist())):
        assert dense[i, yy, xx] == obj.object_id[p]
        assert obj.image_index[obj.object_id[p]] == i
    np.testing.assert_array_equal(
        obj.pixel_group().numpy(),
        [int(obj.group[o]) for o in obj.object_id.tolist()])
    np.testing.assert_array_equal(
        obj.pixel_counts().numpy(),
        [(dense == o).sum() for o in range(obj.num_objects)])
    assert obj.num_pixels == (dense >= 0).sum()
    assert obj.num_cells == obj.num_images * h * w
    assert obj.img_hw == (h * obj.stride, w * obj.stride)


def test_empty_set():
    obj = ObjectPixels.empty(4, (2, 3), 16).validate()
    assert obj.num_objects == 0 and obj.num_pixels == 0
    assert obj.dense_mask().shape == (4, 2, 3) and not obj.dense_mask().any()
    assert (obj.dense_object_map() == -1).all()
    assert obj.pixel_group().shape == (0,)
    assert obj.pixel_counts().shape == (0,)
    assert obj.at_stride(8).num_pixels == 0
    assert obj.at_stride(8).feat_hw == (4, 6)


def test_to_device_moves_every_tensor():
    obj = random_objects()
    moved = obj.to('meta')
    for name in ('pixel_index', 'object_id', 'image_index', 'label', 'group',
                 'box_hw', 'box', 'score', 'gt_index'):
        assert getattr(moved, name).device.type == 'meta'
        assert getattr(obj, name).device.type == 'cpu'
    assert moved.num_objects == obj.num_objects


def test_bad_fields_raise():
    obj = random_objects()
    with pytest.raises(ValueError, match='object_id'):
        ObjectPixels(obj.num_images, obj.feat_hw, obj.stride, obj.pixel_index,
                     obj.object_id[:-1], obj.image_index, obj.label, obj.group,
                     obj.box_hw, obj.box, obj.score, obj.gt_index)
    with pytest.raises(ValueError, match='box_hw'):
        ObjectPixels(obj.num_images, obj.feat_hw, obj.stride, obj.pixel_index,
                     obj.object_id, obj.image_index, obj.label, obj.group,
                     obj.box_hw[:, :1], obj.box, obj.score, obj.gt_index)
    with pytest.raises(ValueError, match='pixel_index'):
        ObjectPixels(obj.num_images, obj.feat_hw, obj.stride,
                     obj.pixel_index.int(), obj.object_id, obj.image_index,
                     obj.label, obj.group, obj.box_hw, obj.box, obj.score,
                     obj.gt_index)
    dup = ObjectPixels(obj.num_images, obj.feat_hw, obj.stride,
                       obj.pixel_index.clone(), obj.object_id.clone(),
                       obj.image_index, obj.label, obj.group, obj.box_hw,
                       obj.box, obj.score, obj.gt_index)
    dup.pixel_index[1] = dup.pixel_index[0]
    dup.object_id[1] = dup.object_id[0]
    with pytest.raises(ValueError, match='more than one object'):
        dup.validate()
    wrong_img = dataclasses.replace(obj, image_index=(obj.image_index + 1)
                               % obj.num_images)
    with pytest.raises(ValueError, match='another image'):
        wrong_img.validate()


def test_finer_stride_is_exact_and_round_trips():
    obj = random_objects(stride=8)
    fine = obj.at_stride(2).validate()
    assert fine.feat_hw == (16, 24) and fine.stride == 2
    expected = np.kron(dense_by_loop(obj), np.ones((1, 4, 4), int))
    # kron of -1 background stays -1, object o becomes o on its 4x4 block
    np.testing.assert_array_equal(fine.dense_object_map().numpy(), expected)
    assert (torch.diff(fine.pixel_index) > 0).all()
    back = fine.at_stride(8)
    assert torch.equal(back.pixel_index, obj.pixel_index)
    assert torch.equal(back.object_id, obj.object_id)


def test_coarser_stride_majority_vote_against_loop():
    obj = random_objects(num_images=2, feat_hw=(8, 12), stride=4,
                         num_objects=9, seed=3)
    k = 4
    coarse = obj.at_stride(16).validate()
    dense = dense_by_loop(obj)
    expected = np.full((2, 2, 3), -1)
    for i in range(2):
        for yy in range(2):
            for xx in range(3):
                block = dense[i, yy * k:(yy + 1) * k, xx * k:(xx + 1) * k]
                ids, votes = np.unique(block[block >= 0], return_counts=True)
                if len(ids):
                    expected[i, yy, xx] = ids[votes == votes.max()].min()
    np.testing.assert_array_equal(coarse.dense_object_map().numpy(), expected)
    assert coarse.num_objects == obj.num_objects   # per-object data unchanged


def test_bad_stride_raises():
    obj = random_objects(stride=8)   # image 32 x 48
    with pytest.raises(ValueError, match='stride 3'):
        obj.at_stride(3)
    with pytest.raises(ValueError, match='stride 12'):
        obj.at_stride(12)
