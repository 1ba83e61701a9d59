"""LoadInstances2D: occlusion-aware GT projection vs ray casting; segmentor
instances warped with img_aug and matched to GT boxes by IoU."""
import cv2
import numpy as np
import pytest

from iabev_plugin.datasets.instance_files import dump_instances2d, encode_mask
from iabev_plugin.datasets.transforms import (BEVAug, ImageAug3D,
                                              LoadInstances2D,
                                              LoadMultiViewImages)
from iabev_plugin.datasets.transforms.instances_2d import (
    masks_to_boxes, render_box_label_map)

FINAL = (64, 128)


def prepared(make_results, seed, bev=True):
    np.random.seed(seed)
    r = LoadMultiViewImages()(make_results(seed=seed))
    r = ImageAug3D(final_dim=FINAL, resize_lim=(0.62, 0.7))(r)
    return BEVAug()(r) if bev else r


def ray_cast_labels(boxes, cam2lidar, cam2img, img_aug, hw, near=0.1):
    """Reference: per augmented pixel centre, the ray through it, the nearest
    box it enters (slab test in the box frame).  Returns (H, W) box index, -1."""
    h, w = hw
    v, u = np.mgrid[:h, :w].astype(np.float64)
    pix = np.stack([u.ravel(), v.ravel(), np.ones(u.size)])
    a = np.linalg.inv(img_aug)
    raw = a[:2, :2] @ pix[:2] + a[:2, 3:4]
    d_cam = np.linalg.inv(cam2img[:3, :3]) @ np.vstack([raw, np.ones(u.size)])
    o = cam2lidar[:3, 3]
    d = cam2lidar[:3, :3] @ d_cam                   # ray: o + t d, t = depth
    best_t = np.full(u.size, np.inf)
    label = np.full(u.size, -1)
    for k, b in enumerate(boxes):
        c, s = np.cos(b[6]), np.sin(b[6])
        rot_t = np.array([[c, s, 0], [-s, c, 0], [0, 0, 1]])
        ol = rot_t @ (o - b[:3])
        dl = rot_t @ d
        half = b[3:6, None] / 2
        with np.errstate(divide='ignore', invalid='ignore'):
            t1 = (-half - ol[:, None]) / dl
            t2 = (half - ol[:, None]) / dl
        t_in = np.nanmax(np.minimum(t1, t2), 0)
        t_out = np.nanmin(np.maximum(t1, t2), 0)
        t_hit = np.maximum(t_in, near)
        hit = (t_out >= t_hit) & (t_hit < best_t)
        best_t[hit] = t_hit[hit]
        label[hit] = k
    return label.reshape(h, w)


def label_map_of(inst, frame_hw, cam):
    out = np.full(frame_hw, -1)
    for m, g in zip(inst['masks'][inst['img_index'] == cam],
                    inst['gt_index'][inst['img_index'] == cam]):
        assert (out[m] == -1).all()          # GT masks are disjoint
        out[m] = g
    return out


def test_gt_projection_matches_ray_casting(make_results):
    r = prepared(make_results, seed=11)
    out = LoadInstances2D(source='gt_projection')(r)
    inv_bda = np.linalg.inv(out['bda'])
    from iabev_plugin.structures.boxes import transform_boxes
    boxes_t = transform_boxes(out['gt_bboxes_3d'], inv_bda)
    frames = [(out, boxes_t, np.arange(4)),
              # T-1 boxes map to T by token: truck, car, barrier, (cone: none)
              (out['prev'], out['prev']['gt_bboxes_3d'],
               np.array([1, 0, 3, -1]))]
    total_fg = mismatched = 0
    for frame, boxes, to_cur in frames:
        inst = frame['instances_2d']
        assert inst['masks'].shape[1:] == FINAL
        for n in range(2):
            ref = ray_cast_labels(boxes, frame['cam2lidar'][n],
                                  frame['cam2img'][n], frame['img_aug'][n],
                                  FINAL)
            ref = np.where(ref >= 0, to_cur[np.maximum(ref, 0)], -1)
            got = label_map_of(inst, FINAL, n)
            fg = (ref != -1) | (got != -1)
            total_fg += fg.sum()
            mismatched += (ref != got)[fg].sum()
            # every disagreement touches a silhouette edge of the reference
            k = np.ones((3, 3), np.uint8)
            ref8 = (ref + 2).astype(np.uint8)
            edge = cv2.dilate(ref8, k) != cv2.erode(ref8, k)
            assert not ((ref != got) & ~edge).any()
        # labels follow their boxes
        for lab, g in zip(inst['labels'], inst['gt_index']):
            if g >= 0:
                assert lab == out['gt_labels_3d'][g]
    assert total_fg > 800
    # differences only along silhouette edges (raster vs ray sampling)
    assert mismatched / total_fg < 0.04, mismatched / total_fg
    # the truck (box 1) is partly hidden by the car in camera 0 at T
    inst = out['instances_2d']
    sel = (inst['img_index'] == 0)
    car = inst['masks'][sel & (inst['gt_index'] == 0)][0]
    truck = inst['masks'][sel & (inst['gt_index'] == 1)][0]
    full_truck = render_box_label_map(boxes_t[1:2], out['lidar2cam'][0],
                                      out['cam2img'][0], (120, 200), 0.1)
    from iabev_plugin.datasets.transforms import warp_with_img_aug
    full_truck = warp_with_img_aug(full_truck, out['img_aug'][0], FINAL,
                                   cv2.INTER_NEAREST) > 0
    assert (full_truck & car).sum() > 50          # overlap exists ...
    assert not (truck & car).any()                # ... and goes to the car
    assert truck.sum() < full_truck.sum() - 50
    np.testing.assert_array_equal(inst['scores'], 1.0)
    np.testing.assert_allclose(inst['boxes'], masks_to_boxes(inst['masks']))


