"""Pictures of val / test samples through the runner's visualizer.

mmdet3d's ``Det3DVisualizationHook`` convention: ``draw=False`` by default;
``iabev test --show-dir DIR`` turns it on for the test loop, writing every
test sample's pictures (:class:`~iabev_plugin.visualization.
BEVDetLocalVisualizer`) to ``DIR``; in the val loop it sends every
``interval``-th sample to the visualizer's backends.
"""
from __future__ import annotations

import os.path as osp
from pathlib import Path
from typing import Optional, Sequence

from mmengine.hooks import Hook
from mmengine.visualization import Visualizer

from iabev_plugin.registry import HOOKS


@HOOKS.register_module()
class BEVVisualizationHook(Hook):
    """Draw predictions (and GT) of val / test samples.

    Args:
        draw: off by default (drawing costs time).
        interval: every ``interval``-th val iteration is drawn.
        score_thr: predictions below it are not drawn.
        test_out_dir: folder for the test pictures (created); required when
            ``draw`` and the test loop runs.
        max_pictures: at most this many test samples drawn (None: all).
    """
    priority = 'NORMAL'

    def __init__(self, draw: bool = False, interval: int = 50,
                 score_thr: float = 0.3, test_out_dir: Optional[str] = None,
                 max_pictures: Optional[int] = None) -> None:
        if interval < 1:
            raise ValueError(f'interval: expected >= 1, got {interval}')
        if not 0.0 <= score_thr <= 1.0:
            raise ValueError(f'score_thr: expected a score in [0, 1], got '
                             f'{score_thr}')
        self.draw = draw
        self.interval = interval
        self.score_thr = score_thr
        self.test_out_dir = test_out_dir
        self.max_pictures = max_pictures
        self._drawn = 0

    @staticmethod
    def _visualizer():
        from iabev_plugin.visualization import BEVDetLocalVisualizer
        visualizer = Visualizer.get_current_instance()
        if not isinstance(visualizer, BEVDetLocalVisualizer):
            raise TypeError(
                f'BEVVisualizationHook: the runner\'s visualizer is '
                f'{type(visualizer).__name__}; set visualizer=dict('
                f'type=\'iabev.BEVDetLocalVisualizer\', vis_backends=[dict('
                f'type=\'mmengine.LocalVisBackend\')]) in the config')
        return visualizer

    @staticmethod
    def _bev_range(runner) -> Optional[Sequence[float]]:
        bev = runner.cfg.get('model', {}).get('view_transformer', {}) \
            .get('bev')
        if not bev:
            return None
        return (bev['x'][0], bev['y'][0], bev['x'][1], bev['y'][1])

    @staticmethod
    def _key_frame_images(data_batch, b: int):
        imgs = data_batch['inputs']['imgs'][b]
        return imgs[0] if imgs.dim() == 5 else imgs   # (T, N, 3, H, W)

    @staticmethod
    def _stem(sample, index: int) -> str:
        meta = sample.metainfo
        for key in ('sample_idx', 'token'):
            if meta.get(key) is not None:
                return f'{key}_{meta[key]}'
        return f'sample_{index:06d}'

    def before_test(self, runner) -> None:
        if not self.draw:
            return
        if not self.test_out_dir:
            raise ValueError('BEVVisualizationHook: draw=True in the test '
                             'loop needs test_out_dir (iabev test --show-dir)')
        Path(self.test_out_dir).mkdir(parents=True, exist_ok=True)
        self._drawn = 0

    def after_val_iter(self, runner, batch_idx: int, data_batch=None,
                       outputs=None) -> None:
        if not self.draw or not outputs or \
                not self.every_n_inner_iters(batch_idx, self.interval):
            return
        self._visualizer().add_datasample(
            f'val_{self._stem(outputs[0], batch_idx)}',
            self._key_frame_images(data_batch, 0), outputs[0],
            pred_score_thr=self.score_thr, step=runner.iter,
            bev_range=self._bev_range(runner))

    def after_test_iter(self, runner, batch_idx: int, data_batch=None,
                        outputs=None) -> None:
        if not self.draw or not outputs:
            return
        visualizer = self._visualizer()
        for b, sample in enumerate(outputs):
            if self.max_pictures is not None and \
                    self._drawn >= self.max_pictures:
                return
            stem = self._stem(sample, batch_idx * len(outputs) + b)
            visualizer.add_datasample(
                stem, self._key_frame_images(data_batch, b), sample,
                out_file=osp.join(self.test_out_dir, f'{stem}.png'),
                pred_score_thr=self.score_thr,
                bev_range=self._bev_range(runner))
            self._drawn += 1
