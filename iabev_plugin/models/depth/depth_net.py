"""BEVDepth's camera-aware DepthNet.

::

    x (B*N, C_in, H, W) -> reduce_conv (3x3 conv, BN, ReLU) -> f (B*N, C_mid, H, W)
    mlp_input (B, N, 27) -> bn (BatchNorm1d) -> depth_mlp / context_mlp -> (B*N, C_mid)
    context = context_conv(context_se(f, context_mlp(m)))        (B*N, C_ctx, H, W)
    depth_logits = depth_conv(depth_se(f, depth_mlp(m)))          (B*N, D, H, W)
    depth_conv = 3 x BasicBlock, ASPP, [deformable 3x3 conv], 1x1 conv

The SE gate is ``f * sigmoid(conv_expand(relu(conv_reduce(e))))`` with the
camera embedding ``e`` (B*N, C_mid, 1, 1).  Parameter names follow BEVDepth's
``DepthNet`` (``depth_conv.5`` is always the final conv; index 4 is the
deformable conv or an identity), so its checkpoints map onto this module.
The camera descriptor is built by :mod:`.camera_params`.
"""
from __future__ import annotations

from typing import Dict, List, Optional, Sequence, Union

import torch
import torch.nn as nn
from mmengine.model import BaseModule

from iabev_plugin.ops.deform_conv import DeformConv2dPack
from iabev_plugin.registry import MODELS
from iabev_plugin.structures.depth_bins import DepthBins
from iabev_plugin.models.backbones.norm import build_norm_layer
from iabev_plugin.models.backbones.resnet import BasicBlock
from .camera_params import MLP_INPUT_DIM

ASPP_DILATIONS = (1, 6, 12, 18)   # BEVDepth / DeepLab-v3 rates
ASPP_DROPOUT = 0.5
NUM_RES_BLOCKS = 3
DCN_KERNEL = 3


class Mlp(nn.Module):
    """fc1 -> act -> dropout -> fc2 -> dropout, (M, C_in) -> (M, C_out)."""

    def __init__(self, in_features: int, hidden_features: int,
                 out_features: int, drop: float = 0.0):
        super().__init__()
        self.fc1 = nn.Linear(in_features, hidden_features)
        self.act = nn.ReLU()
        self.drop1 = nn.Dropout(drop)
        self.fc2 = nn.Linear(hidden_features, out_features)
        self.drop2 = nn.Dropout(drop)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.drop2(self.fc2(self.drop1(self.act(self.fc1(x)))))


class SELayer(nn.Module):
    """Squeeze-excitation gate driven by an external embedding.

    ``forward(x (M, C, H, W), x_se (M, C, 1, 1)) -> x * sigmoid(...)``.
    """

    def __init__(self, channels: int):
        super().__init__()
        self.conv_reduce = nn.Conv2d(channels, channels, 1, bias=True)
        self.act1 = nn.ReLU()
        self.conv_expand = nn.Conv2d(channels, channels, 1, bias=True)
        self.gate = nn.Sigmoid()

    def forward(self, x: torch.Tensor, x_se: torch.Tensor) -> torch.Tensor:
        x_se = self.conv_expand(self.act1(self.conv_reduce(x_se)))
        return x * self.gate(x_se)


class _ASPPModule(nn.Module):
    def __init__(self, inplanes: int, planes: int, kernel_size: int,
                 dilation: int, norm_cfg: Optional[dict]):
        super().__init__()
        padding = 0 if kernel_size == 1 else dilation
        self.atrous_conv = nn.Conv2d(inplanes, planes, kernel_size,
                                     padding=padding, dilation=dilation,
                                     bias=False)
        self.bn = build_norm_layer(norm_cfg, planes)
        self.relu = nn.ReLU()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.relu(self.bn(self.atrous_conv(x)))


