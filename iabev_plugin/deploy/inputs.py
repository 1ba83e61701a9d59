"""What runs around the exported graph: its inputs from a dataset batch and
the post-processing of its outputs into ``predict``'s boxes.

* :func:`graph_inputs`: an mmengine-collated batch (``pseudo_collate`` of
  dataset items) -> the graph's input tensors (docs of
  :mod:`iabev_plugin.deploy.graph`).
* :func:`instance_inputs`: the model's own :class:`InstanceParser` on the
  samples' ``instances_2d`` -> ``object_map`` / ``object_labels`` /
  ``object_boxes``.  The parser (masks -> depth-grid cells, overlap
  resolution) is pre-processing outside the graph; the graph rebuilds the
  parser's :class:`ObjectPixels` from the map exactly.
* :func:`postprocess`: ``det_*`` outputs -> per-sample ``InstanceData``
  exactly as ``CenterHead.predict_by_feat`` + ``BEVDepth.predict`` make
  them (per task: valid candidates, circle NMS, ``post_max_size``; then
  ``inv(bda)``).
"""
from __future__ import annotations

from typing import Dict, List, Mapping, Sequence, Tuple

import torch
from mmengine.structures import InstanceData
from torch import Tensor

from iabev_plugin.structures import transform_boxes

__all__ = ['graph_inputs', 'instance_inputs', 'postprocess']


def instance_inputs(model, data_samples: Sequence, num_cams: int,
                    img_hw: Tuple[int, int]) -> Dict[str, Tensor]:
    """The IA-BEV graph's object inputs for a batch.

    Args:
        model: the IABEV model (its ``instance_parser`` is used).
        data_samples: the B samples (with ``instances_2d``).
        num_cams: N.
        img_hw: augmented image size (H, W).

    Returns:
        ``object_map`` (B, F, N, h, w) int64 (object index, -1 background),
        ``object_labels`` (O,) int64 and ``object_boxes`` (O, 4) float32,
        the objects of all frames and samples concatenated (frame 0 first).
    """
    parser = model.instance_parser
    batch = len(data_samples)
    maps: List[Tensor] = []
    labels: List[Tensor] = []
    boxes: List[Tensor] = []
    offset = 0
    for frame in range(model.num_frames):
        objects = parser(data_samples, frame, num_cams, img_hw)
        dense = objects.dense_object_map()                   # (B*N, h, w)
        dense = torch.where(dense >= 0, dense + offset, dense)
        maps.append(dense.view(batch, num_cams, *objects.feat_hw))
        labels.append(objects.label)
        boxes.append(objects.box)
        offset += objects.num_objects
    return dict(object_map=torch.stack(maps, 1),
                object_labels=torch.cat(labels).long(),
                object_boxes=torch.cat(boxes).float())


def graph_inputs(model, batch: Mapping, input_names: Sequence[str]
                 ) -> Tuple[Dict[str, Tensor], dict]:
    """Graph inputs of a collated batch.

    Args:
        model: the BEVDepth / IABEV model.
        batch: ``pseudo_collate([dataset[i], ...])`` (``inputs['imgs']`` a
            list of (F, N, 3, H, W) uint8, ``data_samples``).
        input_names: ``ExportableDetector.input_names()``.

    Returns:
        (inputs by name, the data preprocessor's output for the same batch,
        which the eager model takes).
    """
    imgs = batch['inputs']['imgs']
    imgs = torch.stack(list(imgs)) if isinstance(imgs, (list, tuple)) \
        else imgs
    if imgs.dtype != torch.uint8:
        raise ValueError(f"inputs['imgs']: expected uint8 images as "
                         f'PackTemporalInputs packs them, got {imgs.dtype}')
    data = model.data_preprocessor(batch, False)
    geometry = data['inputs']['geometry']
    num_frames = model.num_frames
    out = dict(imgs=imgs[:, :num_frames].contiguous())
    for key in ('cam2img', 'img_aug', 'cam2lidar'):
        out[key] = geometry[key][:, :num_frames].float().contiguous()
    out['bda'] = geometry['bda'].float()
    if 'prev2cur' in input_names:
        out['prev2cur'] = geometry['prev2cur'].float()
    if 'cur2prev_cam' in input_names:
        out['cur2prev_cam'] = geometry['cur2prev_cam'].float()
    if 'object_map' in input_names:
        out.update(instance_inputs(model, data['data_samples'],
                                   imgs.shape[2], tuple(imgs.shape[-2:])))
    missing = [n for n in input_names if n not in out]
    if missing:
        raise KeyError(f'graph_inputs: no value for graph inputs {missing}')
    return {n: out[n] for n in input_names}, data


def postprocess(outputs: Mapping[str, Tensor], bbox_head, bda: Tensor,
                task_topk: Sequence[int]) -> List[InstanceData]:
    """``det_*`` graph outputs -> ``predict``'s ``pred_instances_3d``.

    Args:
        outputs: at least ``det_boxes`` (B, K, 9), ``det_scores``,
            ``det_labels``, ``det_valid`` (B, K) (torch or numpy).
        bbox_head: the model's ``CenterHead`` (its NMS settings).
        bda: (B, 4, 4) BEV augmentation of the batch.
        task_topk: K of every task (``ExportableDetector.task_topk``).

    Returns:
        Per sample ``InstanceData(bboxes_3d (M, 9) in the un-augmented
        LiDAR(T) frame, scores_3d (M,), labels_3d (M,))``.
    """
    det = {k: torch.as_tensor(outputs[k]) for k in
           ('det_boxes', 'det_scores', 'det_labels', 'det_valid')}
    if det['det_boxes'].shape[1] != sum(task_topk):
        raise ValueError(f"postprocess: det_boxes has "
                         f"{det['det_boxes'].shape[1]} candidates, the "
                         f'tasks {sum(task_topk)}')
    bda = torch.as_tensor(bda)
    results = []
    for b in range(det['det_boxes'].shape[0]):
        parts = []
        start = 0
        for t, k in enumerate(task_topk):
            sl = slice(start, start + k)
            start += k
            keep = det['det_valid'][b, sl].bool()
            boxes = det['det_boxes'][b, sl][keep].float()
            scores = det['det_scores'][b, sl][keep].float()
            labels = det['det_labels'][b, sl][keep].long()
            idx = bbox_head._nms(t, boxes, scores)
            parts.append((boxes[idx], scores[idx], labels[idx]))
        res = InstanceData()
        res.bboxes_3d = transform_boxes(torch.cat([p[0] for p in parts]),
                                        torch.linalg.inv(bda[b].float()))
        res.scores_3d = torch.cat([p[1] for p in parts])
        res.labels_3d = torch.cat([p[2] for p in parts])
        results.append(res)
    return results
