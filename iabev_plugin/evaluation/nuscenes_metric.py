"""``NuScenesDetectionMetric``: predictions -> official results JSON -> mAP/NDS.

Two backends score the same JSON:

* ``'numpy'`` (default): :mod:`.nuscenes_eval`, GT from the info file, no
  database needed, seconds for the full val split;
* ``'devkit'``: the nuscenes-devkit's own ``DetectionEval`` on ``data_root``
  (needs the database tables; ``eval_set`` must cover exactly the evaluated
  samples, as the devkit requires).
"""
from __future__ import annotations

import logging
import os
import tempfile
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence, Tuple

import numpy as np
import torch
from mmengine.evaluator import BaseMetric
from mmengine.logging import print_log

from iabev_plugin.registry import METRICS
from iabev_plugin.structures.classes import NUSCENES_CLASSES
from iabev_plugin.utils.validation import check_class_list
from .nuscenes_eval import (DetectionEvalConfig, DetectionResult,
                            evaluate_boxes,
                            format_summary_table, summary_to_flat)
from .nuscenes_format import (RESULTS_META, global_records,
                              global_to_arrays, infos_to_gt,
                              lidar_to_global_matrix, predictions_to_global,
                              summary_with_meta, write_json,
                              write_results_json)

BACKENDS = ('numpy', 'devkit')
RESULTS_FILE = 'results_nusc.json'
SUMMARY_FILE = 'metrics_summary.json'
DETAILS_FILE = 'metrics_details.json'


def _numpy(x: Any, name: str) -> np.ndarray:
    if isinstance(x, torch.Tensor):
        return x.detach().cpu().double().numpy()
    if hasattr(x, 'tensor'):            # an mmdet3d-style box structure
        return _numpy(x.tensor, name)
    if x is None:
        raise KeyError(f'pred_instances_3d lacks {name!r}')
    return np.asarray(x, np.float64)


def load_info_file(path: str) -> dict:
    """The project's info loader (validates the layout)."""
    from iabev_plugin.datasets.converters.infos import load_infos
    return load_infos(path)


def run_devkit_eval(result_path: str, data_root: str, version: str,
                    eval_set: str, output_dir: str) -> dict:
    """The devkit's ``DetectionEval`` (``detection_cvpr_2019``) on a results
    file; writes its own files into ``output_dir`` and returns its summary."""
    try:
        from nuscenes.eval.common.config import config_factory
        from nuscenes.eval.detection.evaluate import DetectionEval
    except ImportError as err:
        raise ImportError(
            "backend='devkit' needs nuscenes-devkit "
            '(pip install nuscenes-devkit)') from err
    from iabev_plugin.datasets.converters.nuscenes_converter import (
        load_nuscenes)
    if not os.path.isdir(os.path.join(data_root, version)):
        raise FileNotFoundError(
            f'{data_root}/{version}: no nuScenes database tables there '
            "(backend='devkit' reads the GT from the database)")
    nusc = load_nuscenes(data_root, version, verbose=False)
    try:
        evaluator = DetectionEval(
            nusc, config=config_factory('detection_cvpr_2019'),
            result_path=result_path, eval_set=eval_set,
            output_dir=output_dir, verbose=False)
    except AssertionError as err:
        raise ValueError(f'nuscenes-devkit refused {result_path} for '
                         f'eval_set {eval_set!r}: {err}') from err
    return evaluator.main(plot_examples=0, render_curves=False)


