"""ONNX export of the deformable convolution (``DepthNet(use_dcn=True)``,
BEVDepth's nuScenes DepthNet): the pure-PyTorch op in onnxruntime against
the eager op and against an independent brute-force reference (loops over
output pixels and taps, bilinear sampling written out in numpy), then a
whole tiny detector with the DCN exported and run in onnxruntime.

The full-size check (the R50 nuScenes config at 256x704, 6 cameras, 2
frames) is ``benchmarks/export_dcn_parity.py``; its record is
``benchmarks/results/export_dcn_parity.json``.
"""
import copy
import math

import numpy as np
import onnx
import pytest
import torch
import torch.nn as nn
from mmengine.dataset import pseudo_collate

from iabev_plugin.deploy import ExportableDetector
from iabev_plugin.deploy.inputs import graph_inputs
from iabev_plugin.deploy.geometry import voxel_indices_export
from iabev_plugin.deploy.onnx_export import (PARITY_TARGETS, OrtModel,
                                             compare_outputs, export_onnx)
from iabev_plugin.models.view_transformers.frustum import voxel_indices
from iabev_plugin.ops.deform_conv import DeformConv2dPack, deform_conv2d
from export_helpers import build_tiny_model

OPSET = 18
# eager vs onnxruntime of the op alone: float32 rounding of the sampling
# positions (grid normalisation) and of the matmul's summation order
OP_ATOL = 1e-4
# brute force in float64 against the float32 op
REF_ATOL = 1e-4


# ------------------------------------------------------- brute force ref --
def _bilinear_zero_pad(img: np.ndarray, y: float, x: float) -> np.ndarray:
    """All channels of img (C, H, W) at the real position (y, x): the four
    integer neighbours weighted by their areas, neighbours outside the image
    count as zero (torchvision's / mmcv's ``bilinear_interpolate``)."""
    _, height, width = img.shape
    y0, x0 = math.floor(y), math.floor(x)
    out = np.zeros(img.shape[0], np.float64)
    for yy in (y0, y0 + 1):
        for xx in (x0, x0 + 1):
            area = (1 - abs(y - yy)) * (1 - abs(x - xx))
            if 0 <= yy < height and 0 <= xx < width and area > 0:
                out += area * img[:, yy, xx]
    return out


def brute_force_deform_conv2d(x, offset, weight, bias, stride, padding,
                              dilation, mask=None) -> np.ndarray:
    """Deformable conv by its definition, one output pixel at a time:
    ``out[b, o, ho, wo] = bias[o] + sum_{c in group(o), i, j} w[o, c, i, j]
    * m * bilinear(x[b, c], ho s + i d - p + dy, wo s + j d - p + dx)`` with
    the (dy, dx) of the channel's offset group and tap ``i * kw + j``."""
    x, offset, weight = (np.asarray(t, np.float64) for t in (x, offset,
                                                              weight))
    mask = None if mask is None else np.asarray(mask, np.float64)
    batch, c_in = x.shape[:2]
    c_out, c_per_group, kh, kw = weight.shape
    groups = c_in // c_per_group
    taps = kh * kw
    off_groups = offset.shape[1] // (2 * taps)
    c_per_off = c_in // off_groups
    h_out, w_out = offset.shape[2:]
    out = np.zeros((batch, c_out, h_out, w_out))
    for b in range(batch):
        for ho in range(h_out):
            for wo in range(w_out):
                # sampled columns (C_in, kh, kw) of this output pixel
                col = np.zeros((c_in, kh, kw))
                for g in range(off_groups):
                    chans = slice(g * c_per_off, (g + 1) * c_per_off)
                    for i in range(kh):
                        for j in range(kw):
                            k = i * kw + j
                            dy = offset[b, 2 * (g * taps + k), ho, wo]
                            dx = offset[b, 2 * (g * taps + k) + 1, ho, wo]
                            y = ho * stride[0] - padding[0] + i * dilation[0]
                            xx = wo * stride[1] - padding[1] + j * dilation[1]
                            v = _bilinear_zero_pad(x[b, chans], y + dy,
                                                   xx + dx)
                            if mask is not None:
                                v = v * mask[b, g * taps + k, ho, wo]
                            col[chans, i, j] = v
                for o in range(c_out):
                    g = o // (c_out // groups)
                    cg = col[g * c_per_group:(g + 1) * c_per_group]
                    out[b, o, ho, wo] = (weight[o] * cg).sum()
    if bias is not None:
        out += np.asarray(bias, np.float64).reshape(1, -1, 1, 1)
    return out


