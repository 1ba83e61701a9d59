"""Depth networks: BEVDepth's DepthNet and its camera descriptor."""
from .camera_params import MLP_INPUT_DIM, build_mlp_input
from .depth_net import ASPP, DeformConv2dPack, DepthNet, Mlp, SELayer
from .instance_parser import InstanceParser  # noqa: F401  (registers InstanceParser)
from .self_boosting_stereo import SelfBoostingStereo  # noqa: F401  (registers SelfBoostingStereo)
from .spm_depth_net import InstanceDepthDecoder, StructuralPriorsDepthNet

__all__ = ['DepthNet', 'StructuralPriorsDepthNet', 'InstanceDepthDecoder',
           'ASPP', 'Mlp', 'SELayer', 'DeformConv2dPack',
           'MLP_INPUT_DIM', 'build_mlp_input']
