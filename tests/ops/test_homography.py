"""Warping of depth hypotheses T -> T-1 and ragged bilinear sampling, against
an independent numpy pinhole projection and F.grid_sample."""
import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from iabev_plugin.models.view_transformers.frustum import feature_pixel_centers
from iabev_plugin.ops.homography import (augment_pixels, bilinear_sample,
                                         pixels_to_cells, unaugment_pixels,
                                         warp_depth_hypotheses)


@pytest.fixture(autouse=True, scope='module')
def _one_thread(suite_threads):
    """Tiny tensors: more threads only spin on the shared cores (OpenMP
    barriers make small index_add_ calls 100x slower under load)."""
    threads = torch.get_num_threads()
    torch.set_num_threads(suite_threads)
    yield
    torch.set_num_threads(threads)


def _rot(yaw, pitch, roll):
    cz, sz = math.cos(yaw), math.sin(yaw)
    cy, sy = math.cos(pitch), math.sin(pitch)
    cx, sx = math.cos(roll), math.sin(roll)
    rz = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
    ry = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    rx = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
    return rz @ ry @ rx


# Two cameras: (fx, fy, cx, cy), resize scale, crop (x0, y0), horizontal flip
# of the augmented image (width) or None; pose T -> T-1 as (R, t).
CAMERAS = [
    dict(k_cur=(300.0, 310.0, 161.3, 97.2), k_prev=(300.0, 310.0, 161.3, 97.2),
         scale=0.5, crop=(8.0, 20.0), flip=None,
         rot=_rot(0.03, -0.01, 0.02), trans=np.array([-1.1, 0.07, -0.4])),
    dict(k_cur=(420.0, 415.0, 150.0, 90.5), k_prev=(405.0, 400.0, 152.0, 88.0),
         scale=0.6, crop=(12.0, 9.0), flip=150,
         rot=_rot(-0.05, 0.02, 0.0), trans=np.array([0.3, -0.05, 1.8])),
]


def _aug(cam, uv):
    """numpy: original pixel -> augmented pixel (resize about pixel centres,
    crop, optional flip), written out independently of img_aug."""
    s = cam['scale']
    out = s * (uv + 0.5) - 0.5 - np.array(cam['crop'])
    if cam['flip'] is not None:
        out[..., 0] = cam['flip'] - 1 - out[..., 0]
    return out


def _unaug(cam, uv):
    uv = uv.copy()
    if cam['flip'] is not None:
        uv[..., 0] = cam['flip'] - 1 - uv[..., 0]
    return (uv + np.array(cam['crop']) + 0.5) / cam['scale'] - 0.5


def _matrices(cam):
    def k4(k):
        fx, fy, cx, cy = k
        m = np.eye(4)
        m[0, 0], m[1, 1], m[0, 2], m[1, 2] = fx, fy, cx, cy
        return m

    s = cam['scale']
    aug = np.eye(4)
    aug[0, 0] = aug[1, 1] = s
    aug[:2, 3] = 0.5 * (s - 1) - np.array(cam['crop'])
    if cam['flip'] is not None:
        flip = np.eye(4)
        flip[0, 0], flip[0, 3] = -1, cam['flip'] - 1
        aug = flip @ aug
    pose = np.eye(4)
    pose[:3, :3], pose[:3, 3] = cam['rot'], cam['trans']
    return k4(cam['k_cur']), aug, pose, k4(cam['k_prev']), aug


def _project_numpy(cam, uv_aug, depth):
    """Independent pinhole: augmented pixel of T at depth -> augmented pixel
    of T-1 and depth there."""
    fx, fy, cx, cy = cam['k_cur']
    uv = _unaug(cam, uv_aug)
    x = (uv[..., 0] - cx) / fx * depth
    y = (uv[..., 1] - cy) / fy * depth
    pts = np.stack([x, y, depth], -1) @ cam['rot'].T + cam['trans']
    fx, fy, cx, cy = cam['k_prev']
    u = fx * pts[..., 0] / pts[..., 2] + cx
    v = fy * pts[..., 1] / pts[..., 2] + cy
    return _aug(cam, np.stack([u, v], -1)), pts[..., 2]


