"""Loading local (torchvision-format) pretrained weights, never downloading.

mmengine's ``PretrainedInit`` accepts URLs and ``torchvision://`` names (it
downloads them), skips shape-mismatched tensors with a log line and only logs
missing keys.  Backbones of this package instead handle
``init_cfg=dict(type='Pretrained', checkpoint=PATH[, prefix=..., strict=...])``
themselves (:class:`LocalPretrainedMixin`):

* ``PATH`` must be a local file; a URL or ``scheme://`` name raises
  ``ValueError``, a missing file ``FileNotFoundError`` naming the path;
* the file is read weights-only (:func:`iabev_plugin.engine.safe_torch_load`);
* ``state_dict`` / ``model`` wrappers and a ``module.`` prefix are unwrapped,
  ``prefix`` selects a sub-module of a bigger checkpoint (e.g.
  ``'img_backbone.'`` of a detector checkpoint);
* keys of the classification head (``fc.*`` for ResNet, ``classifier.*`` for
  ConvNeXt) are ignored on purpose; other extra keys are *unexpected*, model
  keys absent from the file are *missing*: both are logged as warnings and kept
  in ``module.pretrained_report``; ``strict=True`` turns them into a
  ``KeyError``; a shape mismatch always raises ``ValueError``.
"""
from __future__ import annotations

import logging
import os.path as osp
import re
from dataclasses import dataclass, field
from typing import Dict, List, Optional, Sequence

import torch
import torch.nn as nn
from mmengine.logging import print_log
from mmengine.model.weight_init import PretrainedInit

from iabev_plugin.engine.checkpoint import safe_torch_load
from .checkpoints import missing_checkpoint_message

_URL_RE = re.compile(r'^[A-Za-z][A-Za-z0-9+.\-]*://')
_PRETRAINED_KEYS = {'type', 'checkpoint', 'prefix', 'strict', 'map_location'}


@dataclass
class PretrainedReport:
    """What a pretrained load did (all lists hold parameter/buffer names)."""
    checkpoint: str
    loaded: List[str] = field(default_factory=list)
    missing: List[str] = field(default_factory=list)
    unexpected: List[str] = field(default_factory=list)
    ignored: List[str] = field(default_factory=list)


def _extract_state_dict(ckpt: object, path: str) -> Dict[str, torch.Tensor]:
    if not isinstance(ckpt, dict):
        raise ValueError(f'checkpoint {path!r}: expected a dict of tensors, '
                         f'got {type(ckpt).__name__}')
    for wrapper in ('state_dict', 'model'):
        if wrapper in ckpt and isinstance(ckpt[wrapper], dict):
            ckpt = ckpt[wrapper]
            break
    state = {}
    for key, value in ckpt.items():
        if not torch.is_tensor(value):
            continue  # e.g. metadata entries stored next to the tensors
        state[re.sub(r'^module\.', '', key)] = value
    if not state:
        raise ValueError(f'checkpoint {path!r}: contains no tensors')
    return state


