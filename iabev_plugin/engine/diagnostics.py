"""Training diagnostics: which loss drives which part of the model.

:class:`GradientDiagnosticsHook` measures, every ``interval`` iterations on
the iteration's own batch, the gradient norm that every loss term alone puts
on every module group (backbone, neck, depth net, SPM decoders, stereo, BEV
encoder, head), and the clip factor ``min(1, max_norm / total norm)`` that
the optimizer wrapper's ``clip_grad`` applies to the sum.  Under gradient
clipping, the term with the largest norm sets the update direction: this is
how a loss that dominates from-scratch training is seen (issue 11).

It costs one extra forward and one backward per loss term every
``interval`` iterations.  The extra pass changes nothing in training: the
model's buffers (BatchNorm statistics) are restored afterwards, the
gradients it computes are never applied, and torch's RNG is re-seeded before
every iteration by :class:`IterationSeedHook`.
"""
from __future__ import annotations

import json
import math
import os.path as osp
from collections import OrderedDict
from typing import Dict, List, Optional, Sequence

import torch
from mmengine.hooks import Hook
from mmengine.logging import print_log

from iabev_plugin.registry import HOOKS
from iabev_plugin.utils import atomic_write

# sub-groups split out of a top-level child: (child, grandchild) -> group name
DEFAULT_SPLITS = {('depth_net', 'decoders'): 'spm_decoders'}


def module_groups(model: torch.nn.Module,
                  splits: Dict[tuple, str] = DEFAULT_SPLITS
                  ) -> 'OrderedDict[str, List[torch.nn.Parameter]]':
    """Trainable parameters grouped by the model's top-level child (``stereo``,
    ``img_backbone``, ...), with the ``splits`` carved out as own groups."""
    groups: 'OrderedDict[str, List[torch.nn.Parameter]]' = OrderedDict()
    for name, param in model.named_parameters():
        if not param.requires_grad:
            continue
        parts = name.split('.')
        group = splits.get(tuple(parts[:2]), parts[0])
        groups.setdefault(group, []).append(param)
    return groups


def gradient_norms(losses: Dict[str, torch.Tensor],
                   groups: 'OrderedDict[str, List[torch.nn.Parameter]]',
                   max_norm: Optional[float] = None) -> Dict[str, object]:
    """Per-loss, per-group L2 gradient norms of the loss terms ``losses``
    (every key containing ``'loss'``; the graph is kept until the last one).

    Returns ``dict(per_loss={loss: {group: norm}}, total_norm, clip_factor)``
    where ``total_norm`` is the norm of the summed loss over all groups.
    """
    terms = {k: v for k, v in losses.items() if 'loss' in k and v.requires_grad}
    params = [p for ps in groups.values() for p in ps]
    bounds, start = {}, 0
    for g, ps in groups.items():
        bounds[g] = (start, start + len(ps))
        start += len(ps)
    per_loss: Dict[str, Dict[str, float]] = {}
    total_sq = None
    keys = list(terms)
    summed: List[Optional[torch.Tensor]] = [None] * len(params)
    for i, key in enumerate(keys):
        grads = torch.autograd.grad(terms[key], params, allow_unused=True,
                                    retain_graph=i < len(keys) - 1)
        row = {}
        for g, (a, b) in bounds.items():
            sq = sum(float(x.detach().float().pow(2).sum())
                     for x in grads[a:b] if x is not None)
            row[g] = math.sqrt(sq)
        per_loss[key] = row
        for j, x in enumerate(grads):
            if x is not None:
                summed[j] = x.detach() if summed[j] is None else summed[j] + x
    total_sq = sum(float(x.float().pow(2).sum()) for x in summed if x is not None)
    total = math.sqrt(total_sq)
    clip = 1.0 if not max_norm or total <= max_norm else max_norm / (total + 1e-6)
    return dict(per_loss=per_loss, total_norm=total, clip_factor=clip)


@HOOKS.register_module()
class GradientDiagnosticsHook(Hook):
    """Log per-loss, per-module-group gradient norms and the clip factor.

    Args:
        interval: every this many training iterations (and at iteration 1
            with ``first_iter``).
        first_iter: also measure at iteration 1 (the gradients of the
            initial weights); a short fine-tune (the demo's arms) measures
            only at its end: each measurement is one backward per loss term.
        out_file: written into the work dir at the end of training (JSON:
            one record per measured iteration).
    """

    priority = 'LOW'

    def __init__(self, interval: int = 50, first_iter: bool = True,
                 out_file: str = 'grad_diagnostics.json') -> None:
        if interval <= 0:
            raise ValueError(f'GradientDiagnosticsHook.interval: expected > 0, '
                             f'got {interval}')
        self.interval = int(interval)
        self.first_iter = bool(first_iter)
        self.out_file = out_file
        self.history: List[dict] = []

    def _max_norm(self, runner) -> Optional[float]:
        clip = getattr(runner.optim_wrapper, 'clip_grad_kwargs', None) or {}
        return clip.get('max_norm')

    def after_train_iter(self, runner, batch_idx: int,
                         data_batch: Optional[dict] = None,
                         outputs: Optional[dict] = None) -> None:
        it = runner.iter + 1
        if data_batch is None or not (
                (it == 1 and self.first_iter) or it % self.interval == 0):
            return
        model = runner.model
        module = getattr(model, 'module', model)
        buffers = {k: v.detach().clone() for k, v in module.named_buffers()}
        try:
            with runner.optim_wrapper.optim_context(module):
                data = module.data_preprocessor(data_batch, True)
                losses = module(**data, mode='loss')
            record = gradient_norms(losses, module_groups(module),
                                    self._max_norm(runner))
        finally:
            with torch.no_grad():
                for k, v in module.named_buffers():
                    v.copy_(buffers[k])
            module.zero_grad(set_to_none=True)
        record['iter'] = it
        self.history.append(record)
        top = {k: max(v.values()) for k, v in record['per_loss'].items()}
        print_log(f'grad diagnostics (iter {it}): clip factor '
                  f"{record['clip_factor']:.3f}, total norm "
                  f"{record['total_norm']:.2f}; largest per loss: "
                  + ', '.join(f'{k} {v:.2f}' for k, v in top.items()),
                  logger='current')

    def after_run(self, runner) -> None:
        if self.history:
            with atomic_write(osp.join(runner.work_dir, self.out_file)) as f:
                json.dump(self.history, f, indent=1)