class ASPP(nn.Module):
    """Atrous spatial pyramid pooling, (M, C_in, H, W) -> (M, C_mid, H, W).

    Branches: 1x1 conv, three dilated 3x3 convs, global average pool; concat,
    1x1 conv, norm, ReLU, dropout.  The pooled branch is broadcast back to
    H x W (BEVDepth's bilinear upsampling of a 1x1 map gives the same).
    """

    def __init__(self, inplanes: int, mid_channels: int = 256,
                 dilations: Sequence[int] = ASPP_DILATIONS,
                 dropout: float = ASPP_DROPOUT,
                 norm_cfg: Optional[dict] = None):
        super().__init__()
        if len(dilations) != 4:
            raise ValueError(f'ASPP.dilations: expected 4 rates, got '
                             f'{tuple(dilations)}')
        self.aspp1 = _ASPPModule(inplanes, mid_channels, 1, dilations[0],
                                 norm_cfg)
        self.aspp2 = _ASPPModule(inplanes, mid_channels, 3, dilations[1],
                                 norm_cfg)
        self.aspp3 = _ASPPModule(inplanes, mid_channels, 3, dilations[2],
                                 norm_cfg)
        self.aspp4 = _ASPPModule(inplanes, mid_channels, 3, dilations[3],
                                 norm_cfg)
        self.global_avg_pool = nn.Sequential(
            nn.AdaptiveAvgPool2d((1, 1)),
            nn.Conv2d(inplanes, mid_channels, 1, bias=False),
            build_norm_layer(norm_cfg, mid_channels),
            nn.ReLU())
        self.conv1 = nn.Conv2d(5 * mid_channels, mid_channels, 1, bias=False)
        self.bn1 = build_norm_layer(norm_cfg, mid_channels)
        self.relu = nn.ReLU()
        self.dropout = nn.Dropout(dropout)
        for m in self.modules():  # BEVDepth's ASPP init
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight)
            elif isinstance(m, nn.BatchNorm2d):
                nn.init.ones_(m.weight)
                nn.init.zeros_(m.bias)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h, w = x.shape[-2:]
        pooled = self.global_avg_pool(x).expand(-1, -1, h, w)
        x = torch.cat([self.aspp1(x), self.aspp2(x), self.aspp3(x),
                       self.aspp4(x), pooled], dim=1)
        return self.dropout(self.relu(self.bn1(self.conv1(x))))


