"""bev_pool_scatter (the export path of BEV pooling) against bev_pool:
forward and backward in torch, forward in onnxruntime."""
import pytest
import torch

from iabev_plugin.ops import bev_pool
from iabev_plugin.ops.bev_pool_export import bev_pool_scatter


def random_case(num_points=40, num_bins=9, channels=5, num_voxels=30,
                seed=0, dtype=torch.float64):
    """Rays of contiguous voxel runs with -1s, voxels shared by pixels."""
    gen = torch.Generator().manual_seed(seed)
    depth = torch.rand(num_points, num_bins, generator=gen, dtype=dtype)
    context = torch.randn(num_points, channels, generator=gen, dtype=dtype)
    index = torch.randint(0, num_voxels, (num_points, num_bins),
                          generator=gen).sort(1).values
    index[torch.rand(num_points, num_bins, generator=gen) < 0.3] = -1
    grad_out = torch.randn(num_voxels, channels, generator=gen, dtype=dtype)
    return depth, context, index, num_voxels, grad_out


def _forward_backward(fn, depth, context, index, num_voxels, grad_out):
    d = depth.detach().clone().requires_grad_()
    c = context.detach().clone().requires_grad_()
    out = fn(d, c, index, num_voxels)
    out.backward(grad_out)
    return out.detach(), d.grad, c.grad


@pytest.mark.parametrize('dtype,tol', [(torch.float64, 1e-12),
                                       (torch.float32, 1e-5)])
def test_forward_and_backward_equal_bev_pool(dtype, tol):
    case = random_case(dtype=dtype)
    assert (case[2] < 0).any()
    got = _forward_backward(bev_pool_scatter, *case)
    ref = _forward_backward(bev_pool, *case)
    for name, g, r in zip(('out', 'grad_depth', 'grad_context'), got, ref):
        assert g.dtype == dtype
        torch.testing.assert_close(g, r, rtol=tol, atol=tol, msg=name)
    assert float(ref[0].abs().max()) > 0.5


def test_half_inputs_accumulate_in_float32():
    depth, context, index, num_voxels, _ = random_case(dtype=torch.float32)
    got = bev_pool_scatter(depth.bfloat16(), context.bfloat16(), index,
                           num_voxels)
    ref = bev_pool(depth.bfloat16(), context.bfloat16(), index, num_voxels)
    assert got.dtype == torch.bfloat16
    torch.testing.assert_close(got.float(), ref.float(), rtol=0, atol=2e-2)


def test_shape_errors_name_the_tensor():
    depth, context, index, num_voxels, _ = random_case()
    with pytest.raises(ValueError, match='voxel_index'):
        bev_pool_scatter(depth, context, index[:-1], num_voxels)


def test_onnxruntime_forward_equals_bev_pool(tmp_path):
    ort = pytest.importorskip('onnxruntime')
    pytest.importorskip('onnx')
    from torch.export import Dim

    class Pool(torch.nn.Module):
        def forward(self, depth, context, index):
            return bev_pool_scatter(depth, context, index, 30)

    depth, context, index, num_voxels, _ = random_case(dtype=torch.float32)
    points = Dim('points', min=0, max=1 << 20)
    path = str(tmp_path / 'pool.onnx')
    torch.onnx.export(Pool(), (depth, context, index), path, dynamo=True,
                      opset_version=18, input_names=['d', 'c', 'i'],
                      dynamic_shapes=({0: points}, {0: points}, {0: points}),
                      external_data=False)
    session = ort.InferenceSession(path, providers=['CPUExecutionProvider'])
    for seed, num_points in ((1, 40), (2, 123)):     # another P than traced
        depth, context, index, _, _ = random_case(
            num_points=num_points, seed=seed, dtype=torch.float32)
        out, = session.run(None, dict(d=depth.numpy(), c=context.numpy(),
                                      i=index.numpy()))
        ref = bev_pool(depth, context, index, num_voxels)
        torch.testing.assert_close(torch.from_numpy(out), ref, rtol=1e-5,
                                   atol=1e-5)
