"""CenterPoint-style multi-task centre head (the BEVDepth detection head).

Input: BEV features ``(B, C, Y, X)`` on the head's grid (``bbox_coder``'s
``bev`` grid coarsened by ``out_size_factor``; see "BEV grid" in
``docs/architecture.md``: column ``ix`` along +x, row ``iy`` along +y).
Boxes are ``(x, y, z, l, w, h, yaw, vx, vy)`` in that BEV frame (the
augmented key-frame LiDAR frame), z = gravity centre.

Classes are split into tasks (BEVDepth: car | truck, construction_vehicle |
bus, trailer | barrier | motorcycle, bicycle | pedestrian, traffic_cone);
every task has its own heatmap (one channel per class of the task) and
regression maps, decoded and NMS-ed on its own.
"""
from __future__ import annotations

import copy
import math
from typing import Dict, List, Optional, Sequence, Tuple, Union

import torch
from mmengine import dist
from mmengine.model import BaseModule
from mmengine.structures import InstanceData
from torch import Tensor, nn

from iabev_plugin.models.backbones.norm import build_norm_layer
from iabev_plugin.models import losses as _losses  # noqa: F401 (registers the losses)
from iabev_plugin.ops.nms import circle_nms, size_aware_circle_nms
from iabev_plugin.registry import MODELS, build_model, build_task_util
from iabev_plugin.structures.classes import NUSCENES_CLASSES
from . import bbox_coder as _coder  # noqa: F401 (registers the coder)
from .target_utils import draw_gaussian_heatmaps, gaussian_radius

# Regression maps in the order of the box code (see bbox_coder) and their
# channel counts; 'vel' is optional.
REG_HEADS: Tuple[Tuple[str, int], ...] = (
    ('reg', 2), ('height', 1), ('dim', 3), ('rot', 2), ('vel', 2))

# Sigmoid outputs are clipped away from 0 / 1 so that the focal loss's logs
# stay finite (CenterNet's ``clip_sigmoid``).
SIGMOID_CLIP = 1e-4

DEFAULT_TASKS = (
    dict(num_class=1, class_names=['car']),
    dict(num_class=2, class_names=['truck', 'construction_vehicle']),
    dict(num_class=2, class_names=['bus', 'trailer']),
    dict(num_class=1, class_names=['barrier']),
    dict(num_class=2, class_names=['motorcycle', 'bicycle']),
    dict(num_class=2, class_names=['pedestrian', 'traffic_cone']),
)

DEFAULT_COMMON_HEADS = dict(reg=(2, 2), height=(1, 2), dim=(3, 2), rot=(2, 2),
                            vel=(2, 2))

DEFAULT_TRAIN_CFG = dict(
    gaussian_overlap=0.1,       # min IoU kept inside the Gaussian radius
    min_radius=2,               # cells
    max_objs=500,               # per sample and task
    radius_mode='centerpoint',  # see target_utils.gaussian_radius
    code_weights=[1.0] * 8 + [0.5, 0.5],
)

DEFAULT_TEST_CFG = dict(
    nms_type='circle',          # 'circle', 'size_aware_circle' or None
    # Per task, mmdet3d / BEVDepth semantics: a threshold on the SQUARED BEV
    # centre distance (m^2); circle_nms gets radius = sqrt(min_radius).
    min_radius=[4, 12, 10, 1, 0.85, 0.175],
    thresh_scale=None,          # per task, for 'size_aware_circle'
    post_max_size=83,           # boxes kept per task after NMS
)

NMS_TYPES = ('circle', 'size_aware_circle', None)


def clip_sigmoid(x: Tensor, eps: float = SIGMOID_CLIP) -> Tensor:
    """``sigmoid(x)`` clamped to ``[eps, 1 - eps]``."""
    return torch.clamp(x.sigmoid(), min=eps, max=1 - eps)


def _merge_cfg(name: str, defaults: dict, cfg: Optional[dict]) -> dict:
    out = copy.deepcopy(defaults)
    unknown = sorted(set(cfg or {}) - set(defaults))
    if unknown:
        raise KeyError(f'{name}: unknown keys {unknown}; expected a subset of '
                       f'{sorted(defaults)}')
    out.update(copy.deepcopy(cfg or {}))
    return out


