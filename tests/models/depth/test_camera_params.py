"""The 27-number camera descriptor against BEVDepth's layout written out by hand."""
import math

import numpy as np
import pytest
import torch

from iabev_plugin.models.depth import MLP_INPUT_DIM, build_mlp_input
from iabev_plugin.structures.camera_geometry import BatchCameraGeometry


def _rot_z(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])


def _camera(n):
    """Intrinsics, an image augmentation (scale, rotate, shift) and extrinsics."""
    fx, fy, cx, cy = 1000.0 + n, 990.0 + 2 * n, 800.0 - n, 450.0 + n
    cam2img = np.eye(4)
    cam2img[:3, :3] = [[fx, 0, cx], [0, fy, cy], [0, 0, 1]]
    a = 0.1 * (n + 1)
    img_aug = np.eye(4)
    img_aug[:2, :2] = 0.44 * np.array([[math.cos(a), -math.sin(a)],
                                       [math.sin(a), math.cos(a)]])
    img_aug[:2, 3] = [-10.0 - n, -20.0 + n]
    cam2lidar = np.eye(4)
    cam2lidar[:3, :3] = _rot_z(0.3 * n) @ np.array([[0, 0, 1], [-1, 0, 0], [0, -1, 0.]])
    cam2lidar[:3, 3] = [1.5 + n, -0.2 * n, 1.8]
    return cam2img, img_aug, cam2lidar


def _bda(b):
    m = np.eye(4)
    m[:3, :3] = _rot_z(0.2 * b) * (1.05 if b else 1.0)
    m[1, :] *= -1 if b else 1  # a flip of y in the second sample
    return m


def expected_vector(cam2img, img_aug, cam2lidar, bda):
    k, a, e, b = cam2img, img_aug, cam2lidar, bda
    return np.array([
        k[0, 0], k[1, 1], k[0, 2], k[1, 2],
        a[0, 0], a[0, 1], a[0, 3], a[1, 0], a[1, 1], a[1, 3],
        b[0, 0], b[0, 1], b[1, 0], b[1, 1], b[2, 2],
        e[0, 0], e[0, 1], e[0, 2], e[0, 3],
        e[1, 0], e[1, 1], e[1, 2], e[1, 3],
        e[2, 0], e[2, 1], e[2, 2], e[2, 3]])


def test_vector_equals_direct_formula():
    b_size, n_cams = 2, 3
    keys = ('cam2img', 'img_aug', 'cam2lidar')
    mats = {k: np.zeros((b_size, n_cams, 4, 4)) for k in keys}
    bda = np.stack([_bda(b) for b in range(b_size)])
    expected = np.zeros((b_size, n_cams, MLP_INPUT_DIM))
    for b in range(b_size):
        for n in range(n_cams):
            k, a, e = _camera(n + 3 * b)
            for key, mat in zip(keys, (k, a, e)):
                mats[key][b, n] = mat
            expected[b, n] = expected_vector(k, a, e, bda[b])
    t = {k: torch.tensor(v, dtype=torch.float32) for k, v in mats.items()}
    got = build_mlp_input(t['cam2img'], t['img_aug'], t['cam2lidar'],
                          torch.tensor(bda, dtype=torch.float32))
    assert got.shape == (b_size, n_cams, 27)
    np.testing.assert_allclose(got.numpy(), expected, rtol=1e-6, atol=1e-5)


def test_from_geometry_bundle_picks_frame():
    k0, a0, e0 = _camera(0)
    k1, a1, e1 = _camera(5)
    stack = lambda x, y: torch.tensor(np.stack([x, y])[None, :, None],  # noqa: E731
                                      dtype=torch.float32)  # (B=1, F=2, N=1, 4, 4)
    geometry = dict(cam2img=stack(k0, k1), img_aug=stack(a0, a1),
                    cam2lidar=stack(e0, e1),
                    bda=torch.tensor(_bda(1)[None], dtype=torch.float32),
                    prev2cur=torch.eye(4)[None])
    bundle = BatchCameraGeometry(geometry)
    for frame, (k, a, e) in enumerate([(k0, a0, e0), (k1, a1, e1)]):
        g = bundle.frame(frame)
        got = build_mlp_input(g.cam2img, g.img_aug, g.cam2lidar, g.bda)
        np.testing.assert_allclose(got[0, 0].numpy(),
                                   expected_vector(k, a, e, _bda(1)),
                                   rtol=1e-6, atol=1e-5)
    with pytest.raises(KeyError, match='bda'):
        BatchCameraGeometry({k: v for k, v in geometry.items()
                             if k != 'bda'}).frame(0)


def test_shape_errors_name_the_tensor():
    eye = torch.eye(4).expand(2, 3, 4, 4)
    with pytest.raises(ValueError, match='img_aug'):
        build_mlp_input(eye, eye[:, :2], eye, torch.eye(4).expand(2, 4, 4))
    with pytest.raises(ValueError, match='bda'):
        build_mlp_input(eye, eye, eye, torch.eye(4).expand(3, 4, 4))
    with pytest.raises(ValueError, match='cam2img'):
        build_mlp_input(eye[..., :3, :3], eye, eye, torch.eye(4).expand(2, 4, 4))