def test_warp_matches_independent_projection():
    rng = np.random.default_rng(0)
    mats = [torch.tensor(np.stack(m)) for m in
            zip(*[_matrices(c) for c in CAMERAS])]
    num_p, num_l = 40, 7
    image_index = torch.tensor(rng.integers(0, len(CAMERAS), num_p))
    uv = rng.uniform([0, 0], [150, 90], (num_p, 2))
    depth = rng.uniform(2.0, 60.0, (num_p, num_l))
    uv_prev, z_prev = warp_depth_hypotheses(
        torch.tensor(uv), torch.tensor(depth), image_index, *mats)
    for p in range(num_p):
        cam = CAMERAS[int(image_index[p])]
        ref_uv, ref_z = _project_numpy(cam, uv[p][None].repeat(num_l, 0),
                                       depth[p])
        np.testing.assert_allclose(uv_prev[p].numpy(), ref_uv, atol=1e-4,
                                   rtol=0)
        np.testing.assert_allclose(z_prev[p].numpy(), ref_z, atol=1e-9)


def test_unaugment_inverts_augment():
    _, aug, _, _, _ = _matrices(CAMERAS[1])
    uv = torch.rand(5, 2, dtype=torch.float64) * 100
    back = unaugment_pixels(augment_pixels(uv, torch.tensor(aug)),
                            torch.tensor(aug))
    torch.testing.assert_close(back, uv)
    np.testing.assert_allclose(
        augment_pixels(uv, torch.tensor(aug)).numpy(),
        _aug(CAMERAS[1], uv.numpy()), atol=1e-10)


def test_pixels_to_cells_matches_feature_grid():
    centers = feature_pixel_centers((6, 9), 4, dtype=torch.float64)
    cells = pixels_to_cells(centers, 4)
    rows, cols = torch.meshgrid(torch.arange(6.), torch.arange(9.),
                                indexing='ij')
    torch.testing.assert_close(cells, torch.stack([cols, rows], -1).double())


def _grid_sample_reference(features, image_index, cells):
    num_img, c, h, w = features.shape
    out = []
    for p in range(len(image_index)):
        x, y = cells[p, :, 0], cells[p, :, 1]
        grid = torch.stack([2 * (x + 0.5) / w - 1, 2 * (y + 0.5) / h - 1],
                           -1).view(1, 1, -1, 2)
        i = int(image_index[p])
        s = F.grid_sample(features[i:i + 1], grid, mode='bilinear',
                          padding_mode='zeros', align_corners=False)
        out.append(s.view(c, -1).t())
    return torch.stack(out)


def test_bilinear_sample_equals_grid_sample_and_gradcheck():
    g = torch.Generator().manual_seed(1)
    features = torch.randn(3, 4, 5, 7, dtype=torch.float64, generator=g,
                           requires_grad=True)
    image_index = torch.tensor([0, 2, 1, 2, 0])
    # inside, on the border and fully outside the map
    cells = torch.rand(5, 6, 2, dtype=torch.float64, generator=g) \
        * torch.tensor([9.0, 7.0], dtype=torch.float64) - 1.0
    cells[0, 0] = torch.tensor([-3.0, 2.0])
    cells[1, 1] = torch.tensor([6.5, 4.5])
    out = bilinear_sample(features, image_index, cells)
    ref = _grid_sample_reference(features, image_index, cells)
    torch.testing.assert_close(out, ref, rtol=0, atol=1e-12)
    assert float(out[0, 0].detach().abs().max()) == 0.0
    # gradients equal grid_sample's, and gradcheck
    w = torch.randn_like(out)
    (ga,) = torch.autograd.grad((out * w).sum(), features)
    (gb,) = torch.autograd.grad((ref * w).sum(), features)
    torch.testing.assert_close(ga, gb, rtol=0, atol=1e-12)
    assert torch.autograd.gradcheck(
        lambda f: bilinear_sample(f, image_index, cells), (features,))


def test_bilinear_sample_empty_and_bad_shapes():
    features = torch.randn(2, 3, 4, 4, requires_grad=True)
    out = bilinear_sample(features, torch.zeros(0, dtype=torch.long),
                          torch.zeros(0, 5, 2))
    assert out.shape == (0, 5, 3)
    out.sum().backward()
    assert torch.equal(features.grad, torch.zeros_like(features))
    with pytest.raises(ValueError, match='cells'):
        bilinear_sample(features, torch.zeros(3, dtype=torch.long),
                        torch.zeros(2, 5, 2))