def load_local_pretrained(module: nn.Module,
                          checkpoint: str,
                          prefix: Optional[str] = None,
                          ignore_patterns: Sequence[str] = (),
                          strict: bool = False,
                          map_location: str = 'cpu') -> PretrainedReport:
    """Copy weights of a local checkpoint file into ``module``.

    Args:
        module: the receiving module; its ``state_dict`` names are the keys.
        checkpoint: local file path (``~`` is expanded). URLs are refused.
        prefix: only keys starting with it are used, with it removed.
        ignore_patterns: regexes (``re.match``) of checkpoint keys to drop
            silently, e.g. a classifier head the backbone does not have.
        strict: raise ``KeyError`` on missing or unexpected keys.
        map_location: passed to ``torch.load``.

    Returns:
        A :class:`PretrainedReport`.
    """
    if not isinstance(checkpoint, str) or not checkpoint:
        raise ValueError(f'init_cfg.checkpoint: expected a local file path, '
                         f'got {checkpoint!r}')
    if _URL_RE.match(checkpoint):
        raise ValueError(
            f'init_cfg.checkpoint={checkpoint!r}: iabev backbones never '
            f'download weights; download the file yourself and give its '
            f'local path (e.g. torchvision\'s resnet50-0676ba61.pth)')
    path = osp.expanduser(checkpoint)
    if not osp.isfile(path):
        raise FileNotFoundError(missing_checkpoint_message(checkpoint))
    state = _extract_state_dict(safe_torch_load(path, map_location), path)
    if prefix:
        state = {k[len(prefix):]: v for k, v in state.items()
                 if k.startswith(prefix)}
        if not state:
            raise KeyError(f'checkpoint {path!r}: no key starts with '
                           f'init_cfg.prefix={prefix!r}')

    report = PretrainedReport(checkpoint=path)
    patterns = [re.compile(p) for p in ignore_patterns]
    own = module.state_dict()
    to_load = {}
    mismatched = []
    for key, value in state.items():
        if any(p.match(key) for p in patterns):
            report.ignored.append(key)
        elif key not in own:
            report.unexpected.append(key)
        elif own[key].shape != value.shape:
            mismatched.append(f'{key}: checkpoint {tuple(value.shape)} vs '
                              f'model {tuple(own[key].shape)}')
        else:
            to_load[key] = value
    if mismatched:
        raise ValueError(f'checkpoint {path!r}: shape mismatch for '
                         f'{len(mismatched)} tensors: ' + '; '.join(mismatched))
    # BN's batch counter is bookkeeping, not a weight: its absence is harmless.
    report.missing = [k for k in own if k not in to_load
                      and not k.endswith('num_batches_tracked')]
    report.loaded = sorted(to_load)
    if strict and (report.missing or report.unexpected):
        raise KeyError(f'checkpoint {path!r} does not match '
                       f'{type(module).__name__} (strict=True): missing '
                       f'{report.missing}, unexpected {report.unexpected}')
    module.load_state_dict(to_load, strict=False)

    print_log(f'{type(module).__name__}: loaded {len(report.loaded)} tensors '
              f'from {path} (ignored {len(report.ignored)} head keys)',
              logger='current')
    if report.missing:
        print_log(f'{type(module).__name__}: keys missing in {path}, left at '
                  f'their initial values: {report.missing}',
                  logger='current', level=logging.WARNING)
    if report.unexpected:
        print_log(f'{type(module).__name__}: unexpected keys in {path} were '
                  f'not loaded: {report.unexpected}',
                  logger='current', level=logging.WARNING)
    return report


def _is_pretrained(cfg: dict) -> bool:
    # configs scope the type ('mmengine.Pretrained'); ours handles both
    return cfg.get('type') in ('Pretrained', 'mmengine.Pretrained',
                               PretrainedInit)


class LocalPretrainedMixin:
    """``init_weights`` for backbones: default init, then a local checkpoint.

    Subclasses (also ``BaseModule``) set ``_pretrained_ignore`` (regexes of
    checkpoint keys to skip) and implement ``_default_init_weights()``, which
    runs when ``init_cfg`` holds nothing but a ``Pretrained`` entry (or
    nothing at all), so that keys absent from the checkpoint still get the
    architecture's own initialisation.
    """

    _pretrained_ignore: Sequence[str] = ()
    pretrained_report: Optional[PretrainedReport] = None

    def _default_init_weights(self) -> None:
        """Architecture-specific initialisation (override)."""

    def init_weights(self) -> None:
        if getattr(self, '_is_init', False):
            super().init_weights()  # mmengine warns about the second call
            return
        cfgs = self.init_cfg
        if cfgs is None:
            cfgs = []
        elif isinstance(cfgs, dict):
            cfgs = [cfgs]
        pretrained = [c for c in cfgs if _is_pretrained(c)]
        others = [c for c in cfgs if not _is_pretrained(c)]
        if len(pretrained) > 1:
            raise ValueError(f'{type(self).__name__}.init_cfg: at most one '
                             f'"Pretrained" entry, got {pretrained}')
        original = self.init_cfg
        self.init_cfg = others or None
        try:
            super().init_weights()
        finally:
            self.init_cfg = original
        if not others:
            self._default_init_weights()
        if pretrained:
            cfg = pretrained[0]
            unknown = set(cfg) - _PRETRAINED_KEYS
            if unknown:
                raise KeyError(f'{type(self).__name__}.init_cfg: unknown keys '
                               f'{sorted(unknown)} in Pretrained entry; '
                               f'expected {sorted(_PRETRAINED_KEYS)}')
            if 'checkpoint' not in cfg:
                raise KeyError(f'{type(self).__name__}.init_cfg: Pretrained '
                               f'entry needs the key "checkpoint"')
            self.pretrained_report = load_local_pretrained(
                self, cfg['checkpoint'], prefix=cfg.get('prefix'),
                ignore_patterns=self._pretrained_ignore,
                strict=cfg.get('strict', False),
                map_location=cfg.get('map_location', 'cpu'))
