"""IA-BEV's feature-encoder object parsing: 2D instances -> object pixel sets.

The paper ("Feature Encoder") parses foreground objects O = {(F_i, b_i)} with
an off-the-shelf instance segmentor and keeps *all* pixels of each object.
:class:`InstanceParser` maps the pipeline's 2D instances (masks at augmented
image resolution, ``data_sample.instances_2d``) onto a feature grid of stride
``s`` and returns an :class:`~.object_pixels.ObjectPixels`.

Rules, in order:

1. Instances of the requested frame with ``score >= score_thr`` and both box
   sides ``>= min_size`` augmented pixels are kept; per image at most
   ``max_objects``, the highest scores first.  Objects are ordered by image,
   then by decreasing score (ties: input order).
2. Every mask is reduced to the grid by reshape-sums:
   cell coverage = fraction of the cell's ``s x s`` pixels inside the mask.
   A cell with coverage ``>= mask_threshold`` is a candidate of the object.
   With ``keep_best_cell`` an object with no such cell but a non-empty mask
   keeps its best-covered cell (the first in row-major order on ties), so
   objects smaller than a cell are not lost.
3. A cell claimed by several objects goes to one of them, chosen by scatter
   ops over the flat candidate list:

   * ``overlap='box_bottom'`` (default): the object whose box bottom ``y2``
     is lower in the image, the nearer one on a flat road (its ground contact
     is lower);
   * ``overlap='score'``: the highest score.

   Ties go to the earlier object (higher score).  Objects left without a cell
   are dropped, so every object has at least one pixel.

The parser reads only the inputs (the 2D instances), never the ground truth:
the same rule runs in training and at inference, and predictions cannot
depend on GT boxes (``tests/models/detectors/test_iabev.py``).  ``gt_index``
(the instance's matched GT box, if the pipeline knows it) is passed through
to :class:`ObjectPixels` for training-time analysis only.
"""
from __future__ import annotations

from typing import Dict, List, Optional, Sequence, Tuple, Union

import torch
from mmengine.model import BaseModule

from iabev_plugin.registry import MODELS
from iabev_plugin.structures.classes import (NUSCENES_CLASSES, SPM_GROUPS,
                                             class_to_group)
from iabev_plugin.structures.object_pixels import ObjectPixels

DEFAULT_STRIDE = 16
# boxes thinner than this many augmented pixels are segmentation noise at any
# feature stride we use
DEFAULT_MIN_SIZE = 4.0
DEFAULT_MAX_OBJECTS = 100
OVERLAP_MODES = ('box_bottom', 'score')
_REQUIRED_FIELDS = ('boxes', 'labels', 'scores', 'masks', 'frame_index',
                    'img_index')
_NUM_FRAMES = 2


def _device_of(data_samples: Sequence) -> torch.device:
    """Device of the first sample's masks (else its depth map, else CPU)."""
    for sample in data_samples:
        if hasattr(sample, 'instances_2d') and \
                'masks' in sample.instances_2d:
            return sample.instances_2d.masks.device
    for sample in data_samples:
        if hasattr(sample, 'gt_depth'):
            return sample.gt_depth.device
    return torch.device('cpu')


def _cell_counts(masks: torch.Tensor, s: int) -> torch.Tensor:
    """Mask pixels per ``s x s`` cell, no float copy: (K, H, W) bool ->
    (K, h * w) int32, ``h, w = H / s, W / s``.

    Two contiguous reductions (the ``s`` rows of a cell row, then the ``s``
    columns of each cell) instead of one reduction over two strided dims
    (~4x faster on CPU)."""
    k, img_h, img_w = masks.shape
    h, w = img_h // s, img_w // s
    if masks.dtype not in (torch.bool, torch.uint8):
        return masks.view(k, h, s, w, s).sum(
            dim=(2, 4), dtype=torch.int32).view(k, h * w)
    rows = masks.view(torch.uint8).view(k * h, s, img_w).sum(
        1, dtype=torch.uint8 if s < 256 else torch.int32)
    return rows.view(k * h * w, s).sum(-1, dtype=torch.int32).view(k, h * w)


