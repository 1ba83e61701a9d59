"""IA-BEV: BEVDepth with instance-aware depth (SPM + SBL)."""
from __future__ import annotations

from typing import Dict, List, Optional

import torch

from iabev_plugin.registry import MODELS, build_model
from ..depth.camera_params import build_mlp_input
from iabev_plugin.structures.camera_geometry import FrameGeometry
from ..depth.self_boosting_stereo import FUSIONS, fuse_stereo
from .bevdepth import BEVDepth

# readings of "they are supplied to SBL simultaneously" (docs/readings.md,
# "Frame T-1"): stereo for T only, or for T-1 too (matched against T)
STEREO_FRAMES = ('current', 'both')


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
    earlier frame: with ``stereo_frames='current'`` (default) it is mono
    only; with ``'both'`` its object pixels are matched against frame T
    (the reversed pair, ``BatchCameraGeometry.stereo_pair(reference=1)``)
    without gradient, as BEVStereo does for its sweep frame (the paper feeds
    T and T-1 to SPM individually and "both to SBL simultaneously").

    Losses: BEVDepth's detection + depth BCE (on the final depth of T) +
    :class:`InstanceDepthLoss` (absolute / relative, on the mono object
    logits of T, as the paper supervises the category-specific decoders).

    Args:
        instance_parser: config of the parser (its ``stride`` must equal the
            view transformer's ``feat_stride``).
        stereo: optional :class:`SelfBoostingStereo` config; needs the image
            neck to return ``dict(img_feat=..., stereo_feat=...)``.
        instance_depth_loss: optional :class:`InstanceDepthLoss` config.
        stereo_fusion: how the mono and stereo depths are "summed"
            (:func:`fuse_stereo`: ``'product'``, ``'prob_sum'`` or
            ``'logit_sum'``; ``docs/readings.md``).
        stereo_loss: optional :class:`StereoMatchingLoss` config: the
            matcher's own distribution of every round is supervised by the
            LiDAR depth of the object pixels (issue 20, lever a; off by
            default: the paper trains the matcher through the fused depth
            only, and there it learned constant scores).
        stereo_moving_speed: in training only, object pixels of objects
            whose matched GT box moves faster than this (m/s) get no stereo
            (they keep the mono logits and give no stereo-loss term).  Why:
            the static-world warp of temporal stereo is wrong for a moving
            object, so half of the demo world's object cells taught the
            matcher a wrong match.  Read only in ``self.training``; inference
            reads no ground truth.  None (default) = off.
        instance_loss_balance: optional :class:`GradientBalance` config:
            the instance losses' gradient on the depth logits is rescaled to
            ``ratio`` times that of every loss reading the final depth
            (detection + depth BCE), instead of the fixed lambdas setting it
            (issue 20: L_abs's gradient on the depth net was ~3.5x all of
            detection's).  None (default) = the paper's lambdas alone.
        joint_frame_encoding: encode T and T-1 in one image-encoder call
            (the frames concatenated on the batch axis), so that both go
            through the same batch-norm call and their stereo features share
            one normalisation (separate calls normalise each frame by its
            own batch statistics in training, a per-frame shift the matcher
            has to undo).  With ``prev_frame_no_grad`` T-1's outputs are
            detached.  False (default) = one call per frame.
        stereo_frames: ``'current'`` (stereo for frame T only) or ``'both'``
            (frame T-1 also gets SBL stereo, matched against T under
            ``torch.no_grad()``: no gradient reaches the stereo module or the
            stereo features through T-1, whatever ``prev_frame_no_grad``;
            in training mode its matcher norms still see T-1's batch
            statistics, as BEVStereo's do).  Needs ``stereo``.
        **kwargs: :class:`BEVDepth` arguments.
    """

    def __init__(self, instance_parser: dict, stereo: Optional[dict] = None,
                 instance_depth_loss: Optional[dict] = None,
                 stereo_fusion: str = 'product', stereo_frames: str = 'current',
                 stereo_loss: Optional[dict] = None,
                 stereo_moving_speed: Optional[float] = None,
                 joint_frame_encoding: bool = False,
                 instance_loss_balance: Optional[dict] = None,
                 **kwargs) -> None:
        super().__init__(**kwargs)
        self.instance_loss_balance = build_model(instance_loss_balance) \
            if instance_loss_balance else None
        if (stereo_loss or stereo_moving_speed is not None) and not stereo:
            raise ValueError('IABEV: stereo_loss / stereo_moving_speed need a '
                             'stereo config (stereo is None)')
        if stereo_moving_speed is not None and not stereo_moving_speed >= 0:
            raise ValueError(f'IABEV.stereo_moving_speed: expected >= 0 m/s '
                             f'or None, got {stereo_moving_speed}')
        self.stereo_moving_speed = (None if stereo_moving_speed is None
                                    else float(stereo_moving_speed))
        self.joint_frame_encoding = bool(joint_frame_encoding)
        self.stereo_loss = build_model(stereo_loss) if stereo_loss else None
        if stereo_fusion not in FUSIONS:
            raise ValueError(f'IABEV.stereo_fusion: expected one of {FUSIONS}, '
                             f'got {stereo_fusion!r}')
        self.stereo_fusion = stereo_fusion
        if stereo_frames not in STEREO_FRAMES:
            raise ValueError(f'IABEV.stereo_frames: expected one of '
                             f'{STEREO_FRAMES}, got {stereo_frames!r}')
        if stereo_frames == 'both' and not stereo:
            raise ValueError("IABEV.stereo_frames='both' needs a stereo "
                             'config (stereo is None)')
        self.stereo_frames = stereo_frames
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

    def encode_frames(self, imgs: torch.Tensor
                      ) -> List[Dict[str, torch.Tensor]]:
        """Per frame, the image encoder's output; with
        ``joint_frame_encoding`` both frames in one call (one batch-norm
        call), else :meth:`BEVDepth.encode_frames`."""
        if not self.joint_frame_encoding or self.num_frames < 2:
            return super().encode_frames(imgs)
        b, _, n = imgs.shape[:3]
        frames = imgs[:, :self.num_frames].transpose(0, 1).flatten(0, 2)
        out = self.encode_image(frames)                  # (F*B*N, ...)
        encoded = []
        for frame in range(self.num_frames):
            part = {}
            for key, value in out.items():
                v = None if value is None else \
                    value[frame * b * n:(frame + 1) * b * n]
                if v is not None and frame > 0 and self.prev_frame_no_grad:
                    v = v.detach()
                part[key] = v
            encoded.append(part)
        return encoded

    def moving_pixels(self, objects, data_samples) -> Optional[torch.Tensor]:
        """(P,) bool: object pixels of frame T whose matched GT box moves
        faster than ``stereo_moving_speed`` (training only; None when off or
        in eval mode, so inference never reads the ground truth)."""
        if self.stereo_moving_speed is None or not self.training or \
                objects.num_pixels == 0:
            return None
        num_cams = objects.num_images // len(data_samples)
        obj = objects.object_id
        gt_index = objects.gt_index[obj]
        sample = objects.image_index[obj] // num_cams
        moving = torch.zeros(objects.num_pixels, dtype=torch.bool,
                             device=gt_index.device)
        for b, s in enumerate(data_samples):
            mine = (sample == b) & (gt_index >= 0)
            if not bool(mine.any()):
                continue
            boxes = s.gt_instances_3d.bboxes_3d
            boxes = getattr(boxes, 'tensor', boxes)
            if boxes.shape[-1] < 9:
                raise ValueError(f'IABEV.stereo_moving_speed: GT boxes of '
                                 f'sample {b} have {boxes.shape[-1]} values, '
                                 f'expected 9 (with the velocity vx, vy)')
            speed = boxes[:, 7:9].float().norm(dim=1).to(gt_index.device)
            moving[mine] = speed[gt_index[mine]] > self.stereo_moving_speed
        return moving

    def frame_depth(self, frame: int, encoded: List[Dict[str, torch.Tensor]],
                    frame_geometry: FrameGeometry, data_samples=None
                    ) -> Dict[str, torch.Tensor]:
        """Objects of the frame -> SPM mono logits; for T (and for T-1 with
        ``stereo_frames='both'``), + SBL stereo against the other frame.

        Returns the depth net's dict plus ``objects``, ``mono_logits``
        (B*N, D, h, w) and, where stereo ran, ``stereo`` (SBL's output dict)
        with ``depth_logits`` the fused logits."""
        g = frame_geometry
        objects = self.instance_parser(data_samples, frame, g.num_cams,
                                       g.img_hw)
        mlp_input = build_mlp_input(g.cam2img, g.img_aug, g.cam2lidar, g.bda)
        out = dict(self.depth_net(encoded[frame]['feat'], mlp_input, objects))
        out['objects'] = objects
        out['mono_logits'] = out['depth_logits']
        if self.instance_loss_balance is not None and frame == 0:
            # detection reads its own autograd node of the same values, so
            # the balance's hook sees detection's gradient alone
            out['depth_logits'] = out['depth_logits'].view_as(
                out['depth_logits'])
        with_stereo = self.stereo is not None and (
            frame == 0 or (frame == 1 and self.stereo_frames == 'both'))
        if with_stereo:
            if encoded[0]['stereo_feat'] is None:
                raise ValueError('IABEV: stereo is configured but the image '
                                 'neck returns no stereo_feat (set '
                                 'return_stereo_feat=True)')
            other = 1 - frame
            # T-1 against T carries no gradient (BEVStereo's sweep stereo)
            with torch.set_grad_enabled(torch.is_grad_enabled() and
                                        frame == 0):
                exclude = self.moving_pixels(objects, data_samples) \
                    if frame == 0 else None
                stereo = self.stereo(encoded[frame]['stereo_feat'],
                                     encoded[other]['stereo_feat'],
                                     objects=objects, exclude=exclude,
                                     **g.batch.stereo_pair(reference=frame))
            out['stereo'] = stereo
            out['depth_logits'] = fuse_stereo(out['mono_logits'], stereo,
                                              objects, self.stereo_fusion)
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
            # 'instance_logits': the same mono logits with the gradient
            # stopped where the depth net's instance_grad_stop says
            inst_in = depth_out.get('instance_logits',
                                    depth_out['mono_logits'])
            if self.instance_loss_balance is not None:
                inst_in = self.instance_loss_balance(
                    inst_in, depth_out['depth_logits'])
            inst = self.instance_depth_loss(inst_in, depth_out['objects'],
                                            gt_depth, gt_box)
            losses.update({f'{k}_depth' if not k.endswith('depth') else k: v
                           for k, v in inst.items()})
        if self.stereo_loss is not None and 'stereo' in depth_out:
            gt_box = torch.stack([s.gt_depth_box for s in data_samples]
                                 ).flatten(0, 1)
            losses.update(self.stereo_loss(depth_out['stereo'],
                                           depth_out['objects'], gt_depth,
                                           gt_box))
        return losses
