"""Evaluation: nuScenes detection metric (pure numpy core + devkit backend)
and the depth metric, registered in ``METRICS``."""
from .depth_metric import DepthMetric
from .dump_results import DumpDetResults
from .nuscenes_eval import (DetectionEvalConfig, DetectionResult,
                            EvalBoxArrays, evaluate_boxes)
from .nuscenes_metric import NuScenesDetectionMetric

__all__ = ['DepthMetric', 'DumpDetResults', 'DetectionEvalConfig', 'DetectionResult',
           'EvalBoxArrays', 'evaluate_boxes', 'NuScenesDetectionMetric']
