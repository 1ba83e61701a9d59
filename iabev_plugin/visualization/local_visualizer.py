"""mmengine ``Visualizer`` of a camera BEV detector: the demo's pictures.

``iabev test --show-dir DIR`` (through
:class:`iabev_plugin.engine.visualization_hook.BEVVisualizationHook`) and
``iabev demo`` draw the same two pictures per sample, from the same functions
of this package:

* ``<stem>_cameras_bev.png``: the six cameras (nuScenes mosaic) with GT boxes
  solid and predictions dashed, beside the bird's-eye view of both;
* ``<stem>_depth.png``: predicted vs LiDAR depth per camera (when the sample
  carries ``pred_depth`` and ``gt_depth``).
"""
from __future__ import annotations

from pathlib import Path
from typing import Dict, Optional, Sequence, Union

import numpy as np
from mmengine.visualization import Visualizer

from iabev_plugin.registry import VISUALIZERS
from iabev_plugin.structures.classes import NUSCENES_CLASSES
from .bev import draw_bev
from .common import save_image, stack_horizontal
from .depth import draw_depth_comparison
from .multiview import draw_multiview

# the demo's BEV picture resolution, metres per pixel
BEV_RESOLUTION = 0.2
DEFAULT_BEV_RANGE = (-51.2, -51.2, 51.2, 51.2)


@VISUALIZERS.register_module()
class BEVDetLocalVisualizer(Visualizer):
    """Cameras + BEV and depth pictures of one data sample.

    Args:
        name / vis_backends / save_dir: mmengine's ``Visualizer`` arguments.
        bev_range: ``(x_min, y_min, x_max, y_max)`` metres of the BEV picture
            (the hook passes the model's BEV grid).
        classes: class names of ``labels_3d``.
        channel_order: of the input images (our pipeline loads BGR).
    """

    def __init__(self, name: str = 'visualizer',
                 vis_backends: Optional[list] = None,
                 save_dir: Optional[str] = None,
                 bev_range: Sequence[float] = DEFAULT_BEV_RANGE,
                 classes: Sequence[str] = NUSCENES_CLASSES,
                 channel_order: str = 'bgr', **kwargs) -> None:
        super().__init__(name=name, vis_backends=vis_backends,
                         save_dir=save_dir, **kwargs)
        if len(bev_range) != 4:
            raise ValueError(f'bev_range: expected (x_min, y_min, x_max, '
                             f'y_max), got {bev_range}')
        self.bev_range = tuple(float(v) for v in bev_range)
        self.classes = list(classes)
        self.channel_order = channel_order

    def draw_sample(self, imgs, data_sample, score_thr: float = 0.3,
                    title: str = 'sample',
                    bev_range: Optional[Sequence[float]] = None
                    ) -> Dict[str, np.ndarray]:
        """The pictures of one sample, RGB ``(H, W, 3) uint8``.

        Args:
            imgs: (N, 3, H, W) key-frame images of the sample (augmented, as
                the model saw them).
            data_sample: a predicted sample: ``pred_instances_3d``
                (``bboxes_3d`` (K, 9) BEV frame, ``scores_3d``, ``labels_3d``),
                ``geometry`` (its camera matrices), optionally
                ``gt_instances_3d``, ``pred_depth`` / ``gt_depth`` (N, H, W).
            score_thr: predictions below it are not drawn.

        Returns:
            ``{'cameras_bev': ..., 'depth': ...}`` (``depth`` only with both
            depth maps).
        """
        if 'pred_instances_3d' not in data_sample:
            raise KeyError(f'{title}: the data sample has no '
                           f'pred_instances_3d to draw')
        pred = data_sample.pred_instances_3d
        keep = pred.scores_3d >= score_thr
        gt = data_sample.get('gt_instances_3d')
        gt_boxes = gt.bboxes_3d if gt is not None else None
        gt_labels = gt.labels_3d if gt is not None else None
        geometry = {k: data_sample.geometry[k]
                    for k in data_sample.geometry.keys()}
        # test-time bda is the identity: GT (augmented frame) and predictions
        # (un-augmented frame) share one frame, as in the demo
        views = draw_multiview(
            imgs, geometry, boxes_3d=gt_boxes, labels=gt_labels,
            pred_boxes_3d=pred.bboxes_3d[keep], pred_labels=pred.labels_3d[keep],
            pred_scores=pred.scores_3d[keep], classes=self.classes,
            channel_order=self.channel_order,
            title=f'{title}: GT solid, predictions dashed (score >= '
                  f'{score_thr})')
        bev = draw_bev(gt_boxes=gt_boxes, gt_labels=gt_labels,
                       pred_boxes=pred.bboxes_3d[keep],
                       pred_labels=pred.labels_3d[keep],
                       pred_scores=pred.scores_3d[keep], classes=self.classes,
                       bev_range=bev_range or self.bev_range,
                       resolution=BEV_RESOLUTION,
                       title='BEV: GT solid, predictions dashed')
        pictures = dict(cameras_bev=stack_horizontal([views, bev]))
        if 'pred_depth' in data_sample and 'gt_depth' in data_sample:
            pictures['depth'] = draw_depth_comparison(
                data_sample.pred_depth, data_sample.gt_depth, images=imgs,
                channel_order=self.channel_order,
                title=f'{title}: predicted vs LiDAR depth')
        return pictures

    def add_datasample(self, name: str, image, data_sample=None,
                       draw_gt: bool = True, draw_pred: bool = True,
                       show: bool = False, wait_time: float = 0,
                       out_file: Optional[Union[str, Path]] = None,
                       pred_score_thr: float = 0.3, step: int = 0,
                       bev_range: Optional[Sequence[float]] = None) -> list:
        """mmengine's ``add_datasample``: draw ``data_sample`` on ``image``
        ((N, 3, H, W) key-frame images) and write the pictures to
        ``<out_file stem>_<picture>.png`` (atomically), or, without
        ``out_file``, to the visualizer's backends under ``name``.

        Returns:
            The paths written (empty without ``out_file``).
        """
        if data_sample is None:
            raise ValueError(f'{name}: add_datasample needs a data_sample')
        if not draw_gt and 'gt_instances_3d' in data_sample:
            data_sample = data_sample.clone()
            del data_sample.gt_instances_3d
        pictures = self.draw_sample(image, data_sample, pred_score_thr, name,
                                    bev_range)
        written = []
        for key, img in pictures.items():
            if out_file is not None:
                out = Path(out_file)
                written.append(save_image(
                    out.with_name(f'{out.stem}_{key}.png'), img))
            else:
                self.add_image(f'{name}_{key}', img, step)
            if show:
                self.show(img, win_name=f'{name}_{key}', wait_time=wait_time)
        return written
