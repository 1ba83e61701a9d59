"""``iabev test --out RESULTS.pkl``: the predictions, for offline use.

As mmdet3d's ``--out`` (mmengine's ``DumpResults``), a pickle, but of plain
numpy per sample rather than whole data samples (no tensors, no classes of
ours needed to read it back), written atomically.
"""
from __future__ import annotations

import pickle
from typing import Dict, List, Sequence

from mmengine.evaluator import BaseMetric

from iabev_plugin.registry import METRICS
from iabev_plugin.utils.io import atomic_write

SUFFIXES = ('.pkl', '.pickle')


@METRICS.register_module()
class DumpDetResults(BaseMetric):
    """Write every test sample's predictions to ``out_file_path``.

    One dict per sample, in dataset order: ``sample_idx``, ``token`` (when
    the sample has them), ``bboxes_3d`` (K, 9) float32 ``(x, y, z, l, w, h,
    yaw, vx, vy)`` in the sample's BEV (LiDAR) frame, ``scores_3d`` (K,)
    float32, ``labels_3d`` (K,) int64.  Computes no metric.

    Raises:
        ValueError: ``out_file_path`` is not a ``.pkl`` / ``.pickle`` file.
    """

    def __init__(self, out_file_path: str, collect_device: str = 'cpu',
                 prefix=None) -> None:
        super().__init__(collect_device=collect_device, prefix=prefix)
        if not str(out_file_path).endswith(SUFFIXES):
            raise ValueError(f'--out / out_file_path: expected a {SUFFIXES} '
                             f'file, got {out_file_path!r}')
        self.out_file_path = str(out_file_path)

    def process(self, data_batch, data_samples: Sequence) -> None:
        for sample in data_samples:
            pred = sample['pred_instances_3d'] if isinstance(sample, dict) \
                else sample.pred_instances_3d
            meta = sample.get('metainfo', sample) if isinstance(sample, dict) \
                else sample.metainfo
            record = {k: meta[k] for k in ('sample_idx', 'token')
                      if k in meta}
            record.update(
                bboxes_3d=pred['bboxes_3d'].detach().float().cpu().numpy(),
                scores_3d=pred['scores_3d'].detach().float().cpu().numpy(),
                labels_3d=pred['labels_3d'].detach().long().cpu().numpy())
            self.results.append(record)

    def compute_metrics(self, results: List[dict]) -> Dict[str, float]:
        with atomic_write(self.out_file_path, 'wb') as f:
            pickle.dump(results, f, protocol=pickle.HIGHEST_PROTOCOL)
        return {}
