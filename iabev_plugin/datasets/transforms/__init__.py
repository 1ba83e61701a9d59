"""Data pipeline transforms (registered in ``iabev_plugin.registry.TRANSFORMS``)."""
from .augmentation import BEVAug, ImageAug3D, warp_with_img_aug
from .base import BaseTransform, iter_frames
from .depth import PointsToDepthMaps, zbuffer_depth
from .formatting import PackTemporalInputs
from .instances_2d import LoadInstances2D, render_box_label_map
from .loading import LoadLidarPoints, LoadMultiViewImages, read_image
from .official_frame import BEVDepthEgoFrame

__all__ = ['BaseTransform', 'iter_frames', 'LoadMultiViewImages',
           'LoadLidarPoints', 'read_image', 'ImageAug3D', 'BEVAug',
           'warp_with_img_aug', 'PointsToDepthMaps', 'zbuffer_depth',
           'LoadInstances2D', 'render_box_label_map', 'PackTemporalInputs',
           'BEVDepthEgoFrame']
