"""IA-BEV: BEVDepth with instance-aware depth (SPM + SBL)."""
from __future__ import annotations

from typing import Dict, List, Optional, Tuple

import torch

from iabev_plugin.registry import MODELS, build_model
from ..depth.camera_params import build_mlp_input
from ..depth.self_boosting_stereo import add_stereo_logits, stereo_geometry
from .bevdepth import BEVDepth


@MODELS.register_module()
class IABEV(BEVDepth):
    """IA-BEV (AAAI 2024) on the BEVDepth baseline.

    Per frame, the :class:`InstanceParser` turns the frame's 2D instances into
    object pixel sets at the depth grid; the depth net (a
    :class:`StructuralPriorsDepthNet`, or any depth net taking ``objects``)
    predicts the mono depth logits.  For frame T, :class:`SelfBoostingStereo`
    matches the object pixels against frame T-1 (stride-4 stereo features of
    the image neck) and its stereo logits are added to the mono logits at
    those pixels (the paper's sum of the two estimates).  Frame T-1 has no
    earlier frame, so it is mono only (the paper feeds T and T-1 to SPM
    individually and both to SBL together).

    Losses: BEVDepth's detection + depth BCE (on the final depth of T) +
    :class:`InstanceDepthLoss` (absolute / relative, on the mono object
    logits of T, as the paper supervises the category-specific decoders).

    Args:
        instance_parser: config of the parser (its ``stride`` must equal the
            view transformer's ``feat_stride``).
        stereo: optional :class:`SelfBoostingStereo` config; needs the image
            neck to return ``dict(img_feat=..., stereo_feat=...)``.
        instance_depth_loss: optional :class:`InstanceDepthLoss` config.
        **kwargs: :class:`BEVDepth` arguments.
    """

    def __init__(self, instance_parser: dict, stereo: Optional[dict] = None,
                 instance_depth_loss: Optional[dict] = None, **kwargs) -> None:
        super().__init__(**kwargs)
        self.instance_parser = build_model(instance_parser)
        if self.instance_parser.stride != self.view_transformer.feat_stride:
            raise ValueError(
                f'IABEV: instance_parser.stride ({self.instance_parser.stride}) '
                f'must equal view_transformer.feat_stride '
                f'({self.view_transformer.feat_stride})')
        self.stereo = build_model(stereo) if stereo else None
        if self.stereo is not None and self.num_frames < 2:
            raise ValueError('IABEV: stereo needs num_frames=2')
        self.instance_depth_loss = build_model(instance_depth_loss) \
            if instance_depth_loss else None

    def extract_feat(self, inputs: dict, data_samples=None):
        if data_samples is None:
            raise ValueError('IABEV needs data_samples (their instances_2d)')
        return super().extract_feat(inputs, data_samples)

    def frame_depth(self, frame: int, encoded: List[Dict[str, torch.Tensor]],
                    geometry: Dict[str, torch.Tensor],
                    geo: Dict[str, torch.Tensor], data_samples=None,
                    img_hw: Optional[Tuple[int, int]] = None
                    ) -> Dict[str, torch.Tensor]:
        """Objects of the frame -> SPM mono logits; for T, + SBL stereo."""
        num_cams = geo['cam2img'].shape[1]
        objects = self.instance_parser(data_samples, frame, num_cams, img_hw)
        mlp_input = build_mlp_input(geo['cam2img'], geo['img_aug'],
                                    geo['cam2lidar'], geo['bda'])
        out = dict(self.depth_net(encoded[frame]['feat'], mlp_input, objects))
        out['objects'] = objects
        out['mono_logits'] = out['depth_logits']
        if frame == 0 and self.stereo is not None:
            if encoded[0]['stereo_feat'] is None:
                raise ValueError('IABEV: stereo is configured but the image '
                                 'neck returns no stereo_feat (set '
                                 'return_stereo_feat=True)')
            stereo = self.stereo(encoded[0]['stereo_feat'],
                                 encoded[1]['stereo_feat'], objects=objects,
                                 **stereo_geometry(geometry))
            out['stereo'] = stereo
            out['depth_logits'] = add_stereo_logits(
                out['mono_logits'], stereo['stereo_logits'], objects)
        return out

    def loss(self, inputs: dict, data_samples) -> Dict[str, torch.Tensor]:
        feats, depth_out = self.extract_feat(inputs, data_samples)
        gt = [s.gt_instances_3d for s in data_samples]
        losses = dict(self.bbox_head.loss(feats, gt))
        gt_depth = torch.stack([s.gt_depth for s in data_samples]).flatten(0, 1)
        if self.depth_loss is not None:
            losses['loss_depth'] = self.depth_loss(depth_out['depth_logits'],
                                                   gt_depth)
        if self.instance_depth_loss is not None:
            gt_box = torch.stack([s.gt_depth_box for s in data_samples]
                                 ).flatten(0, 1)
            inst = self.instance_depth_loss(depth_out['mono_logits'],
                                            depth_out['objects'], gt_depth,
                                            gt_box)
            losses.update({f'{k}_depth' if not k.endswith('depth') else k: v
                           for k, v in inst.items()})
        return losses
