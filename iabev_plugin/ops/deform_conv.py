"""Deformable convolution (v1 and modulated v2) in pure PyTorch.

BEVDepth's DepthNet has mmcv's ``DCN`` (deformable conv v1, groups 4) after
the ASPP (``bevdepth/layers/backbones/base_lss_fpn.py:197-205``).  mmcv's CUDA
op and ``torchvision.ops.deform_conv2d`` are compiled extensions; the PyPI
torchvision wheel does not load its ops next to torch 2.13 (``operator
torchvision::nms does not exist``).  :func:`deform_conv2d` computes the same
thing from differentiable PyTorch ops, on any device and dtype:

1. sampling positions of every (offset group, kernel tap, output pixel):
   ``p = (ho * s_h - pad_h + i * dil_h + dy, wo * s_w - pad_w + j * dil_w + dx)``
   for tap ``k = i * kw + j`` (row-major over the kernel) and its offsets
   ``(dy, dx) = offset[b, 2 * (g * K + k) + (0, 1), ho, wo]``;
2. one ``F.grid_sample`` (bilinear, zero outside the image: exactly
   torchvision's / mmcv's ``bilinear_interpolate``) for all taps at once,
   giving the columns (B, C_in, K, Ho * Wo), times the mask if any;
3. one grouped matmul of the weights (groups, C_out / groups, C_in / groups * K)
   with the columns.

Memory is that of the columns, ``C_in * K * Ho * Wo`` values per image (the
im2col of a plain convolution).  Gradients flow to the input, the offsets,
the mask, the weight and the bias (``grid_sample``'s backward).  Bilinear
sampling is not differentiable where a sampling position is an integer
(zero offsets): there the gradient w.r.t. the offsets is the one-sided
derivative ``grid_sample`` returns, as in the CUDA ops.

:class:`DeformConv2dPack` is mmcv's ``DCN`` / ``DeformConv2dPack`` module
(``weight``, ``conv_offset``; no bias) on this op, so official BEVDepth
``depth_conv.4.*`` weights load key for key.
"""
from __future__ import annotations

import math
from typing import Optional, Tuple, Union

import torch
import torch.nn as nn
import torch.nn.functional as F

IntPair = Union[int, Tuple[int, int]]


def _pair(v: IntPair, name: str) -> Tuple[int, int]:
    if isinstance(v, int):
        return v, v
    v = tuple(int(x) for x in v)
    if len(v) != 2:
        raise ValueError(f'deform_conv2d: {name} expected an int or a pair, '
                         f'got {v!r}')
    return v


