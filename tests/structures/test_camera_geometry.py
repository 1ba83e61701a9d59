"""BatchCameraGeometry: frame chains against numpy, stacking, errors."""
import numpy as np
import pytest
import torch

from iabev_plugin.structures.camera_geometry import BatchCameraGeometry
from iabev_plugin.structures.data_sample import CameraGeometry, Det3DDataSample
from iabev_plugin.structures.geometry import bda_matrix


def _rigid(rng):
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    m = np.eye(4)
    m[:3, :3] = q * np.sign(np.linalg.det(q))
    m[:3, 3] = rng.normal(size=3) * 5
    return m


def _sample(rng, n=3):
    f = lambda a: torch.tensor(np.asarray(a), dtype=torch.float32)  # noqa: E731
    s = Det3DDataSample()
    s.geometry = CameraGeometry(
        cam2img=f([[np.diag([500.0 + i, 510.0, 1, 1]) for i in range(n)]] * 2),
        cam2lidar=f([[_rigid(rng) for _ in range(n)] for _ in range(2)]),
        img_aug=f([[np.eye(4)] * n] * 2),
        bda=f(bda_matrix(rng.uniform(-20, 20), 1.05, True, False)),
        prev2cur=f(_rigid(rng)),
        cur2prev_cam=f([_rigid(rng) for _ in range(n)]))
    return s


def test_frame_chains_match_numpy():
    rng = np.random.default_rng(0)
    samples = [_sample(rng), _sample(rng)]
    geo = BatchCameraGeometry.from_samples(samples, (64, 176))
    assert (geo.batch_size, geo.num_frames, geo.num_cams) == (2, 2, 3)
    for frame in (0, 1):
        g = geo.frame(frame)
        assert g.img_hw == (64, 176) and g.batch is geo and g.num_cams == 3
        for b, s in enumerate(samples):
            sg = {k: v.double().numpy() for k, v in s.geometry.items()}
            for n in range(3):
                ref = sg['bda'] @ (sg['prev2cur'] if frame else np.eye(4)) \
                    @ sg['cam2lidar'][frame, n]
                np.testing.assert_allclose(g.cam2bev[b, n].double().numpy(), ref,
                                           rtol=1e-5, atol=1e-4)
                np.testing.assert_allclose(
                    g.bev2cam[b, n].double().numpy(), np.linalg.inv(ref),
                    rtol=1e-4, atol=1e-4)
        assert g['cam2img'] is g.cam2img
    pair = geo.stereo_pair()
    torch.testing.assert_close(pair['cam2img_prev'], geo['cam2img'][:, 1])
    torch.testing.assert_close(pair['cur2prev_cam'], geo['cur2prev_cam'])


def test_of_accepts_dicts_and_errors_name_the_field():
    eye = torch.eye(4).expand(1, 2, 3, 4, 4)
    geo = BatchCameraGeometry.of(dict(cam2img=eye, img_aug=eye, cam2lidar=eye,
                                      bda=torch.eye(4)[None]), img_hw=(32, 64))
    assert BatchCameraGeometry.of(geo) is geo and geo.img_hw == (32, 64)
    assert set(geo) == {'cam2img', 'img_aug', 'cam2lidar', 'bda'}
    with pytest.raises(KeyError, match='prev2cur'):
        geo.frame(1)
    with pytest.raises(ValueError, match='frame 2'):
        geo.frame(2)
    with pytest.raises(ValueError, match=r"geometry\['cam2img'\]"):
        BatchCameraGeometry(dict(cam2img=torch.eye(4)[None]))
    a, b = Det3DDataSample(), Det3DDataSample()
    a.geometry = CameraGeometry(bda=torch.eye(4))
    b.geometry = CameraGeometry(prev2cur=torch.eye(4))
    with pytest.raises(KeyError, match=r'data_samples\[1\]'):
        BatchCameraGeometry.from_samples([a, b])
