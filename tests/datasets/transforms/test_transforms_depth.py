"""PointsToDepthMaps vs a brute-force per-point z-buffer loop."""
import numpy as np

from iabev_plugin.datasets.transforms import (BEVAug, ImageAug3D,
                                              LoadLidarPoints,
                                              LoadMultiViewImages,
                                              PointsToDepthMaps)


def brute_force(points, boxes, r, min_depth):
    """Per point: undo bda, LiDAR -> camera (4x4), pinhole with K, the 2x3
    image affine, nearest pixel centre, keep the smallest depth; box index by
    an explicit inside test in the box's own frame."""
    n_cam = len(r['cam2img'])
    h, w = r['img_shape']
    depth = np.zeros((n_cam, h, w), np.float32)
    box = np.full((n_cam, h, w), -1, np.int64)
    inv_bda = np.linalg.inv(r['bda'])
    for p in points[:, :3].astype(np.float64):
        inside = -1
        for k, b in enumerate(boxes):
            d = p - b[:3]
            c, s = np.cos(b[6]), np.sin(b[6])
            if (abs(c * d[0] + s * d[1]) <= b[3] / 2
                    and abs(-s * d[0] + c * d[1]) <= b[4] / 2
                    and abs(d[2]) <= b[5] / 2):
                inside = k
                break
        pl = inv_bda @ np.append(p, 1.0)
        for n in range(n_cam):
            x, y, z, _ = r['lidar2cam'][n] @ pl
            if z <= min_depth:
                continue
            k_ = r['cam2img'][n]
            u = (k_[0, 0] * x + k_[0, 1] * y) / z + k_[0, 2]
            v = k_[1, 1] * y / z + k_[1, 2]
            a = r['img_aug'][n]
            u2 = a[0, 0] * u + a[0, 1] * v + a[0, 3]
            v2 = a[1, 0] * u + a[1, 1] * v + a[1, 3]
            col, row = int(np.floor(u2 + 0.5)), int(np.floor(v2 + 0.5))
            if 0 <= col < w and 0 <= row < h:
                if depth[n, row, col] == 0 or z < depth[n, row, col]:
                    depth[n, row, col] = z
                    box[n, row, col] = inside
    return depth, box


def test_depth_maps_equal_brute_force(make_results):
    np.random.seed(4)
    r = make_results(seed=8, num_points=3000)
    r = LoadMultiViewImages()(r)
    r = LoadLidarPoints()(r)
    r = ImageAug3D(final_dim=(64, 128), resize_lim=(0.6, 0.8))(r)
    r = BEVAug()(r)
    out = PointsToDepthMaps(min_depth=1.0)(r)
    ref_depth, ref_box = brute_force(r['points'], r['gt_bboxes_3d'], r, 1.0)
    assert (ref_depth > 0).sum() > 300 and (ref_box >= 0).sum() > 100
    np.testing.assert_allclose(out['gt_depth'], ref_depth, rtol=1e-6, atol=1e-5)
    np.testing.assert_array_equal(out['gt_depth_box'], ref_box)
    assert out['gt_depth'].dtype == np.float32
    assert out['gt_depth_box'].dtype == np.int64


def test_depth_maps_without_bda_and_empty_boxes(make_results):
    r = make_results(seed=9, num_points=500)
    r = LoadMultiViewImages()(LoadLidarPoints()(r))
    r = ImageAug3D(test_mode=True, final_dim=(96, 160))(r)
    r['gt_bboxes_3d'] = np.zeros((0, 9))
    out = PointsToDepthMaps(min_depth=0.5)(r)
    r['bda'] = np.eye(4)
    ref_depth, ref_box = brute_force(r['points'], r['gt_bboxes_3d'], r, 0.5)
    np.testing.assert_allclose(out['gt_depth'], ref_depth, rtol=1e-6, atol=1e-5)
    assert (out['gt_depth_box'] == -1).all()


def test_box_index_of_points_equals_points_in_boxes_with_overlaps():
    """The candidate-pair search gives points_in_boxes' answer, overlapping
    boxes (lowest index wins), rotated boxes and points on no box included."""
    from iabev_plugin.datasets.transforms.depth import box_index_of_points
    from iabev_plugin.structures.boxes import points_in_boxes
    rng = np.random.default_rng(3)
    boxes = np.concatenate([
        rng.uniform(-8, 8, (12, 3)), rng.uniform(0.5, 5, (12, 3)),
        rng.uniform(-np.pi, np.pi, (12, 1))], 1)
    boxes[6:9, :3] = boxes[0, :3] + rng.uniform(-0.5, 0.5, (3, 3))  # overlaps
    points = rng.uniform(-10, 10, (20000, 3))
    expected = points_in_boxes(points, boxes)
    got = box_index_of_points(points, boxes)
    assert (expected >= 0).sum() > 400 and len(np.unique(expected)) > 8
    in_each = np.stack([points_in_boxes(points, boxes[i:i + 1]) == 0
                        for i in range(len(boxes))], 1)
    assert (in_each.sum(1) > 1).sum() > 20        # the overlaps are exercised
    np.testing.assert_array_equal(got, expected)
    assert (box_index_of_points(points[:0], boxes) == -1).all()
    np.testing.assert_array_equal(
        box_index_of_points(points, boxes[:0]), -np.ones(len(points)))
