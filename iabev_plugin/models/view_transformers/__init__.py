from .bevfusion_adapter import (BEVFusionViewTransform, bevfusion_geometry,
                                bevfusion_pixels, dbound_to_depth_bins)
from .lss import LSSViewTransformer
from .frustum import depth_bin_centers

__all__ = ['LSSViewTransformer', 'depth_bin_centers', 'BEVFusionViewTransform',
           'bevfusion_geometry', 'bevfusion_pixels', 'dbound_to_depth_bins']