@METRICS.register_module()
class NuScenesDetectionMetric(BaseMetric):
    """nuScenes detection metric (mAP, NDS, TP errors) of a 3D detector.

    ``process`` takes data samples (dicts, as mmengine's ``Evaluator`` passes
    them) with metainfo ``token`` (sample token) and ``sample_idx``, and
    ``pred_instances_3d`` = ``bboxes_3d`` (K, 9) in the key frame's LiDAR
    frame (our box convention), ``scores_3d`` (K,), ``labels_3d`` (K,)
    indexing ``classes``.  ``compute_metrics`` writes the results JSON (global
    frame, mmdet3d's default attributes) and scores it.

    Args:
        ann_file: our info ``.pkl`` (GT + lidar2ego / ego2global per sample).
        data_root: nuScenes root; only read by the devkit backend.
        classes: names of the model's labels; default the dataset's
            ``classes`` (``dataset_meta``), else ``NUSCENES_CLASSES``.
        jsonfile_prefix: folder for ``results_nusc.json`` (+ the metrics
            files); None writes into a temporary folder that is removed.
        backend: ``'numpy'`` or ``'devkit'``.
        version / eval_set: database version and split for the devkit.
        format_only: write the results file and return no metrics (test
            split without GT).
    """
    default_prefix = 'NuScenes'

    def __init__(self,
                 ann_file: str,
                 data_root: Optional[str] = None,
                 classes: Optional[Sequence[str]] = None,
                 jsonfile_prefix: Optional[str] = None,
                 backend: str = 'numpy',
                 version: str = 'v1.0-trainval',
                 eval_set: str = 'val',
                 format_only: bool = False,
                 collect_device: str = 'cpu',
                 prefix: Optional[str] = None,
                 **kwargs) -> None:
        super().__init__(collect_device=collect_device, prefix=prefix,
                         **kwargs)
        if backend not in BACKENDS:
            raise ValueError(f'backend must be one of {BACKENDS}, '
                             f'got {backend!r}')
        if backend == 'devkit' and data_root is None:
            raise ValueError("backend='devkit' needs data_root (the nuScenes "
                             'database folder)')
        if format_only and jsonfile_prefix is None:
            raise ValueError('format_only=True needs jsonfile_prefix (where '
                             'to keep the results file)')
        self.ann_file = ann_file
        self.data_root = data_root
        if classes is not None:
            check_class_list(list(classes), 'NuScenesDetectionMetric classes')
        self.classes = tuple(classes) if classes is not None else None
        self.jsonfile_prefix = jsonfile_prefix
        self.backend = backend
        self.version = version
        self.eval_set = eval_set
        self.format_only = format_only
        self.cfg = DetectionEvalConfig()
        self._infos: Optional[dict] = None

    # ------------------------------------------------------------------ data
    @property
    def infos(self) -> dict:
        if self._infos is None:
            self._infos = load_info_file(self.ann_file)
        return self._infos

    def _class_names(self) -> Sequence[str]:
        dataset = tuple(self.dataset_meta['classes']) \
            if self.dataset_meta and 'classes' in self.dataset_meta else None
        if self.classes is not None and dataset is not None \
                and self.classes != dataset:
            # a label indexes the dataset's classes: another list (or
            # order) would score every box under another name
            raise ValueError(
                f'NuScenesDetectionMetric classes {list(self.classes)} differ '
                f"from the dataset's classes {list(dataset)} (the model's "
                'labels index the latter; give the same list, in the same '
                'order)')
        if self.classes is not None:
            return self.classes
        if self.dataset_meta and 'classes' in self.dataset_meta:
            return tuple(self.dataset_meta['classes'])
        return NUSCENES_CLASSES

    def process(self, data_batch: Any, data_samples: Sequence[dict]) -> None:
        """Keep each sample's predictions as float64 numpy (CPU)."""
        for ds in data_samples:
            if hasattr(ds, 'to_dict'):
                ds = ds.to_dict()
            meta = ds.get('metainfo', ds)
            if 'token' not in meta:
                raise KeyError("data sample lacks metainfo 'token' (the "
                               'nuScenes sample token)')
            pred = ds.get('pred_instances_3d')
            if pred is None:
                raise KeyError(f"data sample {meta['token']} lacks "
                               "'pred_instances_3d'")
            if hasattr(pred, 'to_dict'):
                pred = pred.to_dict()
            boxes = _numpy(pred.get('bboxes_3d'), 'bboxes_3d')
            if boxes.ndim != 2 or boxes.shape[1] != 9:
                if boxes.size == 0:
                    boxes = boxes.reshape(0, 9)
                else:
                    raise ValueError(
                        f"sample {meta['token']}: bboxes_3d must be (K, 9) "
                        '(x, y, z, l, w, h, yaw, vx, vy), got '
                        f'{boxes.shape}')
            self.results.append({
                'token': meta['token'],
                'sample_idx': meta.get('sample_idx', -1),
                'bboxes_3d': boxes,
                'scores_3d': _numpy(pred.get('scores_3d'), 'scores_3d'),
                'labels_3d': _numpy(pred.get('labels_3d'),
                                    'labels_3d').astype(np.int64)})

    # --------------------------------------------------------------- metrics
    def format_results(self, results: List[dict]
                       ) -> Tuple[Dict[str, List[dict]], List[dict]]:
        """Per-sample predictions -> ``results`` of the official JSON, and
        the same boxes as global-frame columns per sample."""
        by_token = {info['token']: info for info in self.infos['data_list']}
        classes = self._class_names()
        records: Dict[str, List[dict]] = {}
        columns: List[dict] = []
        for r in results:
            token = r['token']
            if token not in by_token:
                raise KeyError(f'sample token {token!r} (sample_idx '
                               f"{r['sample_idx']}) is not in {self.ann_file}")
            if token in records:
                raise ValueError(f'sample token {token!r} was processed twice')
            g = predictions_to_global(
                token, r['bboxes_3d'], r['scores_3d'], r['labels_3d'],
                classes, lidar_to_global_matrix(by_token[token]),
                max_boxes=self.cfg.max_boxes_per_sample)
            records[token] = global_records(token, g)
            columns.append(g)
        return records, columns

    def compute_metrics(self, results: List[dict]) -> Dict[str, float]:
        records, columns = self.format_results(results)
        if self.jsonfile_prefix is None:
            with tempfile.TemporaryDirectory() as tmp:
                return self._score(records, columns, Path(tmp), keep=False)
        return self._score(records, columns, Path(self.jsonfile_prefix),
                           keep=True)

    def _score(self, records: Dict[str, List[dict]], columns: List[dict],
               out_dir: Path, keep: bool) -> Dict[str, float]:
        result_path = out_dir / RESULTS_FILE
        write_results_json(result_path, records, RESULTS_META)
        if keep:
            print_log(f'nuScenes results written to {result_path}',
                      logger='current')
        if self.format_only:
            return {}
        if self.backend == 'devkit':
            with tempfile.TemporaryDirectory(dir=out_dir) as tmp:
                summary = run_devkit_eval(str(result_path), self.data_root,
                                          self.version, self.eval_set, tmp)
                if keep:
                    for name in (SUMMARY_FILE, DETAILS_FILE):
                        os.replace(os.path.join(tmp, name), out_dir / name)
        else:
            result = self.evaluate_numpy(list(records), columns)
            summary = summary_with_meta(result.serialize(), RESULTS_META)
            if keep:
                write_json(out_dir / SUMMARY_FILE, summary)
                write_json(out_dir / DETAILS_FILE,
                           result.serialize_details())
        print_log('\n' + format_summary_table(summary), logger='current')
        return summary_to_flat(summary)

    def evaluate_numpy(self, tokens: List[str], columns: List[dict]
                       ) -> DetectionResult:
        """Score the predictions of ``tokens`` (:func:`predictions_to_global`
        columns, same order) against the info GT of those samples."""
        tokens, gt, ego, racks = infos_to_gt(self.infos, tokens,
                                             name=str(self.ann_file))
        n_all = len(self.infos['data_list'])
        if len(tokens) < n_all:
            print_log(f'nuScenes metric: {len(tokens)} of the {n_all} samples '
                      f'of {self.ann_file} were predicted; scoring those',
                      logger='current', level=logging.WARNING)
        if racks is None:
            print_log(f"{self.ann_file}: instances carry no 'category_name', "
                      "so the devkit's bicycle-rack filter is skipped",
                      logger='current', level=logging.WARNING)
        pred = global_to_arrays(columns, ego)
        return evaluate_boxes(gt, pred, self.cfg, bike_racks=racks,
                              sample_tokens=tokens)
