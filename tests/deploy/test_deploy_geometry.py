"""The export graph's geometry: the adjugate inverse against linalg.inv and
the export voxel index against LSSViewTransformer.voxel_index."""
import copy

import pytest
import torch
from mmengine.dataset import pseudo_collate

from iabev_plugin.deploy.geometry import frustum_voxel_index, inverse_4x4
from iabev_plugin.registry import DATASETS
from iabev_plugin.structures.camera_geometry import BatchCameraGeometry


def test_inverse_equals_linalg_inv():
    gen = torch.Generator().manual_seed(0)
    m = torch.randn(7, 3, 4, 4, generator=gen, dtype=torch.float64) \
        + 3 * torch.eye(4, dtype=torch.float64)
    torch.testing.assert_close(inverse_4x4(m), torch.linalg.inv(m),
                               rtol=1e-12, atol=1e-12)
    # a camera intrinsic with realistic entries, in float32
    k = torch.tensor([[1266.4, 0.0, 816.3, 0.0], [0.0, 1266.4, 491.5, 0.0],
                      [0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0]])
    torch.testing.assert_close(inverse_4x4(k) @ k, torch.eye(4), rtol=0,
                               atol=1e-6)
    with pytest.raises(ValueError, match=r'\(\.\.\., 4, 4\)'):
        inverse_4x4(torch.eye(3))


def test_voxel_index_equals_the_view_transformer(tiny_cfgs, tiny_models):
    """Training-pipeline geometry (image rotation, flip, BEV rotation and
    scale; frame T-1 through prev2cur): the indices are identical."""
    cfg, model = tiny_cfgs['bevdepth'], tiny_models['bevdepth']
    dataset = DATASETS.build(copy.deepcopy(cfg.train_dataloader.dataset))
    torch.manual_seed(0)
    data = model.data_preprocessor(pseudo_collate([dataset[1], dataset[2]]),
                                   False)
    geometry = data['inputs']['geometry']
    assert not torch.allclose(geometry['bda'][0], torch.eye(4))
    vt = model.view_transformer
    feat_hw = tuple(s // vt.feat_stride
                    for s in data['inputs']['imgs'].shape[-2:])
    inside = 0
    for frame in range(2):
        geo = BatchCameraGeometry.of(geometry).frame(frame)
        ref = vt.voxel_index(feat_hw, geo['cam2img'], geo['img_aug'],
                             geo['cam2bev'])
        got = frustum_voxel_index(feat_hw, vt.feat_stride, vt.depth_bins,
                                  vt.bev, geo['cam2img'], geo['img_aug'],
                                  geo['cam2bev'])
        # exact: both are float64 (lss.voxel_index's docstring); float32
        # put ~4 in 2.4M points across a cell boundary, float64 rounding is
        # 2^29 times finer, so a flip would mean a different geometry
        assert torch.equal(got, ref)
        inside += int((ref >= 0).sum())
    assert inside > 0.2 * 2 * ref.numel()
