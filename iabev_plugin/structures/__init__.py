from .boxes import (BOX_DIM, BOX_DIM_WITH_VELOCITY, box_corners,
                    points_in_boxes, transform_boxes)

__all__ = ['BOX_DIM', 'BOX_DIM_WITH_VELOCITY', 'box_corners',
           'points_in_boxes', 'transform_boxes']
from .classes import (CAMERA_NAMES, CATEGORY_TO_CLASS, NUSCENES_CLASSES,
                      SPM_GROUPS, class_to_group)

__all__ += ['CAMERA_NAMES', 'CATEGORY_TO_CLASS', 'NUSCENES_CLASSES',
            'SPM_GROUPS', 'class_to_group']
from .data_sample import CameraGeometry, Det3DDataSample  # noqa: E402
from .depth_bins import (DEFAULT_DEPTH_BINS, DepthBins,  # noqa: E402
                         depth_bins_to_centers, depth_to_bin_index,
                         num_depth_bins)
from .object_pixels import ObjectPixels  # noqa: E402
from .camera_geometry import BatchCameraGeometry, FrameGeometry  # noqa: E402

__all__ += ['CameraGeometry', 'Det3DDataSample', 'DEFAULT_DEPTH_BINS',
            'DepthBins', 'depth_bins_to_centers', 'depth_to_bin_index',
            'num_depth_bins', 'ObjectPixels', 'BatchCameraGeometry',
            'FrameGeometry']
