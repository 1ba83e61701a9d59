"""Precision selection: bfloat16 only where the hardware runs it natively."""
import warnings

import pytest
import torch

from iabev_plugin.engine import precision as P
from iabev_plugin.engine.optim_wrapper import AutocastOptimWrapper

AMX_FLAGS = ['avx2', 'avx512f', 'avx512_bf16', 'amx_bf16', 'amx_tile']
AVX2_FLAGS = ['sse4_2', 'avx', 'avx2', 'fma']


@pytest.mark.parametrize('flags, capability, isa, native', [
    (AMX_FLAGS, 'AVX512', '', True),
    (['avx2', 'avx512f', 'avx512_bf16'], 'AVX512', '', True),   # Cooper Lake
    (AVX2_FLAGS, 'AVX2', '', False),                            # EPYC / laptops
    (['avx2', 'avx512f'], 'AVX512', '', False),                 # Skylake-X: no bf16
    (AMX_FLAGS, 'AVX2', '', False),          # ATEN_CPU_CAPABILITY=avx2 on AMX
    (AMX_FLAGS, 'AVX512', 'AVX2', False),    # ONEDNN_MAX_CPU_ISA=AVX2 on AMX
    (AMX_FLAGS, 'AVX512', 'avx512_core_amx', True),
    ([], '', '', False),                     # no /proc/cpuinfo (macOS)
])
def test_native_bf16_from_flags_capability_and_isa(flags, capability, isa,
                                                   native):
    got, why = P.native_cpu_bf16(flags, capability, isa)
    assert got is native
    assert why   # always says why


def test_auto_picks_bf16_only_on_native_cpus():
    yes = P.select_precision('cpu', 'auto', native_bf16=lambda: (True, 'amx'))
    no = P.select_precision('cpu', 'auto', native_bf16=lambda: (False, 'avx2'))
    assert (yes.dtype, no.dtype) == ('bfloat16', 'float32')
    assert no.reason.startswith('auto') and 'avx2' in no.reason
    assert P.select_precision('cpu', 'float32',
                              native_bf16=lambda: (True, '')).dtype == 'float32'


def test_gpu_uses_bf16_where_supported_else_fp16():
    assert P.select_precision('cuda:0', 'auto',
                              cuda_bf16=lambda: True).dtype == 'bfloat16'
    assert P.select_precision('cuda', 'auto',
                              cuda_bf16=lambda: False).dtype == 'float16'
    with pytest.raises(ValueError, match='bfloat16 requested'):
        P.select_precision('cuda', 'bfloat16', cuda_bf16=lambda: False)


def test_forcing_bf16_on_an_emulating_cpu_warns():
    with pytest.warns(RuntimeWarning, match='emulates it'):
        choice = P.select_precision('cpu', 'bfloat16',
                                    native_bf16=lambda: (False, 'avx2 only'))
    assert choice.dtype == 'bfloat16'
    with warnings.catch_warnings():
        warnings.simplefilter('error')
        P.select_precision('cpu', 'bfloat16', native_bf16=lambda: (True, ''))
    with pytest.raises(ValueError, match='precision'):
        P.select_precision('cpu', 'float16')


def test_choice_records_cpu_facts():
    choice = P.select_precision('cpu', 'auto').as_dict()
    assert set(choice) >= {'dtype', 'device', 'native_bf16', 'reason',
                           'cpu_capability', 'cpu_flags', 'onednn_max_cpu_isa'}
    assert choice['cpu_capability'] == torch.backends.cpu.get_cpu_capability()


def test_wrapper_auto_follows_the_selection(monkeypatch):
    model = torch.nn.Linear(4, 1)
    seen = []
    model.register_forward_hook(lambda m, i, o: seen.append(o.dtype))
    for native, expected in ((False, torch.float32), (True, torch.bfloat16)):
        monkeypatch.setattr(P, 'native_cpu_bf16',
                            lambda native=native: (native, 'mocked'))
        wrapper = AutocastOptimWrapper(
            optimizer=torch.optim.SGD(model.parameters(), lr=0.1))
        seen.clear()
        with wrapper.optim_context(model):
            model(torch.randn(2, 4))
        assert seen == [expected]
        assert wrapper.precision.dtype == str(expected).split('.')[-1]
