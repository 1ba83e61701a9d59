"""Pictures: multi-view camera mosaic, bird's-eye view, depth comparison.

All functions are pure drawing on numpy arrays or torch tensors and return an
``(H, W, 3) uint8`` **RGB** image; :func:`save_image` writes one atomically
(PNG/JPEG by extension).  :class:`BEVDetLocalVisualizer` (registered in
``VISUALIZERS``) draws the demo's pictures of a data sample for mmengine.
"""
from .bev import BEVCanvas, draw_bev
from .common import CLASS_COLORS, save_image
from .depth import draw_depth_comparison
from .local_visualizer import BEVDetLocalVisualizer
from .multiview import (MOSAIC_LAYOUT, draw_multiview, project_box_edges,
                        project_points)

__all__ = ['BEVCanvas', 'BEVDetLocalVisualizer', 'CLASS_COLORS', 'MOSAIC_LAYOUT', 'draw_bev',
           'draw_depth_comparison', 'draw_multiview', 'project_box_edges',
           'project_points', 'save_image']
