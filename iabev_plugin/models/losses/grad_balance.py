"""Instance-loss weight scaled to the detection gradient (issue 20, part 2).

The paper's fixed lambda_3 / lambda_4 give the instance losses a gradient on
the shared depth logits several times the detection one (issue 20: ~25
against ~7 on the depth net).  :class:`GradientBalance` sets their scale by
measurement instead: the gradient that the instance losses send into the
depth logits is rescaled, every step, to ``ratio`` times the norm of the
gradient that detection (with the dense depth loss: every loss that reads
the final depth) sends into the same logits.

Mechanics: ``forward(inst_input, det_logits)`` returns ``inst_input``
unchanged (identity) through an autograd function whose backward rescales
the incoming instance gradient ``g`` to ``ratio * ref / |g|``; ``ref`` is an
exponential moving average (``momentum``) of ``|grad det_logits|``, read by a
hook on ``det_logits`` in every training backward.  Autograd runs the
instance branch before the detection gradient reaches the logits, so a step
uses the average of the previous steps; the first step (no measurement yet)
passes the instance gradient unscaled.  The forward values, hence the loss
values logged, are the unweighted-by-balance losses.
"""
from __future__ import annotations

from typing import Optional

import torch
from mmengine.model import BaseModule
from torch import Tensor

from iabev_plugin.registry import MODELS

__all__ = ['GradientBalance']
# a gradient norm below this is treated as zero (no rescaling of nothing)
_MIN_NORM = 1e-12


class _ScaleTo(torch.autograd.Function):
    @staticmethod
    def forward(ctx, x: Tensor, owner: 'GradientBalance') -> Tensor:
        ctx.owner = owner
        return x.view_as(x)

    @staticmethod
    def backward(ctx, grad: Tensor):
        owner = ctx.owner
        ref = float(owner.det_norm)
        norm = float(grad.norm())
        owner.last_instance_norm = norm
        if ref > 0 and norm > _MIN_NORM:
            grad = grad * (owner.ratio * ref / norm)
        return grad, None


@MODELS.register_module()
class GradientBalance(BaseModule):
    """Scale the instance losses' gradient on the depth logits to ``ratio``
    times detection's (module docstring).

    Args:
        ratio: target ``|g_instance| / |g_detection|`` on the depth logits.
        momentum: weight of the newest detection-gradient norm in the moving
            average (1 = the last step's only).
    """

    def __init__(self, ratio: float = 1.0, momentum: float = 0.1,
                 init_cfg: Optional[dict] = None) -> None:
        super().__init__(init_cfg=init_cfg)
        if not ratio > 0 or not 0 < momentum <= 1:
            raise ValueError(f'GradientBalance: expected ratio > 0 and 0 < '
                             f'momentum <= 1, got {ratio}, {momentum}')
        self.ratio = float(ratio)
        self.momentum = float(momentum)
        # not a parameter: a running statistic, saved with the model
        self.register_buffer('det_norm', torch.zeros(()))
        self.last_instance_norm: Optional[float] = None

    def _record(self, grad: Tensor) -> None:
        norm = grad.detach().float().norm()
        with torch.no_grad():
            if float(self.det_norm) == 0:
                self.det_norm.copy_(norm)
            else:
                self.det_norm.mul_(1 - self.momentum).add_(
                    self.momentum * norm)

    def forward(self, inst_input: Tensor, det_logits: Tensor) -> Tensor:
        """``inst_input`` (the tensor the instance losses read), with its
        gradient rescaled; ``det_logits`` (the tensor detection reads, a
        different autograd node) is only watched."""
        if not (self.training and torch.is_grad_enabled()
                and inst_input.requires_grad):
            return inst_input
        if inst_input is det_logits:
            raise ValueError('GradientBalance: the instance input and the '
                             'detection logits must be different tensors '
                             '(the hook would see both gradients)')
        if det_logits.requires_grad:
            det_logits.register_hook(self._record)
        return _ScaleTo.apply(inst_input, self)

    def extra_repr(self) -> str:
        return f'ratio={self.ratio}, momentum={self.momentum}'
