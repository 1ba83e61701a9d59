"""Det3DDataSample: typed fields, dict-style geometry, ``.to`` moves everything."""
import pytest
import torch
from mmengine.structures import InstanceData

from iabev_plugin.structures.camera_geometry import BatchCameraGeometry
from iabev_plugin.structures.data_sample import CameraGeometry, Det3DDataSample


def make_sample(seed):
    g = torch.Generator().manual_seed(seed)
    s = Det3DDataSample(metainfo=dict(token=f't{seed}', num_cams=2))
    s.geometry = CameraGeometry(cam2img=torch.rand(2, 2, 4, 4, generator=g),
                                bda=torch.rand(4, 4, generator=g))
    gt = InstanceData()
    gt.bboxes_3d = torch.rand(3, 9, generator=g)
    gt.labels_3d = torch.tensor([0, 4, 9])
    s.gt_instances_3d = gt
    s.gt_depth = torch.rand(2, 4, 5, generator=g)
    return s


def test_typed_fields_and_geometry_access():
    s = make_sample(0)
    assert s.geometry['cam2img'] is s.geometry.cam2img
    assert 'bda' in s.geometry and 'prev2cur' not in s.geometry
    with pytest.raises(KeyError, match='prev2cur'):
        s.geometry['prev2cur']
    with pytest.raises(AssertionError):
        s.gt_instances_3d = {'bboxes_3d': torch.zeros(0, 9)}
    with pytest.raises(AssertionError):
        s.geometry = {'bda': torch.eye(4)}
    assert s.gt_instances_3d.labels_3d.tolist() == [0, 4, 9]
    assert s.metainfo['token'] == 't0'


def test_to_moves_nested_geometry_and_stack():
    s = make_sample(1)
    d = s.to(torch.float64)   # what the preprocessor's cast does, for a dtype
    assert d.geometry.cam2img.dtype == torch.float64
    assert d.gt_depth.dtype == torch.float64
    torch.testing.assert_close(d.geometry.bda, s.geometry.bda.double())
    batch = BatchCameraGeometry.from_samples([make_sample(1), make_sample(2)])
    assert batch['bda'].shape == (2, 4, 4) and batch.bda is batch['bda']
    torch.testing.assert_close(batch['bda'][0], s.geometry.bda)
    torch.testing.assert_close(batch['cam2img'][1], make_sample(2).geometry.cam2img)