def _conv_norm_relu(in_ch: int, out_ch: int, kernel: int,
                    norm_cfg: Optional[dict]) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv2d(in_ch, out_ch, kernel, padding=kernel // 2, bias=False),
        build_norm_layer(norm_cfg, out_ch), nn.ReLU(inplace=True))


@MODELS.register_module()
class SeparateHead(BaseModule):
    """One task's output branches: ``(num_conv - 1)`` conv-BN-ReLU then a conv.

    Args:
        in_channels: channels of the shared feature.
        heads: ``name -> (out_channels, num_conv)``.
        head_conv: hidden channels of every branch.
        final_kernel: kernel size of all convs of the branches.
        init_bias: initial bias of the ``'heatmap'`` output, the logit of the
            prior peak probability (-2.19 ~ logit(0.1), CenterNet).
        norm_cfg: see ``models.backbones.norm``.
    """

    def __init__(self,
                 in_channels: int,
                 heads: Dict[str, Tuple[int, int]],
                 head_conv: int = 64,
                 final_kernel: int = 3,
                 init_bias: float = -2.19,
                 norm_cfg: Optional[dict] = None,
                 init_cfg: Optional[dict] = None):
        super().__init__(init_cfg=init_cfg)
        self.heads = dict(heads)
        self.init_bias = init_bias
        for name, (out_ch, num_conv) in self.heads.items():
            if num_conv < 1:
                raise ValueError(f'SeparateHead: head {name!r} needs num_conv '
                                 f'>= 1, got {num_conv}')
            layers: List[nn.Module] = []
            ch = in_channels
            for _ in range(num_conv - 1):
                layers.append(_conv_norm_relu(ch, head_conv, final_kernel,
                                              norm_cfg))
                ch = head_conv
            layers.append(nn.Conv2d(ch, out_ch, final_kernel,
                                    padding=final_kernel // 2, bias=True))
            self.add_module(name, nn.Sequential(*layers))
        self._init_branches()

    def _init_branches(self) -> None:
        # Regression branches: Kaiming (fan_out, relu), zero bias; heatmap:
        # default conv init with the prior bias (as mmdet3d's SeparateHead).
        for name in self.heads:
            branch = getattr(self, name)
            if name == 'heatmap':
                nn.init.constant_(branch[-1].bias, self.init_bias)
                continue
            for m in branch.modules():
                if isinstance(m, nn.Conv2d):
                    nn.init.kaiming_normal_(m.weight, mode='fan_out',
                                            nonlinearity='relu')
                    if m.bias is not None:
                        nn.init.zeros_(m.bias)

    def init_weights(self) -> None:
        super().init_weights()
        self._init_branches()

    def forward(self, x: Tensor) -> Dict[str, Tensor]:
        """(B, C, Y, X) -> ``{name: (B, out_channels, Y, X)}``."""
        return {name: getattr(self, name)(x) for name in self.heads}


@MODELS.register_module()
class CenterHead(BaseModule):
    """Multi-task CenterPoint head with BEVDepth's defaults.

    Args:
        in_channels: channels of the input BEV feature (BEVDepth: 256).
        tasks: per task ``dict(class_names=[...], num_class=len)``.
        class_names: all classes; labels are indices into this tuple.
        common_heads: regression branches ``name -> (channels, num_conv)``,
            names from ``reg, height, dim, rot[, vel]`` with those channels.
        share_conv_channel: channels of the shared 3x3 conv.
        num_heatmap_convs: ``num_conv`` of the heatmap branch.
        separate_head: config of each task's :class:`SeparateHead` (without
            ``in_channels`` / ``heads``).
        bbox_coder: config of :class:`CenterPointBBoxCoder` (TASK_UTILS).
        loss_cls: heatmap loss (gets clipped sigmoids, ``avg_factor`` = peaks).
        loss_bbox: regression loss (gets ``weight`` and ``avg_factor`` =
            number of encoded boxes).
        train_cfg: see ``DEFAULT_TRAIN_CFG``; unknown keys raise KeyError.
        test_cfg: see ``DEFAULT_TEST_CFG``; unknown keys raise KeyError.
        norm_cfg: norm of the shared conv and branch convs.
    """

    def __init__(self,
                 in_channels: int = 256,
                 tasks: Sequence[dict] = DEFAULT_TASKS,
                 class_names: Sequence[str] = NUSCENES_CLASSES,
                 common_heads: Optional[dict] = None,
                 share_conv_channel: int = 64,
                 num_heatmap_convs: int = 2,
                 separate_head: Optional[dict] = None,
                 bbox_coder: Optional[dict] = None,
                 loss_cls: Optional[dict] = None,
                 loss_bbox: Optional[dict] = None,
                 train_cfg: Optional[dict] = None,
                 test_cfg: Optional[dict] = None,
                 norm_cfg: Optional[dict] = None,
                 init_cfg: Optional[dict] = None):
        super().__init__(init_cfg=init_cfg)
        self.class_names = tuple(class_names)
        self._setup_tasks(tasks)
        common_heads = dict(DEFAULT_COMMON_HEADS if common_heads is None
                            else common_heads)
        self.reg_keys = self._check_common_heads(common_heads)
        self.train_cfg = _merge_cfg('train_cfg', DEFAULT_TRAIN_CFG, train_cfg)
        self.test_cfg = _merge_cfg('test_cfg', DEFAULT_TEST_CFG, test_cfg)
        self._check_cfgs()

        coder_cfg = dict(type='CenterPointBBoxCoder') if bbox_coder is None \
            else dict(bbox_coder)
        if 'bev' not in coder_cfg:
            raise KeyError('CenterHead: bbox_coder needs the BEV grid '
                           "'bev' = dict(x=[min, max, cell], y=..., z=...)")
        coder_cfg.setdefault('code_size', 9 if 'vel' in self.reg_keys else 7)
        self.bbox_coder = build_task_util(coder_cfg)
        code_len = sum(dict(REG_HEADS)[k] for k in self.reg_keys)
        if len(self.train_cfg['code_weights']) != code_len:
            raise ValueError(
                f'train_cfg.code_weights: expected {code_len} weights for '
                f'heads {self.reg_keys}, got {len(self.train_cfg["code_weights"])}')
        self.loss_cls = build_model(loss_cls or dict(
            type='GaussianFocalLoss', reduction='mean'))
        self.loss_bbox = build_model(loss_bbox or dict(
            type='L1Loss', reduction='mean', loss_weight=0.25))

        self.shared_conv = _conv_norm_relu(in_channels, share_conv_channel, 3,
                                           norm_cfg)
        sep_cfg = dict(type='SeparateHead', init_bias=-2.19, final_kernel=3)
        sep_cfg.update(separate_head or {})
        sep_cfg.setdefault('norm_cfg', norm_cfg)
        self.task_heads = nn.ModuleList()
        for num_cls in self.num_classes:
            heads = copy.deepcopy(common_heads)
            heads['heatmap'] = (num_cls, num_heatmap_convs)
            self.task_heads.append(build_model(dict(
                sep_cfg, in_channels=share_conv_channel, heads=heads)))

    # ------------------------------------------------------------------ setup
    def _setup_tasks(self, tasks: Sequence[dict]) -> None:
        if not tasks:
            raise ValueError('CenterHead: tasks must list at least one task')
        index = {name: i for i, name in enumerate(self.class_names)}
        self.task_class_names: List[Tuple[str, ...]] = []
        task_of = torch.full((len(self.class_names),), -1, dtype=torch.long)
        local_of = torch.full((len(self.class_names),), -1, dtype=torch.long)
        globals_: List[List[int]] = []
        for t, task in enumerate(tasks):
            names = tuple(task['class_names'])
            if 'num_class' in task and task['num_class'] != len(names):
                raise ValueError(f'tasks[{t}]: num_class {task["num_class"]} '
                                 f'!= len(class_names) {len(names)}')
            unknown = [n for n in names if n not in index]
            if unknown:
                raise ValueError(f'tasks[{t}]: classes {unknown} are not in '
                                 f'class_names {self.class_names}')
            for j, name in enumerate(names):
                if task_of[index[name]] >= 0:
                    raise ValueError(f'tasks: class {name!r} is in two tasks')
                task_of[index[name]] = t
                local_of[index[name]] = j
            self.task_class_names.append(names)
            globals_.append([index[n] for n in names])
        self.num_classes = [len(n) for n in self.task_class_names]
        # Buffers (not persistent: derived from the config) so that they
        # follow the module to its device.
        self.register_buffer('_task_of_class', task_of, persistent=False)
        self.register_buffer('_local_of_class', local_of, persistent=False)
        self._task_global_labels = globals_

    @staticmethod
    def _check_common_heads(common_heads: dict) -> List[str]:
        expected = dict(REG_HEADS)
        for name, spec in common_heads.items():
            if name not in expected:
                raise KeyError(f'common_heads: unknown head {name!r}; expected '
                               f'names from {list(expected)}')
            if spec[0] != expected[name]:
                raise ValueError(f'common_heads[{name!r}]: expected '
                                 f'{expected[name]} channels, got {spec[0]}')
        required = [n for n, _ in REG_HEADS if n != 'vel']
        missing = [n for n in required if n not in common_heads]
        if missing:
            raise KeyError(f'common_heads: missing heads {missing}')
        return [n for n, _ in REG_HEADS if n in common_heads]

    def _check_cfgs(self) -> None:
        num_tasks = len(self.num_classes)
        nms_type = self.test_cfg['nms_type']
        if nms_type not in NMS_TYPES:
            raise ValueError(f'test_cfg.nms_type must be one of {NMS_TYPES}, '
                             f'got {nms_type!r}')
        key = {'circle': 'min_radius', 'size_aware_circle': 'thresh_scale'}.get(
            nms_type)
        if key is not None:
            vals = self.test_cfg[key]
            if vals is None or len(vals) != num_tasks:
                raise ValueError(f'test_cfg.{key}: expected one value per task '
                                 f'({num_tasks}) for nms_type {nms_type!r}, '
                                 f'got {vals}')

    # ---------------------------------------------------------------- forward
    def forward(self, feats: Union[Tensor, Sequence[Tensor]]
                ) -> List[Dict[str, Tensor]]:
        """Dense predictions.

        Args:
            feats: the BEV feature (B, C, Y, X), or a list holding only it
                (the output of a neck).

        Returns:
            Per task ``{'reg': (B, 2, Y, X), 'height': (B, 1, Y, X),
            'dim': (B, 3, Y, X), 'rot': (B, 2, Y, X) as (sin, cos),
            'vel': (B, 2, Y, X), 'heatmap': (B, num_class, Y, X) logits}``.
        """
        if isinstance(feats, (list, tuple)):
            if len(feats) != 1:
                raise ValueError('CenterHead.forward: expected one BEV feature '
                                 f'map, got a list of {len(feats)}')
            feats = feats[0]
        if feats.ndim != 4:
            raise ValueError('CenterHead.forward: expected (B, C, Y, X), got '
                             f'{tuple(feats.shape)}')
        x = self.shared_conv(feats)
        return [head(x) for head in self.task_heads]

    # ---------------------------------------------------------------- targets
    def get_targets_single(self, gt: InstanceData
                           ) -> Tuple[List[Tensor], ...]:
        """Training targets of one sample.

        Args:
            gt: ``bboxes_3d`` (M, >=7 or 9) in the BEV frame, ``labels_3d``
                (M,) global class indices (negative = ignore).

        Returns:
            Per task lists: heatmaps (C_t, Y, X), anno_boxes (max_objs, code),
            inds (max_objs,) int64 flat cell ``iy * X + ix``, masks
            (max_objs,) bool (which slots hold an encoded box).
        """
        boxes, labels = gt.bboxes_3d, gt.labels_3d
        device = self._task_of_class.device
        boxes = torch.as_tensor(boxes, dtype=torch.float32, device=device)
        labels = torch.as_tensor(labels, dtype=torch.long, device=device)
        if boxes.numel() == 0:                  # accept (0,) for "no boxes"
            boxes = boxes.reshape(0, self.bbox_coder.code_size)
            labels = labels.reshape(0)
        if boxes.ndim != 2 or boxes.shape[0] != labels.shape[0]:
            raise ValueError('gt_instances_3d: bboxes_3d must be (M, D) and '
                             f'labels_3d (M,), got {tuple(boxes.shape)} and '
                             f'{tuple(labels.shape)}')
        if labels.numel() and int(labels.max()) >= len(self.class_names):
            raise ValueError(f'gt_instances_3d.labels_3d: label {int(labels.max())}'
                             f' >= number of classes {len(self.class_names)}')
        cfg = self.train_cfg
        max_objs = cfg['max_objs']
        coder = self.bbox_coder
        size_x, size_y = coder.grid_size
        cell_x, cell_y = coder.cell_size
        code_len = len(cfg['code_weights'])
        known = labels >= 0
        task = torch.full_like(labels, -1)
        task[known] = self._task_of_class[labels[known]]
        heatmaps, anno_boxes, inds, masks = [], [], [], []
        for t, num_cls in enumerate(self.num_classes):
            sel = task == t
            t_boxes = boxes[sel][:max_objs]
            t_labels = self._local_of_class[labels[sel][:max_objs]]
            heatmap = boxes.new_zeros((num_cls, size_y, size_x))
            anno = boxes.new_zeros((max_objs, code_len))
            ind = labels.new_zeros(max_objs)
            mask = torch.zeros(max_objs, dtype=torch.bool, device=device)
            num = t_boxes.shape[0]
            if num:
                cells, inside, codes = coder.encode(t_boxes)
                valid = inside & (t_boxes[:, 3:6] > 0).all(1)
                radius = gaussian_radius(t_boxes[:, 4] / cell_y,
                                         t_boxes[:, 3] / cell_x,
                                         cfg['gaussian_overlap'],
                                         cfg['radius_mode']).to(device)
                radius = torch.clamp(radius.floor().long(), min=cfg['min_radius'])
                draw_gaussian_heatmaps(heatmap, cells[valid], radius[valid],
                                       t_labels[valid])
                slot = torch.nonzero(valid).squeeze(1)
                anno[slot] = codes[valid]
                ind[slot] = cells[valid, 1] * size_x + cells[valid, 0]
                mask[slot] = True
            heatmaps.append(heatmap)
            anno_boxes.append(anno)
            inds.append(ind)
            masks.append(mask)
        return heatmaps, anno_boxes, inds, masks

    def get_targets(self, batch_gt_instances_3d: Sequence[InstanceData]
                    ) -> Tuple[List[Tensor], ...]:
        """Batched :meth:`get_targets_single`: per task heatmaps
        (B, C_t, Y, X), anno_boxes (B, max_objs, code), inds (B, max_objs),
        masks (B, max_objs)."""
        per_sample = [self.get_targets_single(gt) for gt in batch_gt_instances_3d]
        return tuple([torch.stack([s[k][t] for s in per_sample])
                      for t in range(len(self.num_classes))]
                     for k in range(4))

    # ------------------------------------------------------------------ losses
    def loss(self, feats: Union[Tensor, Sequence[Tensor]],
             batch_gt_instances_3d: Sequence[InstanceData]) -> Dict[str, Tensor]:
        """Forward and losses; see :meth:`loss_by_feat`."""
        return self.loss_by_feat(self(feats), batch_gt_instances_3d)

    def loss_by_feat(self, preds: Sequence[Dict[str, Tensor]],
                     batch_gt_instances_3d: Sequence[InstanceData]
                     ) -> Dict[str, Tensor]:
        """Losses of :meth:`forward`'s output.

        Returns:
            ``{'task{t}.loss_heatmap': scalar, 'task{t}.loss_bbox': scalar}``.
        """
        if len(preds) != len(self.num_classes):
            raise ValueError(f'preds: expected {len(self.num_classes)} task '
                             f'dicts, got {len(preds)}')
        batch = preds[0]['heatmap'].shape[0]
        if len(batch_gt_instances_3d) != batch:
            raise ValueError(f'batch_gt_instances_3d: {len(batch_gt_instances_3d)}'
                             f' samples for a batch of {batch}')
        heatmaps, anno_boxes, inds, masks = self.get_targets(batch_gt_instances_3d)
        code_weights = heatmaps[0].new_tensor(self.train_cfg['code_weights'])
        losses = {}
        for t, pred in enumerate(preds):
            # Losses in float32 even under autocast (focal-loss logs).
            hm = clip_sigmoid(pred['heatmap'].float())
            num_pos = self._mean_over_ranks(heatmaps[t].eq(1).sum().float())
            losses[f'task{t}.loss_heatmap'] = self.loss_cls(
                hm, heatmaps[t], avg_factor=max(num_pos, 1.0))

            box_map = torch.cat([pred[k].float() for k in self.reg_keys], 1)
            box_map = box_map.reshape(batch, box_map.shape[1], -1)
            idx = inds[t][:, None, :].expand(-1, box_map.shape[1], -1)
            box_pred = box_map.gather(2, idx).transpose(1, 2)   # (B, max_objs, code)
            target = anno_boxes[t]
            # Unknown velocities (NaN in the infos) get zero weight.
            finite = torch.isfinite(target)
            weight = (masks[t][..., None] & finite).float() * code_weights
            num = self._mean_over_ranks(masks[t].sum().float())
            losses[f'task{t}.loss_bbox'] = self.loss_bbox(
                box_pred, torch.where(finite, target, torch.zeros_like(target)),
                weight, avg_factor=max(num, 1e-4))
        return losses

    @staticmethod
    def _mean_over_ranks(value: Tensor) -> float:
        value = value.detach().clone()
        dist.all_reduce(value, op='mean')
        return float(value)

    # -------------------------------------------------------------- inference
    def predict(self, feats: Union[Tensor, Sequence[Tensor]],
                batch_input_metas: Sequence[dict]) -> List[InstanceData]:
        """Forward and decoding; see :meth:`predict_by_feat`."""
        return self.predict_by_feat(self(feats), batch_input_metas)

    def predict_by_feat(self, preds: Sequence[Dict[str, Tensor]],
                        batch_input_metas: Sequence[dict]) -> List[InstanceData]:
        """Decode, NMS per task, merge tasks.

        Returns:
            Per sample ``InstanceData(bboxes_3d=(K, 9) (x, y, z, l, w, h, yaw,
            vx, vy) in the BEV frame, scores_3d=(K,), labels_3d=(K,) int64
            index into class_names)``.
        """
        batch = preds[0]['heatmap'].shape[0]
        if len(batch_input_metas) != batch:
            raise ValueError(f'batch_input_metas: {len(batch_input_metas)} metas'
                             f' for a batch of {batch}')
        per_sample: List[List[Tuple[Tensor, Tensor, Tensor]]] = [
            [] for _ in range(batch)]
        for t, pred in enumerate(preds):
            pred = {k: v.float() for k, v in pred.items()}
            decoded = self.bbox_coder.decode(
                pred['heatmap'].sigmoid(), pred['reg'], pred['height'],
                pred['dim'], pred['rot'], pred.get('vel'))
            global_labels = torch.as_tensor(self._task_global_labels[t],
                                            device=pred['heatmap'].device)
            for b, det in enumerate(decoded):
                keep = self._nms(t, det['bboxes'], det['scores'])
                per_sample[b].append((det['bboxes'][keep], det['scores'][keep],
                                      global_labels[det['labels'][keep]]))
        results = []
        for dets in per_sample:
            res = InstanceData()
            res.bboxes_3d = torch.cat([d[0] for d in dets])
            res.scores_3d = torch.cat([d[1] for d in dets])
            res.labels_3d = torch.cat([d[2] for d in dets])
            results.append(res)
        return results

    def _nms(self, task: int, boxes: Tensor, scores: Tensor) -> Tensor:
        cfg = self.test_cfg
        post = cfg['post_max_size']
        if cfg['nms_type'] == 'circle':
            return circle_nms(boxes[:, :2], scores,
                              math.sqrt(cfg['min_radius'][task]), post)
        if cfg['nms_type'] == 'size_aware_circle':
            return size_aware_circle_nms(boxes, scores,
                                         cfg['thresh_scale'][task], post)
        order = torch.argsort(scores, descending=True)
        return order if post is None else order[:post]
