"""Official BEVDepth R50 checkpoints -> our ``BEVDepth`` state dict.

The official models (``bevdepth/models/base_bev_depth.py``: ``backbone`` =
``BaseLSSFPN``, ``head`` = ``BEVDepthHead``) are saved by PyTorch Lightning
with a ``model.`` prefix (the EMA callback too, ``callbacks/ema.py:106``).
Our module names follow theirs except for the prefixes and mmcv's
``ConvModule`` (``conv`` / ``bn`` children, ours ``Sequential`` indices 0 / 1):

============================================  =====================================
official (after ``model.``)                   ours
============================================  =====================================
``backbone.img_backbone.*``                   ``img_backbone.*`` (torchvision names)
``backbone.img_neck.*``                       ``img_neck.*``
``backbone.depth_net.*``                      ``depth_net.*`` (``depth_conv.4`` = DCN)
``head.trunk.*``                              ``bev_encoder.trunk.*``
``head.neck.*``                               ``bev_encoder.neck.*``
``head.shared_conv.{conv,bn}.*``              ``bbox_head.shared_conv.{0,1}.*``
``head.task_heads.T.H.I.{conv,bn}.*``         ``bbox_head.task_heads.T.H.I.{0,1}.*``
``head.task_heads.T.H.I.*`` (final conv)      ``bbox_head.task_heads.T.H.I.*``
============================================  =====================================

The frustum / voxel buffers of ``BaseLSSFPN`` are dropped (ours are computed);
a ``depth_aggregation_net`` (the ``_da`` configs' "Depth Refinement") has no
counterpart and is refused.  Evaluate the result with
``configs/bevdepth/bevdepth_r50_2key_256x704_official-conventions_nus.py``
(the official geometry conventions, ``docs/official_recipe.md``)::

    python -m iabev_plugin.models.official_checkpoint OFFICIAL.ckpt OUT.pth
"""
from __future__ import annotations

import argparse
import re
from typing import Dict, List, Tuple

import torch

DROPPED_BUFFERS = ('backbone.frustum', 'backbone.voxel_size',
                   'backbone.voxel_coord', 'backbone.voxel_num')
_RULES: Tuple[Tuple[str, str], ...] = (
    (r'^backbone\.img_backbone\.', 'img_backbone.'),
    (r'^backbone\.img_neck\.', 'img_neck.'),
    (r'^backbone\.depth_net\.', 'depth_net.'),
    (r'^head\.trunk\.', 'bev_encoder.trunk.'),
    (r'^head\.neck\.', 'bev_encoder.neck.'),
    (r'^head\.shared_conv\.conv\.', 'bbox_head.shared_conv.0.'),
    (r'^head\.shared_conv\.bn\.', 'bbox_head.shared_conv.1.'),
    (r'^head\.task_heads\.(\d+)\.(\w+)\.(\d+)\.conv\.',
     r'bbox_head.task_heads.\1.\2.\3.0.'),
    (r'^head\.task_heads\.(\d+)\.(\w+)\.(\d+)\.bn\.',
     r'bbox_head.task_heads.\1.\2.\3.1.'),
    (r'^head\.task_heads\.', 'bbox_head.task_heads.'),
)


def official_key_to_ours(key: str) -> str:
    """One official key (without ``model.``) -> ours; KeyError if unknown."""
    for pattern, repl in _RULES:
        new, n = re.subn(pattern, repl, key)
        if n:
            return new
    raise KeyError(f'official BEVDepth key {key!r} has no counterpart here')


def convert_bevdepth_state_dict(state: Dict[str, torch.Tensor]
                                ) -> Tuple[Dict[str, torch.Tensor], List[str]]:
    """Map an official state dict (``model.`` / ``module.`` prefixes allowed).

    Returns:
        (our state dict, the official keys dropped on purpose).
    """
    out, dropped = {}, []
    for key, value in state.items():
        if not torch.is_tensor(value):
            continue
        bare = re.sub(r'^(module\.)?(model\.)?', '', key)
        if bare in DROPPED_BUFFERS:
            dropped.append(key)
            continue
        if bare.startswith('backbone.depth_aggregation_net.'):
            raise KeyError(
                f'{key}: the checkpoint has BEVDepth\'s depth aggregation '
                f'("Depth Refinement", the _da configs), which this package '
                f'does not implement; convert a checkpoint without it')
        new = official_key_to_ours(bare)
        if new in out:
            raise KeyError(f'{key} and another key both map to {new}')
        out[new] = value
    return out, dropped


def load_official_checkpoint(path: str, trust_pickle: bool = False
                             ) -> Dict[str, torch.Tensor]:
    """The state dict of an official checkpoint file.

    Lightning checkpoints pickle more than tensors (hyper-parameters, loop
    state); ``weights_only=True`` refuses them.  ``trust_pickle=True`` loads
    the whole pickle: only for a file you trust.
    """
    try:
        ckpt = torch.load(path, map_location='cpu', weights_only=not trust_pickle)
    except Exception as exc:  # noqa: BLE001 (pickle errors have many types)
        if trust_pickle:
            raise
        raise ValueError(
            f'{path}: torch.load(weights_only=True) refused the file ({exc}). '
            f'Lightning checkpoints pickle more than tensors; if you trust '
            f'the file, pass --trust-pickle') from exc
    if isinstance(ckpt, dict) and isinstance(ckpt.get('state_dict'), dict):
        ckpt = ckpt['state_dict']
    if not isinstance(ckpt, dict):
        raise ValueError(f'{path}: expected a state dict, got {type(ckpt).__name__}')
    return ckpt


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(
        description='convert an official BEVDepth R50 checkpoint to iabev')
    parser.add_argument('src')
    parser.add_argument('dst')
    parser.add_argument('--trust-pickle', action='store_true',
                        help='load the whole (Lightning) pickle; only for '
                        'files you trust')
    args = parser.parse_args(argv)
    state, dropped = convert_bevdepth_state_dict(
        load_official_checkpoint(args.src, args.trust_pickle))
    torch.save({'state_dict': state,
                'meta': {'converted_from': str(args.src)}}, args.dst)
    print(f'{len(state)} tensors -> {args.dst} (dropped {dropped})')
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
