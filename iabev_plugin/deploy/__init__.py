"""Deployment: the inference graph of BEVDepth / IA-BEV as ONNX
(``iabev export``; docs/architecture.md, "Export").

``onnx`` and ``onnxruntime`` are the optional ``[deploy]`` extra; this
package imports them only where they are used.
"""
from .geometry import frustum_voxel_index, inverse_4x4
from .graph import ExportableDetector

__all__ = ['ExportableDetector', 'frustum_voxel_index', 'inverse_4x4']