def test_masks_to_boxes_closed_form():
    m = np.zeros((2, 10, 20), bool)
    m[0, 2:5, 3:9] = True
    np.testing.assert_allclose(masks_to_boxes(m),
                               [[2.5, 1.5, 8.5, 4.5], [0, 0, 0, 0]])


def _segmentor_file(tmp_path, r):
    """Camera 0 of T: the visible car mask (as a GT projection would give it),
    a blob where no GT box is, a low-score entry; camera 1 of T-1: the cone."""
    from iabev_plugin.structures.boxes import transform_boxes
    boxes_t = transform_boxes(r['gt_bboxes_3d'], np.linalg.inv(r['bda']))
    lab = render_box_label_map(boxes_t, r['lidar2cam'][0], r['cam2img'][0],
                               (120, 200), 0.1)
    car = lab == 1
    blob = np.zeros((120, 200), bool)
    blob[5:20, 150:190] = True                  # sky, top right
    assert not (lab[blob] > 0).any()

    def entry(mask, score, cat):
        ys, xs = np.nonzero(mask)
        return dict(category=cat, score=score,
                    bbox=[xs.min(), ys.min(), xs.max() + 1, ys.max() + 1],
                    segmentation=encode_mask(mask))
    images = {r['img_rel_paths'][0]: [entry(car, 0.9, 'car'),
                                      entry(blob, 0.8, 'pedestrian'),
                                      entry(car, 0.1, 'truck')],
              r['prev']['img_rel_paths'][1]: [entry(blob, 0.95, 'barrier')]}
    path = tmp_path / 'segmentor.json'
    dump_instances2d(images, path)
    return path, car


def test_segmentor_instances_warped_and_matched(make_results, tmp_path,
                                                monkeypatch):
    r = prepared(make_results, seed=12)
    path, car_raw = _segmentor_file(tmp_path, r)
    import iabev_plugin.datasets.instance_files as mod
    calls = []
    real = mod.load_instances2d
    monkeypatch.setattr(mod, 'load_instances2d',
                        lambda *a, **k: calls.append(a) or real(*a, **k))
    t = LoadInstances2D(source='segmentor', file=path.name,
                        data_root=str(tmp_path))
    gt = LoadInstances2D(source='gt_projection')(
        prepared(make_results, seed=12))
    out = t(r)
    inst = out['instances_2d']
    # every score is loaded: the InstanceParser is the one place that filters
    low = inst['scores'] < 0.3
    assert low.sum() == 1
    inst = {k: v[~low] for k, v in inst.items()}
    assert inst['labels'].tolist() == [0, 8]
    np.testing.assert_allclose(inst['scores'], [0.9, 0.8], atol=1e-6)
    assert inst['img_index'].tolist() == [0, 0]
    assert inst['gt_index'].tolist() == [0, -1]          # car matched, blob not
    # the car mask is warped exactly like the GT projection's mask ...
    g = gt['instances_2d']
    gt_car = g['masks'][(g['img_index'] == 0) & (g['gt_index'] == 0)][0]
    np.testing.assert_array_equal(inst['masks'][0], gt_car)
    # ... and its centroid moved as img_aug says (within half a raw pixel)
    ys, xs = np.nonzero(car_raw)
    expect = (r['img_aug'][0] @ [xs.mean(), ys.mean(), 1, 1])[:2]
    ys2, xs2 = np.nonzero(inst['masks'][0])
    np.testing.assert_allclose([xs2.mean(), ys2.mean()], expect, atol=0.5)
    np.testing.assert_allclose(inst['boxes'], masks_to_boxes(inst['masks']))
    prev = out['prev']['instances_2d']
    assert prev['labels'].tolist() == [5] and prev['img_index'].tolist() == [1]
    assert prev['gt_index'].tolist() == [-1]
    # the file is read once per transform object (i.e. per worker)
    t(prepared(make_results, seed=13))
    assert len(calls) == 1


