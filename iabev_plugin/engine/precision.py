"""Training precision chosen by the hardware.

bfloat16 autocast halves the time of a CPU training step only where the CPU
runs bfloat16 natively (AMX or AVX512-BF16 instructions, *and* torch / oneDNN
allowed to use them).  Elsewhere (AVX2-only CPUs, most laptops, or a CPU whose
kernels are restricted with ``ATEN_CPU_CAPABILITY`` / ``ONEDNN_MAX_CPU_ISA``)
bfloat16 is emulated and 10-15x *slower* than float32
(``benchmarks/README.md``, "Train-step speed").  :func:`select_precision`
makes that choice once, from facts it can report: the CPU flags, torch's CPU
capability and the oneDNN ISA limit.

On a CUDA device: bfloat16 where the GPU supports it, else float16 (which
needs mmengine's ``AmpOptimWrapper`` with loss scaling).
"""
from __future__ import annotations

import os
import warnings
from dataclasses import asdict, dataclass, field
from typing import Callable, Dict, List, Optional

import torch

# CPU flags (``/proc/cpuinfo``) that mean native bfloat16 arithmetic.
NATIVE_BF16_FLAGS = ('amx_bf16', 'avx512_bf16')
# torch CPU capabilities (``torch.backends.cpu.get_cpu_capability()``) under
# which ATen / oneDNN may use AVX-512 kernels, the precondition for the
# bfloat16 instructions.
AVX512_CAPABILITIES = ('AVX512', 'AMX')
# ``ONEDNN_MAX_CPU_ISA`` values (case-insensitive prefixes) that still allow
# oneDNN's bfloat16 kernels; anything else (SSE41, AVX, AVX2, AVX2_VNNI,
# AVX512_CORE, AVX512_CORE_VNNI) forbids them.
ONEDNN_BF16_ISAS = ('AVX512_CORE_BF16', 'AVX10_1_512', 'AVX512_CORE_AMX', 'AMX',
                    'ALL', 'DEFAULT')
PRECISIONS = ('auto', 'float32', 'bfloat16')


@dataclass
class PrecisionChoice:
    """The precision a run uses and why (logged, and written to
    ``demo_summary.json``)."""

    dtype: str                      # 'float32', 'bfloat16' or 'float16'
    device: str                     # 'cpu' or 'cuda'
    native_bf16: bool
    reason: str
    cpu_capability: str = ''
    cpu_flags: List[str] = field(default_factory=list)
    onednn_max_cpu_isa: str = ''

    def as_dict(self) -> Dict[str, object]:
        return asdict(self)


def read_cpu_flags(path: str = '/proc/cpuinfo') -> List[str]:
    """The ``flags`` of the first processor in ``path`` (empty where the file
    does not exist, e.g. on macOS or Windows)."""
    try:
        with open(path) as f:
            for line in f:
                if line.startswith(('flags', 'Features')):
                    return line.split(':', 1)[1].split()
    except OSError:
        pass
    return []


def cpu_capability() -> str:
    """torch's CPU capability string ('AVX2', 'AVX512', ...; '' if unknown)."""
    getter = getattr(torch.backends.cpu, 'get_cpu_capability', None)
    return str(getter()) if getter is not None else ''


def native_cpu_bf16(flags: Optional[List[str]] = None,
                    capability: Optional[str] = None,
                    onednn_isa: Optional[str] = None) -> tuple:
    """Whether this CPU runs bfloat16 natively, and why (``(bool, reason)``).

    Args:
        flags: CPU flags; default :func:`read_cpu_flags`.
        capability: torch's CPU capability; default :func:`cpu_capability`.
        onednn_isa: the ``ONEDNN_MAX_CPU_ISA`` setting; default the
            environment's.
    """
    flags = read_cpu_flags() if flags is None else flags
    capability = cpu_capability() if capability is None else capability
    onednn_isa = os.environ.get('ONEDNN_MAX_CPU_ISA', '') \
        if onednn_isa is None else onednn_isa
    have = sorted(set(flags) & set(NATIVE_BF16_FLAGS))
    if not have:
        return False, (f'the CPU has none of the bfloat16 flags '
                       f'{", ".join(NATIVE_BF16_FLAGS)}')
    if capability.upper() not in AVX512_CAPABILITIES:
        return False, (f'torch runs {capability or "unknown"} kernels (CPU '
                       f'flags {", ".join(have)} present; '
                       f'ATEN_CPU_CAPABILITY restricts them)')
    if onednn_isa and not onednn_isa.upper().startswith(ONEDNN_BF16_ISAS):
        return False, (f'ONEDNN_MAX_CPU_ISA={onednn_isa} forbids oneDNN\'s '
                       f'bfloat16 kernels')
    return True, f'native bfloat16 ({", ".join(have)}, torch {capability})'


def select_precision(device: str = 'cpu', requested: str = 'auto',
                     native_bf16: Optional[Callable[[], tuple]] = None,
                     cuda_bf16: Optional[Callable[[], bool]] = None
                     ) -> PrecisionChoice:
    """The training precision for ``device``.

    Args:
        device: 'cpu' or 'cuda' (other accelerators: as 'cuda' when their
            autocast supports bfloat16).
        requested: 'auto' (choose), 'float32' or 'bfloat16' (forced; a
            warning when bfloat16 is forced on a CPU that emulates it).
        native_bf16, cuda_bf16: injectable probes (tests); default
            :func:`native_cpu_bf16` and ``torch.cuda.is_bf16_supported``.

    Returns:
        :class:`PrecisionChoice`.
    """
    if requested not in PRECISIONS:
        raise ValueError(f'precision: expected one of {PRECISIONS}, got '
                         f'{requested!r}')
    device = 'cpu' if device.startswith('cpu') else device.split(':')[0]
    flags = read_cpu_flags()
    common = dict(cpu_capability=cpu_capability(),
                  cpu_flags=sorted(set(flags) & set(NATIVE_BF16_FLAGS)
                                   | ({'avx2'} & set(flags))
                                   | {f for f in flags if f.startswith('avx512')}),
                  onednn_max_cpu_isa=os.environ.get('ONEDNN_MAX_CPU_ISA', ''))
    if device != 'cpu':
        supported = (cuda_bf16 or torch.cuda.is_bf16_supported)()
        if requested == 'float32':
            return PrecisionChoice('float32', device, supported,
                                   'float32 requested', **common)
        dtype = 'bfloat16' if supported else 'float16'
        if requested == 'bfloat16' and not supported:
            raise ValueError(f'precision: bfloat16 requested but this '
                             f'{device} device does not support it')
        return PrecisionChoice(dtype, device, supported,
                               f'{device}: {dtype} autocast', **common)
    native, why = (native_bf16 or native_cpu_bf16)()
    if requested == 'float32':
        return PrecisionChoice('float32', 'cpu', native, 'float32 requested',
                               **common)
    if requested == 'bfloat16':
        if not native:
            warnings.warn(f'bfloat16 autocast forced on a CPU that emulates '
                          f'it ({why}): expect a training step 10x slower '
                          f'than float32; use precision auto or float32',
                          RuntimeWarning, stacklevel=2)
        return PrecisionChoice('bfloat16', 'cpu', native,
                               f'bfloat16 requested ({why})', **common)
    dtype = 'bfloat16' if native else 'float32'
    return PrecisionChoice(dtype, 'cpu', native, f'auto: {why}', **common)