def summarize(history: Sequence[dict]) -> Dict[str, object]:
    """Means over the measured iterations: per loss and group, and the clip
    factor (what ``demo_summary.json`` records)."""
    if not history:
        return {}
    out: Dict[str, Dict[str, float]] = {}
    for rec in history:
        for loss, row in rec['per_loss'].items():
            for g, v in row.items():
                out.setdefault(loss, {}).setdefault(g, 0.0)
                out[loss][g] += v / len(history)
    return dict(mean_grad_norm=out,
                mean_clip_factor=sum(r['clip_factor'] for r in history)
                / len(history),
                iterations=[r['iter'] for r in history])


# the instance-level losses of IA-BEV (InstanceDepthLoss, StereoMatchingLoss)
INSTANCE_LOSSES = ('loss_abs_depth', 'loss_rel_depth', 'loss_stereo')
# the dense depth supervision (BEVDepth's BCE on the final depth)
DEPTH_LOSSES = ('loss_depth',)


def _flat_grads(loss: torch.Tensor, params: List[torch.nn.Parameter],
                retain: bool) -> List[Optional[torch.Tensor]]:
    return [None if g is None else g.detach().float().reshape(-1)
            for g in torch.autograd.grad(loss, params, allow_unused=True,
                                         retain_graph=retain)]


def gradient_alignment(losses: Dict[str, torch.Tensor],
                       groups: 'OrderedDict[str, List[torch.nn.Parameter]]',
                       instance_keys: Sequence[str] = INSTANCE_LOSSES,
                       depth_keys: Sequence[str] = DEPTH_LOSSES,
                       max_norm: Optional[float] = None) -> Dict[str, object]:
    """How the instance losses' gradients sit against detection's.

    The *detection* gradient is that of the sum of every loss term that is
    neither an instance loss (``instance_keys``) nor the dense depth loss
    (``depth_keys``), i.e. the head's heatmap and box losses.  For every
    module group and every present instance / depth loss ``k``:

    * ``norm[group][name]``: L2 norm of the gradient of ``detection`` and of
      each ``k`` on that group's parameters;
    * ``cosine[group][k]``: cosine between the detection gradient and
      ``k``'s on that group (None where either is zero: the group is not
      shared);

    plus ``total_norm`` / ``clip_factor`` of the summed loss (what
    ``clip_grad(max_norm)`` would scale by).  One backward per term.
    """
    terms = {k: v for k, v in losses.items() if 'loss' in k and
             isinstance(v, torch.Tensor) and v.requires_grad}
    det_keys = [k for k in terms if k not in instance_keys and
                k not in depth_keys]
    if not det_keys:
        raise ValueError('gradient_alignment: no detection loss among '
                         f'{sorted(terms)}')
    others = [k for k in terms if k not in det_keys]
    params = [p for ps in groups.values() for p in ps]
    bounds, start = {}, 0
    for g, ps in groups.items():
        bounds[g] = (start, start + len(ps))
        start += len(ps)
    named = OrderedDict(detection=sum(terms[k] for k in det_keys))
    named.update((k, terms[k]) for k in others)
    grads = {}
    keys = list(named)
    for i, key in enumerate(keys):
        grads[key] = _flat_grads(named[key], params, i < len(keys) - 1)

    def block(key, a, b):
        """The group's gradient as one vector (zeros for parameters the
        loss does not reach), None if it reaches none of them."""
        gs = grads[key][a:b]
        if all(x is None for x in gs):
            return None
        return torch.cat([torch.zeros(p.numel()) if x is None else x
                          for p, x in zip(params[a:b], gs)])

    norm: Dict[str, Dict[str, float]] = {}
    cosine: Dict[str, Dict[str, Optional[float]]] = {}
    for g, (a, b) in bounds.items():
        det = block('detection', a, b)
        norm[g], cosine[g] = {}, {}
        for key in keys:
            v = block(key, a, b)
            n = 0.0 if v is None else float(v.norm())
            norm[g][key] = n
            if key == 'detection':
                continue
            dn = 0.0 if det is None else float(det.norm())
            cosine[g][key] = (None if not n or not dn else
                              float(torch.dot(det, v)) / (dn * n))
    total_sq = 0.0
    for j in range(len(params)):
        parts = [grads[k][j] for k in keys if grads[k][j] is not None]
        if parts:
            total_sq += float(torch.stack(parts).sum(0).pow(2).sum())
    total = math.sqrt(total_sq)
    clip = 1.0 if not max_norm or total <= max_norm else \
        max_norm / (total + 1e-6)
    return dict(norm=norm, cosine=cosine, detection_terms=det_keys,
                total_norm=total, clip_factor=clip)
