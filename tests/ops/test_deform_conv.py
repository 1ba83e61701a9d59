"""Pure-PyTorch deformable convolution against a direct per-pixel reference
(torchvision's / mmcv's bilinear_interpolate written out), against
F.conv2d at zero offsets, against torchvision where its ops load, and
gradients by finite differences (float64 gradcheck)."""
import math

import pytest
import torch
import torch.nn.functional as F

from iabev_plugin.ops.deform_conv import DeformConv2dPack, deform_conv2d


def _bilinear(img: torch.Tensor, y: float, x: float) -> float:
    """One channel (H, W) at (y, x): zero outside, missing corners are zero."""
    height, width = img.shape
    if y <= -1 or y >= height or x <= -1 or x >= width:
        return 0.0
    y0, x0 = math.floor(y), math.floor(x)
    ly, lx = y - y0, x - x0
    val = 0.0
    for yy, wy in ((y0, 1 - ly), (y0 + 1, ly)):
        for xx, wx in ((x0, 1 - lx), (x0 + 1, lx)):
            if 0 <= yy < height and 0 <= xx < width:
                val += wy * wx * float(img[yy, xx])
    return val


def reference_deform_conv2d(x, offset, weight, bias=None, stride=(1, 1),
                            padding=(0, 0), dilation=(1, 1), mask=None):
    """Loop over output pixels, taps and channels (tiny inputs only)."""
    batch, c_in, _, _ = x.shape
    c_out, c_g, kh, kw = weight.shape
    groups = c_in // c_g
    taps = kh * kw
    off_groups = offset.shape[1] // (2 * taps)
    h_out, w_out = offset.shape[2:]
    out = torch.zeros(batch, c_out, h_out, w_out, dtype=torch.float64)
    for b in range(batch):
        for ho in range(h_out):
            for wo in range(w_out):
                for c in range(c_in):
                    g_off = c // (c_in // off_groups)
                    g = c // c_g
                    for i in range(kh):
                        for j in range(kw):
                            k = i * kw + j
                            dy = float(offset[b, 2 * (g_off * taps + k), ho, wo])
                            dx = float(offset[b, 2 * (g_off * taps + k) + 1, ho, wo])
                            y = ho * stride[0] - padding[0] + i * dilation[0] + dy
                            xx = wo * stride[1] - padding[1] + j * dilation[1] + dx
                            v = _bilinear(x[b, c], y, xx)
                            if mask is not None:
                                v *= float(mask[b, g_off * taps + k, ho, wo])
                            for o in range(g * (c_out // groups),
                                           (g + 1) * (c_out // groups)):
                                out[b, o, ho, wo] += v * float(
                                    weight[o, c - g * c_g, i, j])
    if bias is not None:
        out += bias.double().view(1, -1, 1, 1)
    return out


CASES = [
    # (c_in, c_out, groups, off_groups, k, stride, pad, dil, hw, modulated)
    (4, 6, 2, 2, 3, 1, 1, 1, (5, 6), False),
    (4, 4, 4, 1, 3, 2, 1, 1, (6, 5), True),
    (2, 3, 1, 2, (2, 3), 1, (0, 1), (2, 1), (5, 5), True),
    (3, 2, 1, 1, 1, 1, 0, 1, (3, 4), False),
]


def _case(c_in, c_out, groups, off_groups, k, stride, pad, dil, hw,
          modulated, dtype=torch.float32, seed=0, offset_scale=2.0):
    gen = torch.Generator().manual_seed(seed)
    kh, kw = (k, k) if isinstance(k, int) else k
    s = (stride, stride) if isinstance(stride, int) else stride
    p = (pad, pad) if isinstance(pad, int) else pad
    d = (dil, dil) if isinstance(dil, int) else dil
    h, w = hw
    h_out = (h + 2 * p[0] - d[0] * (kh - 1) - 1) // s[0] + 1
    w_out = (w + 2 * p[1] - d[1] * (kw - 1) - 1) // s[1] + 1
    x = torch.randn(2, c_in, h, w, generator=gen, dtype=dtype)
    # offsets of a few pixels, so that samples leave the image too
    offset = offset_scale * torch.randn(2, 2 * off_groups * kh * kw, h_out,
                                        w_out, generator=gen, dtype=dtype)
    weight = torch.randn(c_out, c_in // groups, kh, kw, generator=gen,
                         dtype=dtype)
    bias = torch.randn(c_out, generator=gen, dtype=dtype)
    mask = (torch.rand(2, off_groups * kh * kw, h_out, w_out, generator=gen,
                       dtype=dtype) if modulated else None)
    return x, offset, weight, bias, mask, s, p, d


@pytest.mark.parametrize('case', CASES)
def test_matches_the_per_pixel_reference(case):
    x, offset, weight, bias, mask, s, p, d = _case(*case)
    ours = deform_conv2d(x, offset, weight, bias, s, p, d, mask)
    ref = reference_deform_conv2d(x, offset, weight, bias, s, p, d, mask)
    assert ours.shape == ref.shape
    assert ours.dtype == torch.float32
    torch.testing.assert_close(ours.double(), ref, atol=1e-4, rtol=1e-4)


def test_zero_offsets_unit_mask_is_a_grouped_conv():
    gen = torch.Generator().manual_seed(1)
    x = torch.randn(2, 8, 7, 9, generator=gen)
    weight = torch.randn(12, 2, 3, 3, generator=gen)
    bias = torch.randn(12, generator=gen)
    offset = torch.zeros(2, 2 * 2 * 9, 4, 5)
    ours = deform_conv2d(x, offset, weight, bias, stride=2, padding=1,
                         mask=torch.ones(2, 2 * 9, 4, 5))
    ref = F.conv2d(x, weight, bias, stride=2, padding=1, groups=4)
    torch.testing.assert_close(ours, ref, atol=1e-5, rtol=1e-5)


def test_integer_offsets_shift_the_samples():
    # a 1x1 kernel with offset (dy, dx) = (1, -2) reads x[y + 1, x - 2]
    x = torch.arange(30.).view(1, 1, 5, 6)
    offset = torch.zeros(1, 2, 5, 6)
    offset[:, 0], offset[:, 1] = 1.0, -2.0
    out = deform_conv2d(x, offset, torch.ones(1, 1, 1, 1))
    expected = torch.zeros(5, 6)
    expected[:4, 2:] = x[0, 0, 1:, :4]
    torch.testing.assert_close(out[0, 0], expected)


@pytest.mark.parametrize('case', CASES[:3])
def test_gradients_by_finite_differences(case):
    x, offset, weight, bias, mask, s, p, d = _case(*case, dtype=torch.float64,
                                                   seed=3, offset_scale=0.7)
    # tiny batch keeps gradcheck fast
    x, offset = x[:1], offset[:1]
    mask = None if mask is None else mask[:1]
    args = [t.clone().requires_grad_(True) for t in (x, offset, weight, bias)]
    if mask is not None:
        mask = mask.clone().requires_grad_(True)

    def fn(x_, off_, w_, b_, *m):
        return deform_conv2d(x_, off_, w_, b_, s, p, d, m[0] if m else None)

    inputs = tuple(args) + ((mask,) if mask is not None else ())
    assert torch.autograd.gradcheck(fn, inputs, eps=1e-6, atol=1e-5)


def test_backward_reaches_every_input_float32():
    x, offset, weight, bias, mask, s, p, d = _case(*CASES[1])
    tensors = [t.requires_grad_(True) for t in (x, offset, weight, bias, mask)]
    deform_conv2d(x, offset, weight, bias, s, p, d, mask).square().sum().backward()
    for t in tensors:
        assert t.grad is not None and torch.isfinite(t.grad).all()
        assert t.grad.abs().sum() > 0


def test_matches_torchvision_where_its_ops_load():
    try:
        from torchvision.ops import deform_conv2d as tv_deform_conv2d
        tv_deform_conv2d(torch.zeros(1, 1, 3, 3), torch.zeros(1, 18, 3, 3),
                         torch.zeros(1, 1, 3, 3), padding=1)
    except Exception as exc:  # not installed, or its C++ ops do not load
        pytest.skip(f'torchvision deform_conv2d unavailable: {exc}')
    for case in CASES:
        x, offset, weight, bias, mask, s, p, d = _case(*case)
        ours = deform_conv2d(x, offset, weight, bias, s, p, d, mask)
        theirs = tv_deform_conv2d(x, offset, weight, bias, s, p, d, mask)
        torch.testing.assert_close(ours, theirs, atol=1e-4, rtol=1e-4)


def test_shape_errors_name_the_tensor():
    x = torch.zeros(1, 4, 5, 5)
    w = torch.zeros(4, 4, 3, 3)
    with pytest.raises(ValueError, match='offset'):
        deform_conv2d(x, torch.zeros(1, 17, 5, 5), w, padding=1)
    with pytest.raises(ValueError, match='offset'):
        deform_conv2d(x, torch.zeros(1, 18, 4, 5), w, padding=1)
    with pytest.raises(ValueError, match='mask'):
        deform_conv2d(x, torch.zeros(1, 18, 5, 5), w, padding=1,
                      mask=torch.zeros(1, 8, 5, 5))
    with pytest.raises(ValueError, match='divisor'):
        deform_conv2d(x, torch.zeros(1, 18, 5, 5), torch.zeros(4, 3, 3, 3),
                      padding=1)


def test_pack_starts_as_a_grouped_conv_and_has_mmcv_names():
    torch.manual_seed(0)
    layer = DeformConv2dPack(8, 8, 3, groups=4)
    assert sorted(n for n, _ in layer.named_parameters()) == [
        'conv_offset.bias', 'conv_offset.weight', 'weight']
    assert layer.conv_offset.out_channels == 18
    x = torch.randn(2, 8, 6, 7)
    torch.testing.assert_close(
        layer(x), F.conv2d(x, layer.weight, padding=1, groups=4),
        atol=1e-5, rtol=1e-5)
    # a parent's blanket init must not leave random offsets
    torch.nn.init.normal_(layer.conv_offset.weight)
    layer.init_weights()
    assert layer.conv_offset.weight.abs().sum() == 0
    # learned offsets do change the output
    torch.nn.init.normal_(layer.conv_offset.weight, std=0.1)
    assert not torch.allclose(layer(x), F.conv2d(x, layer.weight, padding=1,
                                                 groups=4))
    with pytest.raises(ValueError, match='no bias'):
        DeformConv2dPack(8, 8, bias=True)


def test_modulated_pack_matches_the_functional_op():
    torch.manual_seed(0)
    layer = DeformConv2dPack(4, 6, 3, deform_groups=2, modulated=True)
    assert layer.conv_offset.out_channels == 3 * 2 * 9
    assert layer.bias is not None
    torch.nn.init.normal_(layer.conv_offset.weight, std=0.2)
    x = torch.randn(1, 4, 5, 5)
    raw = layer.conv_offset(x)
    o1, o2, m = raw.chunk(3, 1)
    ref = deform_conv2d(x, torch.cat([o1, o2], 1), layer.weight, layer.bias,
                        padding=1, mask=m.sigmoid())
    torch.testing.assert_close(layer(x), ref)


def test_autocast_bfloat16_runs_and_stays_close():
    x, offset, weight, bias, mask, s, p, d = _case(*CASES[0])
    ref = deform_conv2d(x, offset, weight, bias, s, p, d, mask)
    with torch.autocast('cpu', dtype=torch.bfloat16):
        low = deform_conv2d(x, offset, weight, bias, s, p, d, mask)
    assert low.dtype == torch.bfloat16
    torch.testing.assert_close(low.float(), ref, atol=0.3, rtol=0.05)
