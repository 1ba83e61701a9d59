"""Where the ImageNet checkpoints the nuScenes configs name come from.

The nuScenes configs initialise their image backbones from local torchvision
checkpoint files (BEVDepth's ``init_cfg=dict(type='Pretrained',
checkpoint='torchvision://resnet50')``, ``bevdepth/exps/nuscenes/base_exp.py:46``,
which mmcv downloads).  This package never downloads anything, so when such a
file is missing the error says what the file is, where to get it and where to
put it (:func:`missing_checkpoint_message`).
"""
from __future__ import annotations

import os.path as osp
from typing import Dict, Tuple

# Folder (relative to the working directory) the nuScenes configs expect
# the ImageNet checkpoints in.
CHECKPOINT_DIR = 'checkpoints'

# file name -> (what it is, where to download it)
KNOWN_CHECKPOINTS: Dict[str, Tuple[str, str]] = {
    'resnet50-0676ba61.pth': (
        "torchvision's ImageNet ResNet-50 (ResNet50_Weights.IMAGENET1K_V1, "
        "the weights mmcv's torchvision://resnet50 in BEVDepth's recipe "
        'loads)',
        'https://download.pytorch.org/models/resnet50-0676ba61.pth'),
    'convnext_base-6075fbad.pth': (
        "torchvision's ImageNet-1k ConvNeXt-B "
        '(ConvNeXt_Base_Weights.IMAGENET1K_V1)',
        'https://download.pytorch.org/models/convnext_base-6075fbad.pth'),
}


def missing_checkpoint_message(checkpoint: str) -> str:
    """The ``FileNotFoundError`` text for a missing ``init_cfg.checkpoint``."""
    path = osp.abspath(osp.expanduser(checkpoint))
    name = osp.basename(path)
    lines = [f'pretrained checkpoint {checkpoint!r} (init_cfg.checkpoint) '
             f'does not exist (looked for {path}).']
    if name in KNOWN_CHECKPOINTS:
        what, url = KNOWN_CHECKPOINTS[name]
        lines.append(f'It is {what}: download {url} yourself (iabev never '
                     f'downloads weights) and put it at {path}, or point '
                     f'init_cfg.checkpoint at your copy.')
    else:
        lines.append(f'Put the file at {path}, or point init_cfg.checkpoint '
                     f'at your copy.')
    lines.append('Relative paths are relative to the working directory. To '
                 'train from scratch instead, an explicit choice: '
                 '--cfg-options model.img_backbone.init_cfg=None')
    return ' '.join(lines)