# --------------------------------------------------------- the op alone --
class _DeformConvOp(nn.Module):
    """deform_conv2d with fixed weights; offsets (and mask) are inputs."""

    def __init__(self, weight, bias, stride, padding, dilation):
        super().__init__()
        self.register_buffer('weight', weight)
        self.register_buffer('bias', bias)
        self.stride, self.padding, self.dilation = stride, padding, dilation

    def forward(self, x, offset, mask=None):
        return deform_conv2d(x, offset, self.weight, self.bias, self.stride,
                             self.padding, self.dilation, mask)


# (c_in, c_out, groups, off_groups, (kh, kw), stride, padding, dilation,
#  (H, W), modulated)
OP_CASES = {
    'v1_groups4_like_bevdepth': (8, 8, 4, 1, (3, 3), (1, 1), (1, 1), (1, 1),
                                 (6, 9), False),
    'v2_stride2_deform_groups2': (4, 6, 2, 2, (3, 3), (2, 2), (1, 1),
                                  (1, 1), (7, 6), True),
    'v1_rect_kernel_dilated': (3, 2, 1, 1, (2, 3), (1, 1), (0, 2), (2, 1),
                               (6, 7), False),
}


def _op_case(name, batch, seed=0):
    c_in, c_out, groups, off_g, (kh, kw), s, p, d, (h, w), modulated = \
        OP_CASES[name]
    gen = torch.Generator().manual_seed(seed)
    h_out = (h + 2 * p[0] - d[0] * (kh - 1) - 1) // s[0] + 1
    w_out = (w + 2 * p[1] - d[1] * (kw - 1) - 1) // s[1] + 1
    x = torch.randn(batch, c_in, h, w, generator=gen)
    # offsets of a few pixels: fractional positions, many outside the image
    offset = 2.5 * torch.randn(batch, 2 * off_g * kh * kw, h_out, w_out,
                               generator=gen)
    mask = torch.rand(batch, off_g * kh * kw, h_out, w_out,
                      generator=gen) if modulated else None
    weight = torch.randn(c_out, c_in // groups, kh, kw, generator=gen)
    bias = torch.randn(c_out, generator=gen)
    return x, offset, mask, weight, bias, s, p, d


@pytest.mark.parametrize('name', sorted(OP_CASES))
def test_exported_op_equals_eager_and_brute_force(name, tmp_path):
    """Exported at batch 2 (dynamic), run at batch 3 on other values."""
    x, offset, mask, weight, bias, s, p, d = _op_case(name, batch=2)
    module = _DeformConvOp(weight, bias, s, p, d).eval()
    args = (x, offset) if mask is None else (x, offset, mask)
    names = ['x', 'offset', 'mask'][:len(args)]
    batch = torch.export.Dim('batch', min=1, max=64)
    path = str(tmp_path / 'dcn.onnx')
    torch.onnx.export(module, args, path, input_names=names,
                      output_names=['out'], opset_version=OPSET, dynamo=True,
                      dynamic_shapes={n: {0: batch} for n in names},
                      verbose=False)
    ops = {node.op_type for node in onnx.load(path).graph.node}
    assert 'GridSample' in ops, ops
    session = OrtModel(path, threads=1)

    x, offset, mask, *_ = _op_case(name, batch=3, seed=1)
    feed = dict(zip(names, (x, offset, mask)))
    ort_out = session(feed)['out']
    with torch.no_grad():
        eager = module(x, offset, mask).numpy()
    ref = brute_force_deform_conv2d(x, offset, weight, bias, s, p, d, mask)
    assert ort_out.shape == eager.shape == ref.shape
    # the reference is not vacuous: the samples move and leave the image
    plain = torch.nn.functional.conv2d(x, weight, bias, s, p, d,
                                       groups=x.shape[1] // weight.shape[1])
    if mask is None:
        assert np.abs(ref - plain.numpy()).max() > 0.5
    np.testing.assert_allclose(eager, ref, atol=REF_ATOL, rtol=0)
    np.testing.assert_allclose(ort_out, ref, atol=REF_ATOL, rtol=0)
    np.testing.assert_allclose(ort_out, eager, atol=OP_ATOL, rtol=0)


def test_positions_on_the_border_and_outside(tmp_path):
    """Integer and half-integer sampling positions on and just beyond the
    image border (where zero padding starts), and far outside: eager,
    onnxruntime and the brute force agree."""
    gen = torch.Generator().manual_seed(3)
    x = torch.randn(1, 2, 4, 5, generator=gen)
    weight = torch.randn(2, 2, 3, 3, generator=gen)
    steps = torch.tensor([-1.5, -1.0, -0.5, 0.0, 0.5, 1.0, 2.0, 7.0, -9.0])
    offset = steps[torch.randint(0, len(steps), (1, 18, 4, 5),
                                 generator=gen)]
    module = _DeformConvOp(weight, None, (1, 1), (1, 1), (1, 1)).eval()
    path = str(tmp_path / 'dcn_border.onnx')
    torch.onnx.export(module, (x, offset), path, input_names=['x', 'offset'],
                      output_names=['out'], opset_version=OPSET, dynamo=True,
                      verbose=False)
    ort_out = OrtModel(path, threads=1)(dict(x=x, offset=offset))['out']
    with torch.no_grad():
        eager = module(x, offset).numpy()
    ref = brute_force_deform_conv2d(x, offset, weight, None, (1, 1), (1, 1),
                                    (1, 1))
    np.testing.assert_allclose(eager, ref, atol=REF_ATOL, rtol=0)
    np.testing.assert_allclose(ort_out, ref, atol=REF_ATOL, rtol=0)


# -------------------------------------------------- a detector with DCN --
def _tiny_dcn_model(cfg):
    """The tiny BEVDepth with ``use_dcn=True`` and offsets of about a pixel
    (conv_offset is zero-initialised: the DCN would be a plain conv)."""
    cfg = copy.deepcopy(cfg)
    cfg.model.depth_net.use_dcn = True
    cfg.model.depth_net.dcn_groups = 4
    model = build_tiny_model(cfg)
    dcn = model.depth_net.depth_conv[4]
    assert isinstance(dcn, DeformConv2dPack)
    gen = torch.Generator().manual_seed(2)
    with torch.no_grad():
        dcn.conv_offset.weight.copy_(torch.randn(
            dcn.conv_offset.weight.shape, generator=gen) * 0.05)
        dcn.conv_offset.bias.copy_(torch.randn(
            dcn.conv_offset.bias.shape, generator=gen) * 0.7)
    return model


def _eager_heads(model, wrapper, batch):
    captured = []
    hook = model.bbox_head.register_forward_hook(
        lambda mod, args, out: captured.append(out))
    try:
        inputs, data = graph_inputs(model, copy.deepcopy(batch),
                                    wrapper.input_names())
        with torch.no_grad():
            model(**data, mode='predict')
    finally:
        hook.remove()
    heads = {f'task{t}_{n}': captured[0][t][n]
             for t, maps in enumerate(wrapper.task_maps) for n in maps}
    return inputs, heads


def test_tiny_bevdepth_with_dcn_exports_with_parity(tiny_cfgs, val_sets,
                                                    tmp_path):
    model = _tiny_dcn_model(tiny_cfgs['bevdepth'])
    wrapper = ExportableDetector(model, decode=False).eval()
    dataset = val_sets['bevdepth']
    example, _ = graph_inputs(model, pseudo_collate([dataset[0], dataset[1]]),
                              wrapper.input_names())
    path = str(tmp_path / 'model.onnx')
    export_onnx(wrapper, example, path)
    assert 'GridSample' in {n.op_type for n in onnx.load(path).graph.node}
    session = OrtModel(path, threads=1)

    batch = pseudo_collate([dataset[2], dataset[3]])
    inputs, heads = _eager_heads(model, wrapper, batch)
    stats = compare_outputs(session(inputs), heads, list(heads))
    worst = max(s['max_abs'] for s in stats.values())
    assert worst <= PARITY_TARGETS['head_max_abs'], stats
    assert max(s['max_rel'] for s in stats.values()) <= 1e-3, stats

    # the DCN's offsets matter to these outputs: with them zeroed (a plain
    # grouped conv) the heads move by far more than the tolerance
    dcn = model.depth_net.depth_conv[4]
    with torch.no_grad():
        dcn.conv_offset.weight.zero_()
        dcn.conv_offset.bias.zero_()
    _, plain = _eager_heads(model, wrapper, batch)
    moved = max(float((plain[k] - heads[k]).abs().max()) for k in heads)
    assert moved > 100 * max(worst, 1e-6), (moved, worst)


# ------------------------------------------- cells next to a boundary --
class _VoxelIndex(nn.Module):
    def __init__(self, bev):
        super().__init__()
        self.bev = bev

    def forward(self, points):
        return voxel_indices_export(points, self.bev['x'], self.bev['y'],
                                    self.bev['z'])


def test_cells_of_points_next_to_a_boundary_in_onnxruntime(tmp_path):
    """Found by the R50 nuScenes DCN parity run (a frustum point 2e-7 cells
    from a boundary changed cell in onnxruntime): the exported BEV cell
    index equals eager's ``voxel_indices`` for float64 points 1e-7 ... 2e-6
    m on either side of cell boundaries (with float32-rounded bounds,
    -51.20000076 and 0.80000001, the points within ~1e-6 m flip)."""
    bev = dict(x=(-51.2, 51.2, 0.8), y=(-51.2, 51.2, 0.8), z=(-5.0, 3.0, 8.0))
    edges = torch.tensor([-51.2, -50.4, -0.8, 0.0, 0.8, 23.2, 50.4],
                         dtype=torch.float64)
    deltas = torch.tensor([-2e-6, -5e-7, -1e-7, 0.0, 1e-7, 5e-7, 2e-6],
                          dtype=torch.float64)
    near = (edges[:, None] + deltas[None, :]).reshape(-1)
    xs, ys = torch.meshgrid(near, near.flip(0), indexing='ij')
    points = torch.stack([xs, ys, torch.full_like(xs, 0.5)], -1)[None]
    points = points.expand(2, -1, -1, -1).contiguous()
    path = str(tmp_path / 'voxel.onnx')
    torch.onnx.export(_VoxelIndex(bev), (points,), path,
                      input_names=['points'], output_names=['cell'],
                      opset_version=OPSET, dynamo=True, verbose=False)
    ort_cell = OrtModel(path, threads=1)(dict(points=points))['cell']
    eager = voxel_indices(points, bev['x'], bev['y'], bev['z']).numpy()
    assert (eager >= 0).mean() > 0.5          # most points are in the grid
    np.testing.assert_array_equal(ort_cell, eager)


# ------------------------------------------------------------ bad input --
def test_unknown_module_in_the_dcn_slot_is_named(tiny_cfgs):
    model = build_tiny_model(tiny_cfgs['bevdepth'])
    model.depth_net.depth_conv[4] = nn.Conv2d(16, 16, 3, padding=1)
    with pytest.raises(ValueError, match=r'depth_conv\[4\].*Identity or a '
                       r'DeformConv2dPack.*got Conv2d'):
        ExportableDetector(model)