@MODELS.register_module()
class DepthNet(BaseModule):
    """Camera-aware depth and context network of BEVDepth.

    Args:
        in_channels: channels of the image feature (512 after SECONDFPN).
        mid_channels: width of the shared trunk (BEVDepth: 512).
        context_channels: channels of the context output (BEVDepth: 80).
        depth_channels: number of depth bins D (BEVDepth: 112); or give
            ``depth_bins`` ``[start, stop, step]`` and D is derived from them
            (:class:`~iabev_plugin.structures.DepthBins`), as the configs do.
        mlp_input_dim: length of the camera descriptor (27).
        use_dcn: add BEVDepth's deformable 3x3 conv (mmcv ``DCN`` v1, groups
            ``dcn_groups``) after ASPP, the pure-PyTorch
            :class:`iabev_plugin.ops.deform_conv.DeformConv2dPack`.
        dcn_groups: conv groups of the deformable conv.
        aspp_dilations: the three atrous rates after the 1x1 branch.
        aspp_dropout: dropout after ASPP.
        norm_cfg: 2D norm of the trunk (see :func:`build_norm_layer`).

    ``forward(x (B*N, C_in, H, W), mlp_input (B, N, 27))`` ->
    ``dict(depth_logits=(B*N, D, H, W), context=(B*N, C_ctx, H, W))``;
    the depth distribution is ``depth_logits.softmax(1)``.
    """

    def __init__(self,
                 in_channels: int,
                 mid_channels: int,
                 context_channels: int,
                 depth_channels: Optional[int] = None,
                 depth_bins: Optional[Sequence[float]] = None,
                 mlp_input_dim: int = MLP_INPUT_DIM,
                 use_dcn: bool = False,
                 dcn_groups: int = 4,
                 aspp_dilations: Sequence[int] = ASPP_DILATIONS,
                 aspp_dropout: float = ASPP_DROPOUT,
                 norm_cfg: Optional[dict] = None,
                 init_cfg: Union[dict, List[dict], None] = None) -> None:
        super().__init__(init_cfg=init_cfg)
        self.in_channels = in_channels
        self.mid_channels = mid_channels
        self.context_channels = context_channels
        if (depth_channels is None) == (depth_bins is None):
            raise ValueError('DepthNet: give exactly one of depth_channels and '
                             f'depth_bins, got {depth_channels!r} and '
                             f'{depth_bins!r}')
        if depth_bins is not None:
            depth_channels = DepthBins.of(depth_bins).count
        self.depth_channels = depth_channels
        self.mlp_input_dim = mlp_input_dim
        self.reduce_conv = nn.Sequential(
            nn.Conv2d(in_channels, mid_channels, 3, padding=1),
            build_norm_layer(norm_cfg, mid_channels),
            nn.ReLU(inplace=True))
        self.context_conv = nn.Conv2d(mid_channels, context_channels, 1)
        self.bn = nn.BatchNorm1d(mlp_input_dim)
        self.depth_mlp = Mlp(mlp_input_dim, mid_channels, mid_channels)
        self.depth_se = SELayer(mid_channels)
        self.context_mlp = Mlp(mlp_input_dim, mid_channels, mid_channels)
        self.context_se = SELayer(mid_channels)
        blocks: List[nn.Module] = [
            BasicBlock(mid_channels, mid_channels, norm_cfg=norm_cfg)
            for _ in range(NUM_RES_BLOCKS)]
        blocks.append(ASPP(mid_channels, mid_channels, aspp_dilations,
                           aspp_dropout, norm_cfg))
        blocks.append(DeformConv2dPack(mid_channels, mid_channels,
                                       DCN_KERNEL, groups=dcn_groups)
                      if use_dcn else nn.Identity())
        blocks.append(nn.Conv2d(mid_channels, depth_channels, 1))
        self.depth_conv = nn.Sequential(*blocks)

    def embed_camera(self, mlp_input: torch.Tensor,
                     num_images: int) -> torch.Tensor:
        """Normalised camera descriptor, (B, N, 27) -> (B*N, 27)."""
        if mlp_input.dim() != 3 or mlp_input.shape[-1] != self.mlp_input_dim:
            raise ValueError(f'DepthNet: mlp_input expected (B, N, '
                             f'{self.mlp_input_dim}), got '
                             f'{tuple(mlp_input.shape)}')
        if mlp_input.shape[0] * mlp_input.shape[1] != num_images:
            raise ValueError(f'DepthNet: mlp_input {tuple(mlp_input.shape)} '
                             f'has B*N != {num_images} images of x')
        return self.bn(mlp_input.reshape(-1, self.mlp_input_dim))

    @property
    def depth_logit_conv(self) -> nn.Conv2d:
        """The final 1x1 conv of the depth branch, C_mid -> D logits."""
        return self.depth_conv[-1]

    def forward_features(self, x: torch.Tensor,
                         mlp_input: torch.Tensor) -> Dict[str, torch.Tensor]:
        """Everything but the final depth conv (the trunk SPM's decoders share).

        Returns:
            ``dict(depth_feat=(B*N, C_mid, H, W), context=(B*N, C_ctx, H, W))``;
            ``depth_logit_conv(depth_feat)`` is :meth:`forward`'s
            ``depth_logits``.
        """
        if x.dim() != 4 or x.shape[1] != self.in_channels:
            raise ValueError(f'DepthNet: x expected (B*N, {self.in_channels}, '
                             f'H, W), got {tuple(x.shape)}')
        cam = self.embed_camera(mlp_input, x.shape[0])
        feat = self.reduce_conv(x)
        context_gate = self.context_mlp(cam)[..., None, None]
        context = self.context_conv(self.context_se(feat, context_gate))
        depth_gate = self.depth_mlp(cam)[..., None, None]
        depth_feat = self.depth_se(feat, depth_gate)
        for layer in list(self.depth_conv)[:-1]:
            depth_feat = layer(depth_feat)
        return dict(depth_feat=depth_feat, context=context)

    def forward(self, x: torch.Tensor,
                mlp_input: torch.Tensor) -> Dict[str, torch.Tensor]:
        """See the class docstring."""
        out = self.forward_features(x, mlp_input)
        return dict(depth_logits=self.depth_logit_conv(out['depth_feat']),
                    context=out['context'])
