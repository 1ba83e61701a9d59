"""BEV encoder of BEVDepth: a ResNet trunk over BEV features plus a
SECOND-FPN neck (``models/necks/second_fpn.py``) that upsamples every level
back to the input resolution and concatenates them.

BEV tensors are ``(B, C, Y, X)`` on the grid of the view transformer (see "BEV
grid" in ``docs/architecture.md``): column ``ix`` along +x, row ``iy`` along
+y.  The encoder keeps that orientation and, with the neck, returns features
at the input resolution, so the detection head's cells are the BEV cells.

BEVDepth (R50, 256x704, 2 key frames), in this module's terms::

    trunk = BEVResNet(in_channels=160, depth=18, num_stages=3,
                      strides=(1, 2, 2), base_channels=160)
      # stem 7x7/2 (BEVDepth drops the max-pool), stages 160/320/640
      # on 128x128 input: stem 64x64, stages 64x64, 32x32, 16x16
    neck = SECONDFPN(in_channels=[160, 160, 320, 640],
                     upsample_strides=[1, 2, 4, 8],
                     out_channels=[64, 64, 64, 64])
      # [input, stage1, stage2, stage3] -> 4 x 64 channels at 128x128 = 256
"""
from __future__ import annotations

from typing import List, Optional, Sequence

from mmengine.model import BaseModule
from torch import Tensor

from iabev_plugin.models.backbones.resnet import STEM_STRIDE, ResNet
from iabev_plugin.models.necks import second_fpn as _second_fpn  # noqa: F401 (registers SECONDFPN)
from iabev_plugin.registry import MODELS, build_model

#: BEVDepth's BEV trunk and neck (2 key frames: 2 x 80 BEV channels).
DEFAULT_TRUNK = dict(type='BEVResNet', in_channels=160, depth=18,
                     num_stages=3, strides=(1, 2, 2), base_channels=160,
                     out_indices=(0, 1, 2))
DEFAULT_NECK = dict(type='SECONDFPN', in_channels=[160, 160, 320, 640],
                    upsample_strides=[1, 2, 4, 8], out_channels=[64, 64, 64, 64])


@MODELS.register_module()
class BEVResNet(ResNet):
    """ResNet trunk over BEV features (BEVDepth's ``bev_backbone``).

    The image :class:`~iabev_plugin.models.backbones.ResNet` without the stem
    max-pool (BEVDepth deletes it: the 7x7/2 stem conv halves the BEV once),
    with BEVDepth's defaults, returning the input too so that the neck can
    fuse the full-resolution BEV feature.

    Args:
        in_channels: channels of the BEV feature (80 per key frame in BEVDepth).
        depth: 18 or 34 (basic blocks, as BEVDepth).
        num_stages: residual stages used.
        strides: stride of the first block of every stage.
        base_channels: stem and stage-1 channels; stage ``i`` has
            ``base_channels * 2**i``.
        out_indices: stages whose outputs are returned.
        include_input: put the input itself first in the outputs.
        zero_init_residual: default init zeros each block's last norm (mmdet's
            ResNet default, which BEVDepth's trunk gets).
        **kwargs: the rest of ``ResNet``'s arguments (norm_cfg, norm_eval,
            with_cp, frozen_stages, init_cfg).
    """

    def __init__(self,
                 in_channels: int = 160,
                 depth: int = 18,
                 num_stages: int = 3,
                 strides: Sequence[int] = (1, 2, 2),
                 base_channels: int = 160,
                 out_indices: Sequence[int] = (0, 1, 2),
                 include_input: bool = True,
                 zero_init_residual: bool = True,
                 **kwargs):
        if 'with_maxpool' in kwargs:
            raise KeyError('BEVResNet: with_maxpool is fixed to False (BEVDepth '
                           'trunk); use ResNet for a stem with max-pool')
        if depth not in (18, 34):
            raise ValueError(f'BEVResNet: depth must be 18 or 34, got {depth}')
        super().__init__(depth=depth, in_channels=in_channels,
                         base_channels=base_channels, num_stages=num_stages,
                         strides=strides, out_indices=out_indices,
                         with_maxpool=False,
                         zero_init_residual=zero_init_residual, **kwargs)
        self.include_input = include_input
        self.in_channels = in_channels
        self.stage_strides = tuple(strides[:num_stages])
        stage_channels = [base_channels * 2 ** i for i in range(num_stages)]
        self.level_channels: List[int] = (
            [in_channels] if include_input else []) + [
                stage_channels[i] for i in self.out_indices]

    @property
    def total_stride(self) -> int:
        """The BEV size must be divisible by this (stem and stage strides)."""
        stride = STEM_STRIDE
        for s in self.stage_strides:
            stride *= s
        return stride

    def forward(self, x: Tensor) -> List[Tensor]:
        """(B, C, Y, X) -> ``[x (if include_input)] + [(B, C_i, Y_i, X_i) for
        i in out_indices]``, ``Y_i = Y / (2 * prod(strides[:i + 1]))``."""
        if x.ndim != 4:
            raise ValueError(f'BEVResNet: expected (B, C, Y, X), got {tuple(x.shape)}')
        if x.shape[1] != self.in_channels:
            raise ValueError(f'BEVResNet: expected {self.in_channels} channels, '
                             f'got {x.shape[1]}')
        if x.shape[2] % self.total_stride or x.shape[3] % self.total_stride:
            raise ValueError(f'BEVResNet: BEV size {tuple(x.shape[2:])} must be '
                             f'divisible by the total stride {self.total_stride}')
        outs = list(super().forward(x))
        return [x] + outs if self.include_input else outs


@MODELS.register_module()
class BEVEncoder(BaseModule):
    """Trunk + neck: ``(B, C, Y, X)`` BEV feature -> ``[(B, C', Y, X)]``.

    Args:
        trunk: config of the trunk (default ``DEFAULT_TRUNK``, BEVDepth's).
        neck: config of the neck (default ``DEFAULT_NECK``, BEVDepth's
            SECONDFPN: 4 x 64 = 256 channels at the input resolution).
    """

    def __init__(self, trunk: Optional[dict] = None,
                 neck: Optional[dict] = None, init_cfg=None):
        super().__init__(init_cfg=init_cfg)
        self.trunk = build_model(DEFAULT_TRUNK if trunk is None else trunk)
        self.neck = build_model(DEFAULT_NECK if neck is None else neck)

    def forward(self, x: Tensor) -> List[Tensor]:
        """(B, C, Y, X) -> the neck's one-element list ``[(B, C', Y, X)]``."""
        return self.neck(self.trunk(x))
