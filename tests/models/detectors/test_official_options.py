"""The detector options of the official-conventions config:
``camera_params_frame='key'`` (BEVDepth's DepthNet gets frame T's camera
descriptor for every frame) and a sample's ``bev2lidar`` (predictions of a
model in BEVDepth's ego frame go back to the LiDAR frame)."""
import copy
from pathlib import Path

import numpy as np
import pytest
import torch
from mmengine.config import Config
from mmengine.dataset import pseudo_collate
from mmengine.registry import DefaultScope

import iabev_plugin  # noqa: F401  (registers the modules)
from iabev_plugin.registry import DATASETS, MODELS
from iabev_plugin.structures import transform_boxes

REPO = Path(__file__).resolve().parents[3]
TINY_CONFIG = REPO / 'configs' / 'tests' / 'bevdepth_tiny_synthetic.py'


@pytest.fixture(scope='module')
def tiny_cfg(synthetic_infos):
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv('IABEV_TINY_DATA_ROOT', f"{synthetic_infos['root']}/")
        mp.setenv('IABEV_TINY_INFO_ROOT',
                  f"{Path(synthetic_infos['train']).parent}/")
        return Config.fromfile(str(TINY_CONFIG))


@pytest.fixture(scope='module')
def scope(suite_threads):
    threads = torch.get_num_threads()
    torch.set_num_threads(suite_threads)
    with DefaultScope.overwrite_default_scope('iabev'):
        yield
    torch.set_num_threads(threads)


@pytest.fixture(scope='module')
def samples(tiny_cfg, scope):
    dataset = DATASETS.build(copy.deepcopy(tiny_cfg.train_dataloader.dataset))
    state = np.random.get_state()
    np.random.seed(0)
    out = [dataset[1], dataset[2]]
    np.random.set_state(state)
    assert not out[0]['data_samples'].prev_is_self
    return out


def _build(tiny_cfg, **kwargs):
    torch.manual_seed(0)
    cfg = copy.deepcopy(tiny_cfg.model)
    cfg.update(kwargs)
    model = MODELS.build(cfg)
    model.init_weights()
    return model.eval()


def _descriptors(model, data):
    """The mlp_input of every depth-net call (frame T first, then T-1)."""
    seen = []
    handle = model.depth_net.register_forward_hook(
        lambda m, args, out: seen.append(args[1].detach().clone()))
    try:
        with torch.no_grad():
            model(**copy.deepcopy(data), mode='predict')
    finally:
        handle.remove()
    return seen


def test_key_frame_camera_descriptor(tiny_cfg, samples, scope):
    own = _build(tiny_cfg)
    key = _build(tiny_cfg, camera_params_frame='key')
    data = own.data_preprocessor(pseudo_collate(copy.deepcopy(samples)), False)
    d_own, d_key = _descriptors(own, data), _descriptors(key, data)
    assert len(d_own) == len(d_key) == 2
    torch.testing.assert_close(d_key[0], d_own[0])   # frame T: the same
    torch.testing.assert_close(d_key[1], d_key[0])   # T-1 gets T's
    # (in our LiDAR frame the T-1 descriptor differs only by the cameras'
    # time offsets: the extrinsics columns, 15-26)
    assert not torch.equal(d_own[1][..., 15:], d_own[0][..., 15:])
    torch.testing.assert_close(d_own[1][..., :15], d_own[0][..., :15])
    with pytest.raises(ValueError, match='camera_params_frame'):
        _build(tiny_cfg, camera_params_frame='prev')


def test_bev2lidar_maps_the_predictions(tiny_cfg, samples, scope):
    model = _build(tiny_cfg)
    data = model.data_preprocessor(pseudo_collate(copy.deepcopy(samples)), False)
    with torch.no_grad():
        plain = model(**copy.deepcopy(data), mode='predict')
    a = np.deg2rad(93.0)
    bev2lidar = np.array([[np.cos(a), -np.sin(a), 0, 0.9],
                          [np.sin(a), np.cos(a), 0, -0.1],
                          [0, 0, 1, -1.8], [0, 0, 0, 1]])
    moved_data = copy.deepcopy(data)
    for s in moved_data['data_samples']:
        s.set_metainfo(dict(bev2lidar=bev2lidar))
    with torch.no_grad():
        moved = model(**moved_data, mode='predict')
    for p, m in zip(plain, moved):
        ref = transform_boxes(p.pred_instances_3d.bboxes_3d.double(), bev2lidar)
        got = m.pred_instances_3d.bboxes_3d.double()
        torch.testing.assert_close(got[:, :6], ref[:, :6], atol=1e-4, rtol=1e-5)
        dyaw = torch.remainder(got[:, 6] - ref[:, 6] + np.pi, 2 * np.pi) - np.pi
        assert dyaw.abs().max() < 1e-4
        torch.testing.assert_close(got[:, 7:], ref[:, 7:], atol=1e-4, rtol=1e-5)