def deform_conv2d(input: torch.Tensor,
                  offset: torch.Tensor,
                  weight: torch.Tensor,
                  bias: Optional[torch.Tensor] = None,
                  stride: IntPair = 1,
                  padding: IntPair = 0,
                  dilation: IntPair = 1,
                  mask: Optional[torch.Tensor] = None) -> torch.Tensor:
    """Deformable 2D convolution (``torchvision.ops.deform_conv2d`` semantics).

    Args:
        input: (B, C_in, H, W).
        offset: (B, 2 * G_off * kh * kw, Ho, Wo), ``(dy, dx)`` pairs per
            offset group and kernel tap (tap-major inside a group), in input
            pixels; ``G_off`` (offset / deform groups) divides ``C_in``.
        weight: (C_out, C_in / groups, kh, kw); ``groups`` = C_in / weight.shape[1].
        bias: (C_out,) or None.
        stride, padding, dilation: ints or (h, w) pairs.
        mask: (B, G_off * kh * kw, Ho, Wo) modulation (deformable conv v2)
            or None (v1).

    Returns:
        (B, C_out, Ho, Wo) with ``Ho = (H + 2 pad_h - dil_h (kh - 1) - 1) // s_h + 1``.
    """
    if input.dim() != 4 or offset.dim() != 4 or weight.dim() != 4:
        raise ValueError(
            f'deform_conv2d: expected 4D input, offset and weight, got '
            f'{tuple(input.shape)}, {tuple(offset.shape)}, {tuple(weight.shape)}')
    sh, sw = _pair(stride, 'stride')
    ph, pw = _pair(padding, 'padding')
    dh, dw = _pair(dilation, 'dilation')
    batch, c_in, height, width = input.shape
    c_out, c_per_group, kh, kw = weight.shape
    taps = kh * kw
    if c_per_group == 0 or c_in % c_per_group:
        raise ValueError(f'deform_conv2d: input has {c_in} channels, weight '
                         f'{tuple(weight.shape)} expects a divisor of it')
    groups = c_in // c_per_group
    if c_out % groups:
        raise ValueError(f'deform_conv2d: {c_out} output channels not '
                         f'divisible by groups={groups}')
    h_out = (height + 2 * ph - dh * (kh - 1) - 1) // sh + 1
    w_out = (width + 2 * pw - dw * (kw - 1) - 1) // sw + 1
    if offset.shape[1] % (2 * taps) or offset.shape[1] == 0:
        raise ValueError(f'deform_conv2d: offset has {offset.shape[1]} '
                         f'channels, expected a multiple of 2 * {taps}')
    off_groups = offset.shape[1] // (2 * taps)
    if c_in % off_groups:
        raise ValueError(f'deform_conv2d: {c_in} input channels not '
                         f'divisible by {off_groups} offset groups')
    if tuple(offset.shape) != (batch, 2 * off_groups * taps, h_out, w_out):
        raise ValueError(
            f'deform_conv2d: offset {tuple(offset.shape)} expected '
            f'({batch}, {2 * off_groups * taps}, {h_out}, {w_out})')
    if mask is not None and tuple(mask.shape) != (batch, off_groups * taps,
                                                  h_out, w_out):
        raise ValueError(
            f'deform_conv2d: mask {tuple(mask.shape)} expected '
            f'({batch}, {off_groups * taps}, {h_out}, {w_out})')

    # Positions and sampling in at least float32 (a float16 grid would be
    # off by up to 0.06 px on a 100-pixel-wide map); the matmul follows
    # autocast, if any.
    dtype = torch.promote_types(torch.promote_types(input.dtype, offset.dtype),
                                torch.float32)
    device = input.device
    # Base sampling positions (K, Ho, Wo) of every tap and output pixel.
    tap_y = torch.arange(kh, device=device, dtype=dtype).repeat_interleave(kw) * dh
    tap_x = torch.arange(kw, device=device, dtype=dtype).repeat(kh) * dw
    out_y = torch.arange(h_out, device=device, dtype=dtype) * sh - ph
    out_x = torch.arange(w_out, device=device, dtype=dtype) * sw - pw
    base_y = tap_y.view(taps, 1, 1) + out_y.view(1, h_out, 1)
    base_x = tap_x.view(taps, 1, 1) + out_x.view(1, 1, w_out)
    off = offset.to(dtype).view(batch, off_groups, taps, 2, h_out, w_out)
    pos_y = base_y + off[:, :, :, 0]                  # (B, G_off, K, Ho, Wo)
    pos_x = base_x + off[:, :, :, 1]
    # grid_sample(align_corners=False) maps normalised g to pixel
    # ((g + 1) * size - 1) / 2: pixel p is g = (2 p + 1) / size - 1.
    grid = torch.stack([(2 * pos_x + 1) / width - 1,
                        (2 * pos_y + 1) / height - 1], dim=-1)
    grid = grid.reshape(batch * off_groups, taps * h_out, w_out, 2)
    cols = F.grid_sample(
        input.to(dtype).reshape(batch * off_groups, c_in // off_groups,
                                height, width),
        grid, mode='bilinear', padding_mode='zeros',
        align_corners=False)              # (B*G_off, C_in/G_off, K*Ho, Wo)
    cols = cols.view(batch, off_groups, c_in // off_groups, taps,
                     h_out * w_out)
    if mask is not None:
        cols = cols * mask.view(batch, off_groups, 1, taps,
                                h_out * w_out).to(cols.dtype)
    # channel c = g_off * (C_in / G_off) + i -> conv group c // c_per_group
    cols = cols.reshape(batch, groups, c_per_group * taps, h_out * w_out)
    w = weight.reshape(groups, c_out // groups, c_per_group * taps)
    out = torch.matmul(w.to(cols.dtype), cols)        # (B, groups, C_out/g, L)
    out = out.reshape(batch, c_out, h_out, w_out)
    if bias is not None:
        out = out + bias.view(1, -1, 1, 1).to(out.dtype)
    if not torch.is_autocast_enabled(device.type):
        out = out.to(torch.promote_types(input.dtype, weight.dtype))
    return out


class DeformConv2dPack(nn.Module):
    """mmcv's ``DeformConv2dPack`` (config type ``DCN``) / ``DCNv2`` module.

    The offsets (and, with ``modulated=True``, the masks) come from
    ``conv_offset``, a plain conv over the input with the layer's kernel,
    stride, padding and dilation, zero-initialised so that the layer starts as
    a plain (grouped) conv.  v1 has no bias (mmcv's ``DeformConv2d`` refuses
    one); v2 follows mmcv's ``ModulatedDeformConv2dPack``: ``conv_offset``
    gives ``3 * G_off * K`` channels split into thirds ``o1, o2, m``,
    ``offset = cat(o1, o2)``, ``mask = sigmoid(m)``.

    Args:
        in_channels, out_channels: C_in, C_out.
        kernel_size, stride, padding, dilation: as ``nn.Conv2d``;
            ``padding=None`` keeps the size at stride 1 (``dilation * (k // 2)``).
        groups: conv groups (BEVDepth: 4).
        deform_groups: offset groups G_off (mmcv's ``deform_groups``, default 1).
        bias: v2 only (mmcv's default for v2 is True).
        modulated: deformable conv v2 (learned masks).

    ``forward(x (M, C_in, H, W)) -> (M, C_out, Ho, Wo)``.
    """

    def __init__(self,
                 in_channels: int,
                 out_channels: int,
                 kernel_size: IntPair = 3,
                 stride: IntPair = 1,
                 padding: Optional[IntPair] = None,
                 dilation: IntPair = 1,
                 groups: int = 1,
                 deform_groups: int = 1,
                 bias: Optional[bool] = None,
                 modulated: bool = False) -> None:
        super().__init__()
        if in_channels % groups or out_channels % groups:
            raise ValueError(f'DeformConv2dPack: channels {in_channels} -> '
                             f'{out_channels} must be divisible by groups='
                             f'{groups}')
        if in_channels % deform_groups:
            raise ValueError(f'DeformConv2dPack: {in_channels} input channels '
                             f'not divisible by deform_groups={deform_groups}')
        if bias is None:
            bias = modulated
        if bias and not modulated:
            raise ValueError('DeformConv2dPack: deformable conv v1 has no bias '
                             '(as mmcv\'s DeformConv2d); use modulated=True')
        self.in_channels = in_channels
        self.out_channels = out_channels
        self.kernel_size = _pair(kernel_size, 'kernel_size')
        self.stride = _pair(stride, 'stride')
        self.dilation = _pair(dilation, 'dilation')
        if padding is None:
            padding = (self.dilation[0] * (self.kernel_size[0] // 2),
                       self.dilation[1] * (self.kernel_size[1] // 2))
        self.padding = _pair(padding, 'padding')
        self.groups = groups
        self.deform_groups = deform_groups
        self.modulated = modulated
        taps = self.kernel_size[0] * self.kernel_size[1]
        self.weight = nn.Parameter(torch.empty(
            out_channels, in_channels // groups, *self.kernel_size))
        nn.init.kaiming_uniform_(self.weight, a=math.sqrt(5))
        if bias:
            self.bias = nn.Parameter(torch.zeros(out_channels))
        else:
            self.register_parameter('bias', None)
        self.conv_offset = nn.Conv2d(
            in_channels, deform_groups * (3 if modulated else 2) * taps,
            self.kernel_size, stride=self.stride, padding=self.padding,
            dilation=self.dilation, bias=True)
        self.init_offset()

    def init_offset(self) -> None:
        """Zero offsets (and masks of 0.5 for v2, as mmcv)."""
        nn.init.zeros_(self.conv_offset.weight)
        nn.init.zeros_(self.conv_offset.bias)

    def init_weights(self) -> None:
        """Called by a parent ``BaseModule.init_weights``: the zero offsets
        survive a parent's blanket conv init."""
        self.init_offset()

    def offsets_and_mask(self, x: torch.Tensor
                         ) -> Tuple[torch.Tensor, Optional[torch.Tensor]]:
        """``conv_offset(x)`` as (offset (M, 2 G_off K, Ho, Wo),
        mask (M, G_off K, Ho, Wo) or None)."""
        out = self.conv_offset(x)
        if not self.modulated:
            return out, None
        o1, o2, m = torch.chunk(out, 3, dim=1)
        return torch.cat([o1, o2], dim=1), torch.sigmoid(m)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(M, C_in, H, W) -> (M, C_out, Ho, Wo)."""
        offset, mask = self.offsets_and_mask(x)
        return deform_conv2d(x, offset, self.weight, self.bias, self.stride,
                             self.padding, self.dilation, mask)

    def extra_repr(self) -> str:
        return (f'{self.in_channels}, {self.out_channels}, kernel_size='
                f'{self.kernel_size}, stride={self.stride}, padding='
                f'{self.padding}, dilation={self.dilation}, groups='
                f'{self.groups}, deform_groups={self.deform_groups}, '
                f'modulated={self.modulated}')