def test_instance_errors(tmp_path):
    with pytest.raises(ValueError, match='source'):
        LoadInstances2D(source='oracle')
    with pytest.raises(ValueError, match='file'):
        LoadInstances2D(source='segmentor')
    t = LoadInstances2D(source='segmentor', file=str(tmp_path / 'none.json'))
    with pytest.raises(FileNotFoundError, match='none.json'):
        t._segmentor_table()


def test_windowed_mask_warp_equals_full_warp():
    from iabev_plugin.datasets.transforms import warp_with_img_aug
    from iabev_plugin.datasets.transforms.instances_2d import warp_mask_into
    from iabev_plugin.structures.geometry import img_aug_matrix
    rng = np.random.default_rng(5)
    for flip, rot in [(False, 0.0), (True, 5.0), (False, -5.4)]:
        m = img_aug_matrix((0.44, 0.44), (3, 40), flip, rot, (60, 150))
        mask = np.zeros((180, 320), bool)
        y, x = rng.integers(0, 150), rng.integers(0, 280)
        mask[y:y + 30, x:x + 40] = rng.random((30, 40)) < 0.7
        full = warp_with_img_aug(mask.astype(np.uint8), m, (60, 150),
                                 cv2.INTER_NEAREST) > 0
        out = np.zeros((60, 150), bool)
        offset = np.eye(4)
        offset[:2, 3] = (x, y)
        warp_mask_into(mask[y:y + 30, x:x + 40], m @ offset, out)
        np.testing.assert_array_equal(out, full)


@pytest.mark.parametrize('source', ['gt_projection', 'segmentor'])
def test_cache_gives_the_uncached_result(make_results, tmp_path, source):
    """The cache holds only augmentation-independent parts: repeated calls on
    the same sample with new augmentations equal a cache-less transform."""
    path, _ = _segmentor_file(tmp_path, prepared(make_results, seed=12))
    kw = dict(source=source, file=path.name if source == 'segmentor' else None,
              data_root=str(tmp_path))
    plain, cached = LoadInstances2D(**kw), LoadInstances2D(**kw, cache_size=8)
    for seed in (12, 21, 12, 33):      # same sample, new image / BEV aug
        np.random.seed(seed)
        r = LoadMultiViewImages()(make_results(seed=12))
        r = ImageAug3D(final_dim=FINAL, resize_lim=(0.55, 0.75))(r)
        r = BEVAug(rot_lim=(-20, 20), flip_dx_ratio=0.5)(r)
        np.random.seed(seed)
        r2 = LoadMultiViewImages()(make_results(seed=12))
        r2 = ImageAug3D(final_dim=FINAL, resize_lim=(0.55, 0.75))(r2)
        r2 = BEVAug(rot_lim=(-20, 20), flip_dx_ratio=0.5)(r2)
        a, b = plain(r)['instances_2d'], cached(r2)['instances_2d']
        assert a.keys() == b.keys()
        for k in a:
            np.testing.assert_array_equal(a[k], b[k], err_msg=k)
        assert len(a['labels']) >= 1
    # 4 images (2 cameras x 2 frames) per call, each with its GT silhouettes
    # (+ its decoded segmentor masks): all reused after the first call
    per_call = 4 if source == 'gt_projection' else 8
    assert cached._cache.misses == per_call
    assert cached._cache.hits == 3 * per_call
    assert len(cached._cache) == per_call


def test_lru_cache_is_bounded():
    from iabev_plugin.datasets.transforms.instances_2d import LRUCache
    cache, calls = LRUCache(2), []
    value = lambda k: cache.get(k, lambda: calls.append(k) or k * 10)  # noqa: E731
    assert [value(k) for k in (1, 2, 1, 3, 2, 1)] == [10, 20, 10, 30, 20, 10]
    assert calls == [1, 2, 3, 2, 1]          # 2 was evicted by 3, then 1 by 2
    assert len(cache) == 2
    off = LRUCache(0)
    assert off.get('a', lambda: 1) == 1 and len(off) == 0
    with pytest.raises(ValueError, match='cache size'):
        LoadInstances2D(cache_size=-1)
