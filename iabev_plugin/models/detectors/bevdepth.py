"""BEVDepth with two key frames (the paper's baseline), pure PyTorch."""
from __future__ import annotations

import dataclasses
from typing import Dict, List, Optional, Tuple

import torch
from mmengine.model import BaseModel

from iabev_plugin.registry import MODELS, build_model
from iabev_plugin.structures import transform_boxes
from iabev_plugin.structures.camera_geometry import (BatchCameraGeometry,
                                                    FrameGeometry)
from ..depth.camera_params import build_mlp_input

ForwardResults = Dict[str, torch.Tensor]


@MODELS.register_module()
class BEVDepth(BaseModel):
    """BEVDepth: image backbone -> camera-aware DepthNet -> LSS -> BEV -> CenterHead.

    ``inputs`` come from :class:`BEVDataPreprocessor`: ``imgs`` (B, F, N, 3, H, W)
    with frame 0 = T and frame 1 = T-1, and the stacked ``geometry`` bundle
    (docs/architecture.md).  Every frame is lifted into the BEV frame of T
    (``bda @ prev2cur @ cam2lidar`` for T-1) and the frames' BEV features are
    concatenated along channels, as BEVDepth's two-key-frame models do.

    Args:
        img_backbone, img_neck: image encoder; the neck returns stride-16
            features (B*N, C, H/16, W/16) (first element if it returns more).
        depth_net: maps (features, mlp_input) to ``depth_logits``
            (B*N, D, h, w) and ``context`` (B*N, C_ctx, h, w).
        view_transformer: :class:`LSSViewTransformer`.
        bev_encoder: BEV trunk + neck, (B, F*C_ctx, Y, X) -> list of BEV maps.
        bbox_head: CenterHead-style head with ``loss`` / ``predict``.
        depth_loss: loss on ``depth_logits`` of frame T against ``gt_depth``.
        num_frames: key frames used (1 or 2).
        prev_frame_no_grad: run the image branch of T-1 without gradient.
        channels_last: feed the image and BEV encoders NHWC tensors
            (``torch.channels_last``); oneDNN's CPU convolutions, bfloat16
            ones above all, are faster in that layout.  Results are the same
            up to float rounding.
        camera_params_frame: ``'own'``: the camera descriptor of frame f
            uses f's ``cam2lidar``; ``'key'``: every frame uses frame T's,
            as BEVDepth's DepthNet does (``base_lss_fpn.py:214-218``; with
            :class:`~iabev_plugin.datasets.transforms.BEVDepthEgoFrame`
            for official checkpoints).  The same within calibration time
            offsets in our LiDAR frame.

    A data sample whose metainfo has ``bev2lidar`` (4, 4) (set by
    ``BEVDepthEgoFrame``) gets its predictions mapped by it after
    ``inv(bda)``, into the LiDAR(T) frame the metric expects.
    """

    def __init__(self,
                 img_backbone: dict,
                 img_neck: dict,
                 depth_net: dict,
                 view_transformer: dict,
                 bev_encoder: dict,
                 bbox_head: dict,
                 depth_loss: Optional[dict] = None,
                 num_frames: int = 2,
                 prev_frame_no_grad: bool = True,
                 channels_last: bool = False,
                 camera_params_frame: str = 'own',
                 data_preprocessor: Optional[dict] = None,
                 init_cfg: Optional[dict] = None) -> None:
        # built here, not by mmengine's BaseModel (which would resolve it in
        # the caller's default scope)
        if data_preprocessor is None or isinstance(data_preprocessor, dict):
            data_preprocessor = build_model(
                data_preprocessor or dict(type='BEVDataPreprocessor'))
        super().__init__(data_preprocessor=data_preprocessor, init_cfg=init_cfg)
        self.img_backbone = build_model(img_backbone)
        self.img_neck = build_model(img_neck)
        self.depth_net = build_model(depth_net)
        self.view_transformer = build_model(view_transformer)
        self.bev_encoder = build_model(bev_encoder)
        self.bbox_head = build_model(bbox_head)
        self.depth_loss = build_model(depth_loss) if depth_loss else None
        if num_frames not in (1, 2):
            raise ValueError(f'BEVDepth.num_frames: expected 1 or 2, got {num_frames}')
        self.num_frames = num_frames
        self.prev_frame_no_grad = prev_frame_no_grad
        self.channels_last = channels_last
        if camera_params_frame not in ('own', 'key'):
            raise ValueError(f"BEVDepth.camera_params_frame: expected 'own' or "
                             f"'key', got {camera_params_frame!r}")
        self.camera_params_frame = camera_params_frame
        self._params_in_layout = False

    def _layout(self, x: torch.Tensor) -> torch.Tensor:
        """``x`` in the encoders' memory layout; on the first call also the
        4D weights (after any init / checkpoint load, before the first
        optimizer step; the Parameter objects stay the same)."""
        if not self.channels_last:
            return x
        if not self._params_in_layout:
            # nn.Module.to(memory_format=) would refuse 5D (sparse conv) weights
            self._apply(lambda t: t.contiguous(memory_format=torch.channels_last)
                        if t.dim() == 4 else t)
            self._params_in_layout = True
        return x.contiguous(memory_format=torch.channels_last)

    # ------------------------------------------------------------------ parts
    def encode_image(self, imgs: torch.Tensor) -> Dict[str, torch.Tensor]:
        """(B*N, 3, H, W) -> ``feat`` (B*N, C, H/16, W/16) and ``stereo_feat``
        (the neck's stride-4 feature when it returns one, else None)."""
        out = self.img_neck(self.img_backbone(self._layout(imgs)))
        if isinstance(out, dict):
            return dict(feat=out['img_feat'], stereo_feat=out.get('stereo_feat'))
        feat = out[0] if isinstance(out, (list, tuple)) else out
        return dict(feat=feat, stereo_feat=None)

    def frame_depth(self, frame: int, encoded: List[Dict[str, torch.Tensor]],
                    frame_geometry: FrameGeometry, data_samples=None
                    ) -> Dict[str, torch.Tensor]:
        """Depth net of one frame: ``depth_logits`` (B*N, D, h, w) and
        ``context`` (B*N, C, h, w).  Detectors with other depth components
        override this hook (see :class:`IABEV`).

        Args:
            frame: 0 = T, 1 = T-1.
            encoded: per frame, :meth:`encode_image`'s output.
            frame_geometry: the frame's matrices (``frame_geometry.batch`` is
                the whole bundle, for components that need both frames).
            data_samples: the batch's data samples.
        """
        g = frame_geometry
        mlp_input = build_mlp_input(g.cam2img, g.img_aug, g.cam2lidar, g.bda)
        return self.depth_net(encoded[frame]['feat'], mlp_input)

    def encode_frames(self, imgs: torch.Tensor
                      ) -> List[Dict[str, torch.Tensor]]:
        """(B, F, N, 3, H, W) -> per frame (T first), :meth:`encode_image`'s
        output; one image-encoder call per frame (IA-BEV can encode both
        frames in one call, :class:`IABEV`'s ``joint_frame_encoding``)."""
        encoded = []
        for frame in range(self.num_frames):
            with self._grad_context(frame):
                encoded.append(self.encode_image(imgs[:, frame].flatten(0, 1)))
        return encoded

    def _grad_context(self, frame: int):
        no_grad = frame > 0 and self.prev_frame_no_grad
        return torch.set_grad_enabled(torch.is_grad_enabled() and not no_grad)

    def extract_feat(self, inputs: dict, data_samples=None
                     ) -> Tuple[List[torch.Tensor], Dict[str, torch.Tensor]]:
        """BEV features and the depth output of frame T."""
        imgs = inputs['imgs']
        geometry = BatchCameraGeometry.of(inputs['geometry'], imgs.shape[-2:])
        batch, num_frames_in, num_cams = imgs.shape[:3]
        if num_frames_in < self.num_frames:
            raise ValueError(f"inputs['imgs'] has {num_frames_in} frames, "
                             f'the model needs {self.num_frames}')
        for key in ('cam2img', 'img_aug', 'cam2lidar'):
            shape = tuple(geometry[key].shape)
            if len(shape) != 5 or shape[1] < self.num_frames or \
                    shape[2] != num_cams:
                raise ValueError(
                    f"inputs['geometry'][{key!r}] has shape {shape}, expected "
                    f'(B, F >= {self.num_frames}, {num_cams}, 4, 4) like '
                    f"inputs['imgs'] {tuple(imgs.shape)}")
        # Every frame is encoded first: a frame's depth may need another
        # frame's features (temporal stereo of T against T-1).
        encoded = self.encode_frames(imgs)
        bevs, depth_out_t = [], None
        for frame in range(self.num_frames):
            geo = geometry.frame(frame)
            if self.camera_params_frame == 'key':
                # the camera descriptor of the key frame for every frame (the
                # official DepthNet); the lift keeps the frame's own cam2bev
                geo = dataclasses.replace(geo,
                                          cam2lidar=geometry['cam2lidar'][:, 0])
            with self._grad_context(frame):
                out = self.frame_depth(frame, encoded, geo, data_samples)
                depth = out.get('depth')
                if depth is None:
                    depth = out['depth_logits'].softmax(1)
                bev = self.view_transformer(depth, out['context'], geo.cam2img,
                                            geo.img_aug, geo.cam2bev)
            bevs.append(bev)
            if frame == 0:
                depth_out_t = out
        bev_feats = self.bev_encoder(self._layout(torch.cat(bevs, 1)))
        if isinstance(bev_feats, torch.Tensor):
            bev_feats = [bev_feats]
        return list(bev_feats), depth_out_t

    # ------------------------------------------------------------------ modes
    def forward(self, inputs: dict, data_samples=None, mode: str = 'tensor'):
        if mode == 'loss':
            return self.loss(inputs, data_samples)
        if mode == 'predict':
            return self.predict(inputs, data_samples)
        if mode == 'tensor':
            feats, _ = self.extract_feat(inputs, data_samples)
            return self.bbox_head(feats)
        raise ValueError(f'BEVDepth.forward: mode must be loss / predict / '
                         f'tensor, got {mode!r}')

    def loss(self, inputs: dict, data_samples) -> Dict[str, torch.Tensor]:
        feats, depth_out = self.extract_feat(inputs, data_samples)
        gt = [s.gt_instances_3d for s in data_samples]
        losses = dict(self.bbox_head.loss(feats, gt))
        if self.depth_loss is not None:
            gt_depth = torch.stack([s.gt_depth for s in data_samples]).flatten(0, 1)
            losses['loss_depth'] = self.depth_loss(depth_out['depth_logits'],
                                                   gt_depth)
        return losses

    def predict(self, inputs: dict, data_samples) -> list:
        feats, depth_out = self.extract_feat(inputs, data_samples)
        metas = [s.metainfo for s in data_samples]
        results = self.bbox_head.predict(feats, metas)
        depth = depth_out.get('depth')
        if depth is None:
            depth = depth_out['depth_logits'].softmax(1)
        # Expected depth per feature cell, shown at image resolution (each
        # cell covers stride x stride pixels) so that it is scored against
        # every LiDAR pixel, like gt_depth.
        stride = self.view_transformer.feat_stride
        expected = self.expected_depth(depth)                 # (B*N, h, w)
        expected = expected.repeat_interleave(stride, 1).repeat_interleave(stride, 2)
        num_cams = inputs['imgs'].shape[2]
        expected = expected.view(len(data_samples), num_cams, *expected.shape[1:])
        bda = inputs['geometry']['bda']
        for sample, pred, exp, aug in zip(data_samples, results, expected, bda):
            # Boxes leave the model in the un-augmented LiDAR(T) frame.
            to_lidar = torch.linalg.inv(aug)
            bev2lidar = sample.metainfo.get('bev2lidar')  # BEVDepthEgoFrame
            if bev2lidar is not None:
                to_lidar = to_lidar.new_tensor(bev2lidar) @ to_lidar
            pred.bboxes_3d = transform_boxes(pred.bboxes_3d, to_lidar)
            sample.pred_instances_3d = pred
            sample.pred_depth = exp
        return data_samples

    def expected_depth(self, depth: torch.Tensor) -> torch.Tensor:
        """(B*N, D, h, w) distribution -> (B*N, h, w) expected depth in metres."""
        centers = self.view_transformer.bins.centers(depth.device, depth.dtype)
        return (depth * centers.view(1, -1, 1, 1)).sum(1)
