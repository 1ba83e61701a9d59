from .bevfusion_adapter import (BEVFusionViewTransform, bevfusion_geometry,
                                bevfusion_pixels, dbound_to_depth_bins)
from .lss import LSSViewTransformer

__all__ = ['LSSViewTransformer', 'BEVFusionViewTransform',
           'bevfusion_geometry', 'bevfusion_pixels', 'dbound_to_depth_bins']
