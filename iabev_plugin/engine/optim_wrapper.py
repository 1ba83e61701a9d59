"""``AutocastOptimWrapper``: mixed precision on any device, CPU included,
with the precision chosen by the hardware.

mmengine's ``AmpOptimWrapper`` refuses to run without a GPU / NPU / MLU and
always carries a float16 ``GradScaler``.  bfloat16 has float32's exponent
range, so it needs no loss scaling, and CPUs with AMX / AVX512-BF16 run its
convolutions about twice as fast as float32 (``benchmarks/bench_train_step``).
CPUs without them emulate bfloat16 10x slower than float32, so the default
``dtype='auto'`` asks :func:`~iabev_plugin.engine.precision.select_precision`
and trains in float32 there.  Parameters, gradients and optimizer state stay
float32; only the forward ops on ``torch.autocast``'s lower-precision list run
in bfloat16.  Parts that need float32 (the depth losses, ``ops.bev_pool``'s
accumulation) cast themselves.
"""
from __future__ import annotations

from contextlib import contextmanager
from typing import Optional, Union

import torch
from mmengine.logging import print_log
from mmengine.optim import OptimWrapper
from torch import nn

from iabev_plugin.registry import OPTIM_WRAPPERS
from .precision import PrecisionChoice, select_precision

AUTOCAST_DTYPES = ('auto', 'bfloat16', 'float32')


@OPTIM_WRAPPERS.register_module()
class AutocastOptimWrapper(OptimWrapper):
    """:class:`mmengine.optim.OptimWrapper` whose ``optim_context`` (the
    forward of ``train_step``) runs under ``torch.autocast``.

    Args:
        dtype: ``'auto'`` (bfloat16 where the device runs it natively, else
            float32; see :mod:`iabev_plugin.engine.precision`), ``'bfloat16'``
            (forced; warns on a CPU that emulates it) or ``'float32'`` (no
            autocast).  float16 would need loss scaling: use mmengine's
            ``AmpOptimWrapper`` on a GPU.
        device_type: autocast device type; None = the device of the model's
            first parameter.
        enabled: False gives plain float32 training with the same config.
        **kwargs: :class:`~mmengine.optim.OptimWrapper` arguments
            (``optimizer``, ``clip_grad``, ``accumulative_counts``).

    The choice is made on the first forward (when the device is known),
    logged once, and kept in :attr:`precision` (a
    :class:`~iabev_plugin.engine.precision.PrecisionChoice`).
    """

    def __init__(self,
                 dtype: Union[str, torch.dtype] = 'auto',
                 device_type: Optional[str] = None,
                 enabled: bool = True,
                 **kwargs) -> None:
        super().__init__(**kwargs)
        name = dtype if isinstance(dtype, str) else str(dtype).split('.')[-1]
        if name not in AUTOCAST_DTYPES:
            raise ValueError(
                f'AutocastOptimWrapper.dtype: expected one of {AUTOCAST_DTYPES}, '
                f'got {dtype!r} (float16 needs loss scaling: use mmengine\'s '
                'AmpOptimWrapper on a GPU)')
        self.requested_dtype = name
        self.device_type = device_type
        self.enabled = enabled
        self.precision: Optional[PrecisionChoice] = None

    def resolve(self, device: str) -> PrecisionChoice:
        """Choose (once) and log the precision for ``device``."""
        if self.precision is None:
            requested = self.requested_dtype if self.enabled else 'float32'
            self.precision = select_precision(device, requested)
            print_log(f'precision: {self.precision.dtype} on {device} '
                      f'({self.precision.reason})', logger='current')
        return self.precision

    @property
    def cast_dtype(self) -> Optional[torch.dtype]:
        """The autocast dtype once resolved (None = float32, no autocast)."""
        if self.precision is None or self.precision.dtype == 'float32':
            return None
        return getattr(torch, self.precision.dtype)

    @contextmanager
    def optim_context(self, model: nn.Module):
        with super().optim_context(model):
            device = self.device_type
            if device is None:
                param = next(model.parameters(), None)
                device = param.device.type if param is not None else 'cpu'
            self.resolve(device)
            if self.cast_dtype is None:
                yield
                return
            with torch.autocast(device_type=device, dtype=self.cast_dtype):
                yield
