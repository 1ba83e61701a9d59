"""``AutocastOptimWrapper``: bfloat16 mixed precision on any device, CPU included.

mmengine's ``AmpOptimWrapper`` refuses to run without a GPU / NPU / MLU and
always carries a float16 ``GradScaler``.  bfloat16 has float32's exponent
range, so it needs no loss scaling, and CPUs with AMX / AVX512-BF16 run its
convolutions about twice as fast as float32 (``benchmarks/bench_train_step``).
Parameters, gradients and optimizer state stay float32; only the forward ops
on ``torch.autocast``'s lower-precision list run in bfloat16.  Parts that need
float32 (the depth losses, ``ops.bev_pool``'s accumulation) cast themselves.
"""
from __future__ import annotations

from contextlib import contextmanager
from typing import Optional, Union

import torch
from mmengine.optim import OptimWrapper
from torch import nn

from iabev_plugin.registry import OPTIM_WRAPPERS

AUTOCAST_DTYPES = ('bfloat16',)


@OPTIM_WRAPPERS.register_module()
class AutocastOptimWrapper(OptimWrapper):
    """:class:`mmengine.optim.OptimWrapper` whose ``optim_context`` (the
    forward of ``train_step``) runs under ``torch.autocast``.

    Args:
        dtype: the autocast dtype; only ``'bfloat16'`` (float16 would need
            loss scaling: use mmengine's ``AmpOptimWrapper`` on a GPU).
        device_type: autocast device type; None = the device of the model's
            first parameter.
        enabled: False gives plain float32 training with the same config.
        **kwargs: :class:`~mmengine.optim.OptimWrapper` arguments
            (``optimizer``, ``clip_grad``, ``accumulative_counts``).
    """

    def __init__(self,
                 dtype: Union[str, torch.dtype] = 'bfloat16',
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
        self.cast_dtype = getattr(torch, name)
        self.device_type = device_type
        self.enabled = enabled

    @contextmanager
    def optim_context(self, model: nn.Module):
        with super().optim_context(model):
            if not self.enabled:
                yield
                return
            device = self.device_type
            if device is None:
                param = next(model.parameters(), None)
                device = param.device.type if param is not None else 'cpu'
            with torch.autocast(device_type=device, dtype=self.cast_dtype):
                yield
