"""Losses."""
from .depth_loss import (DepthBCELoss, depth_bce_loss, depth_bin_targets,
                         downsample_depth_min)
from .instance_depth_loss import InstanceDepthLoss  # noqa: F401  (registers)
from .stereo_matching_loss import (StereoMatchingLoss,  # noqa: F401
                                   stereo_matching_loss, two_hot_targets)
from .grad_balance import GradientBalance  # noqa: F401
from .gaussian_focal_loss import GaussianFocalLoss, gaussian_focal_loss
from .l1_loss import L1Loss, weight_reduce_loss

__all__ = ['DepthBCELoss', 'depth_bce_loss', 'depth_bin_targets',
           'downsample_depth_min', 'GaussianFocalLoss', 'gaussian_focal_loss',
           'L1Loss', 'weight_reduce_loss', 'StereoMatchingLoss',
           'stereo_matching_loss', 'two_hot_targets', 'GradientBalance']