@MODELS.register_module()
class InstanceParser(BaseModule):
    """2D instances of one frame -> :class:`ObjectPixels` at ``stride``.

    Args:
        stride: feature stride ``s`` (the image size must be a multiple).
        groups: SPM groups, tuples of class names (the paper's six).
        classes: class names that ``instances_2d.labels`` index.
        score_thr: instances below this score are ignored.
        min_size: minimum box height and width in augmented pixels.
        mask_threshold: fraction of a cell's ``s x s`` pixels the mask must
            cover for the cell to be an object pixel, in (0, 1].
        keep_best_cell: keep the best-covered cell of an object whose mask
            reaches ``mask_threshold`` nowhere.
        overlap: ``'box_bottom'`` or ``'score'`` (module docstring).
        max_objects: at most this many objects per image (highest scores);
            ``None`` for no limit.
        init_cfg: mmengine init config (the module has no weights).

    ``forward(data_samples, frame, num_cams, img_hw) -> ObjectPixels`` for the
    ``B * num_cams`` images of ``frame`` (0 = T, 1 = T-1), image index
    ``b * num_cams + n``, on the device of the masks.
    """

    def __init__(self,
                 stride: int = DEFAULT_STRIDE,
                 groups: Sequence[Sequence[str]] = SPM_GROUPS,
                 classes: Sequence[str] = NUSCENES_CLASSES,
                 score_thr: float = 0.3,
                 min_size: float = DEFAULT_MIN_SIZE,
                 mask_threshold: float = 0.5,
                 keep_best_cell: bool = True,
                 overlap: str = 'box_bottom',
                 max_objects: Optional[int] = DEFAULT_MAX_OBJECTS,
                 init_cfg: Optional[Union[dict, List[dict]]] = None) -> None:
        super().__init__(init_cfg=init_cfg)
        if int(stride) <= 0:
            raise ValueError(f'InstanceParser.stride: expected > 0, got {stride}')
        if not 0.0 < float(mask_threshold) <= 1.0:
            raise ValueError(f'InstanceParser.mask_threshold: expected a '
                             f'fraction in (0, 1], got {mask_threshold}')
        if overlap not in OVERLAP_MODES:
            raise ValueError(f'InstanceParser.overlap: expected one of '
                             f'{OVERLAP_MODES}, got {overlap!r}')
        if max_objects is not None and int(max_objects) <= 0:
            raise ValueError(f'InstanceParser.max_objects: expected > 0 or '
                             f'None, got {max_objects}')
        self.stride = int(stride)
        self.classes = tuple(classes)
        self.groups = tuple(tuple(g) for g in groups)
        self.num_groups = len(self.groups)
        self.score_thr = float(score_thr)
        self.min_size = float(min_size)
        self.mask_threshold = float(mask_threshold)
        self.keep_best_cell = bool(keep_best_cell)
        self.overlap = overlap
        self.max_objects = None if max_objects is None else int(max_objects)
        self.register_buffer(
            'class_group', torch.tensor(class_to_group(self.groups,
                                                       self.classes),
                                        dtype=torch.int64), persistent=False)

    # ------------------------------------------------------------- gathering
    def _gather(self, data_samples: Sequence, frame: int, num_cams: int,
                img_hw: Tuple[int, int], device: torch.device
                ) -> Optional[Dict[str, torch.Tensor]]:
        """Kept instances of ``frame`` of the whole batch, concatenated
        (their masks as (K, h * w) cell counts, ``count``)."""
        parts = []
        for b, sample in enumerate(data_samples):
            if not hasattr(sample, 'instances_2d'):
                continue
            inst = sample.instances_2d
            for key in _REQUIRED_FIELDS:
                if key not in inst:
                    raise KeyError(f'data_samples[{b}].instances_2d has no '
                                   f'{key!r}; expected {_REQUIRED_FIELDS}')
            masks = inst.masks
            if masks.dim() != 3 or tuple(masks.shape[1:]) != tuple(img_hw):
                raise ValueError(
                    f'data_samples[{b}].instances_2d.masks: expected (K, '
                    f'{img_hw[0]}, {img_hw[1]}), got {tuple(masks.shape)}')
            boxes = inst.boxes.to(device, torch.float32)
            side = torch.minimum(boxes[:, 2] - boxes[:, 0],
                                 boxes[:, 3] - boxes[:, 1])
            keep = ((inst.frame_index.to(device) == frame)
                    & (inst.scores.to(device) >= self.score_thr)
                    & (side >= self.min_size))
            idx = keep.nonzero(as_tuple=True)[0]
            if not len(idx):
                continue
            img = inst.img_index.to(device)[idx]
            gt = inst.gt_index.to(device)[idx] if 'gt_index' in inst else \
                torch.full_like(img, -1)
            # cell coverage right away: the objects are reordered and
            # filtered below, and (K, h * w) counts are cheaper to move than
            # (K, H, W) masks
            parts.append(dict(
                count=_cell_counts(masks.to(device).index_select(0, idx),
                                   self.stride), box=boxes[idx],
                label=inst.labels.to(device)[idx].long(),
                score=inst.scores.to(device, torch.float32)[idx],
                image=b * num_cams + img.long(), camera=img.long(),
                gt_index=gt.long()))
        if not parts:
            return None
        out = {k: torch.cat([p[k] for p in parts]) for k in parts[0]}
        cam, label = out.pop('camera'), out['label']
        if int(cam.min()) < 0 or int(cam.max()) >= num_cams:
            raise ValueError(f'instances_2d.img_index: expected cameras in '
                             f'[0, {num_cams}), got {cam.unique().tolist()}')
        if int(label.min()) < 0 or int(label.max()) >= len(self.classes):
            raise ValueError(f'instances_2d.labels: expected class indices in '
                             f'[0, {len(self.classes)}), got '
                             f'{label.unique().tolist()}')
        return out

    def _order_and_limit(self, obj: Dict[str, torch.Tensor],
                         num_images: int) -> Dict[str, torch.Tensor]:
        """Sort by (image, -score) and keep ``max_objects`` per image."""
        order = torch.argsort(-obj['score'], stable=True)
        order = order[torch.argsort(obj['image'][order], stable=True)]
        obj = {k: v[order] for k, v in obj.items()}
        if self.max_objects is not None:
            counts = torch.bincount(obj['image'], minlength=num_images)
            starts = torch.cumsum(counts, 0) - counts
            rank = torch.arange(len(order), device=order.device) - \
                starts[obj['image']]
            keep = rank < self.max_objects
            obj = {k: v[keep] for k, v in obj.items()}
        return obj

    def _overlap_key(self, obj: Dict[str, torch.Tensor]) -> torch.Tensor:
        """(K,) float key, larger wins a contested cell."""
        if self.overlap == 'score':
            return obj['score']
        return obj['box'][:, 3]

    # ---------------------------------------------------------------- forward
    def forward(self, data_samples: Sequence, frame: int, num_cams: int,
                img_hw: Tuple[int, int]) -> ObjectPixels:
        """Object pixel sets of frame ``frame`` of the batch.

        Args:
            data_samples: B :class:`~iabev_plugin.structures.Det3DDataSample`;
                a sample without ``instances_2d`` has no objects.
            frame: 0 = T, 1 = T-1.
            num_cams: N cameras per sample.
            img_hw: ``(H, W)`` of the augmented images (of the masks).

        Returns:
            :class:`ObjectPixels` with ``num_images = B * N`` and
            ``feat_hw = (H / stride, W / stride)``.
        """
        if frame not in range(_NUM_FRAMES):
            raise ValueError(f'InstanceParser: frame must be 0 (T) or 1 '
                             f'(T-1), got {frame}')
        img_h, img_w = (int(v) for v in img_hw)
        s = self.stride
        if img_h % s or img_w % s:
            raise ValueError(f'InstanceParser: image size {img_h}x{img_w} is '
                             f'not a multiple of the stride {s}')
        h, w = img_h // s, img_w // s
        num_images = len(data_samples) * int(num_cams)
        device = _device_of(data_samples)
        obj = self._gather(data_samples, frame, int(num_cams), (img_h, img_w),
                           device)
        if obj is None:
            return ObjectPixels.empty(num_images, (h, w), s, device)
        obj = self._order_and_limit(obj, num_images)
        num_obj = len(obj['image'])
        if not num_obj:
            return ObjectPixels.empty(num_images, (h, w), s, device)

        count = obj.pop('count')
        cand = count >= self.mask_threshold * s * s
        if self.keep_best_cell:
            best = count.argmax(dim=1, keepdim=True)
            lost = ~cand.any(dim=1, keepdim=True) & \
                (count.gather(1, best) > 0)
            cand.scatter_(1, best, lost | cand.gather(1, best))

        # contested cells: the largest key wins, then the lowest object index
        k, cell = cand.nonzero(as_tuple=True)
        pix = obj['image'][k] * (h * w) + cell
        key = self._overlap_key(obj)[k]
        num_cells = num_images * h * w
        top_key = torch.full((num_cells,), -float('inf'), device=device)
        top_key.scatter_reduce_(0, pix, key, reduce='amax')
        top = key == top_key[pix]
        first = torch.full((num_cells,), num_obj, dtype=torch.int64,
                           device=device)
        first.scatter_reduce_(0, pix[top], k[top], reduce='amin')
        win = top & (k == first[pix])
        pix, k = pix[win], k[win]
        order = torch.argsort(pix)
        pix, k = pix[order], k[order]

        # drop objects that kept no cell, renumber the rest
        present = torch.bincount(k, minlength=num_obj) > 0
        new_id = torch.cumsum(present.long(), 0) - 1
        obj = {key_: v[present] for key_, v in obj.items()}
        box = obj['box']
        box_hw = torch.stack([(box[:, 3] - box[:, 1]) / img_h,
                              (box[:, 2] - box[:, 0]) / img_w], dim=1)
        return ObjectPixels(
            num_images=num_images, feat_hw=(h, w), stride=s,
            pixel_index=pix, object_id=new_id[k], image_index=obj['image'],
            label=obj['label'],
            group=self.class_group.to(device)[obj['label']],
            box_hw=box_hw, box=box, score=obj['score'],
            gt_index=obj['gt_index'])

    def extra_repr(self) -> str:
        return (f'stride={self.stride}, num_groups={self.num_groups}, '
                f'score_thr={self.score_thr}, min_size={self.min_size}, '
                f'mask_threshold={self.mask_threshold}, keep_best_cell='
                f'{self.keep_best_cell}, overlap={self.overlap!r}, '
                f'max_objects={self.max_objects}')
