"""Property: checkpoint files with generated damage, read the way every
command reads them (``read_checkpoint`` -> ``checkpoint_state_dict`` ->
``load_state_dict_checked``, and ``check_optimizer_state`` on resume).

A small model with a batch norm is saved, then one tensor / key / optimizer
entry is spoiled (NaN, inf, a negative running_var, an int key, a missing
or extra key, another shape, a truncated file).  An intact checkpoint must
load into the model with equal weights; a spoiled one must raise a
ValueError / FileNotFoundError whose one-line message names the file and
the tensor or key.  The file itself is never changed.
"""
from __future__ import annotations

import hashlib

import pytest
import torch
from hypothesis import given, strategies as st
from torch import nn

from iabev_plugin.utils.validation import (check_optimizer_state,
                                           checkpoint_state_dict,
                                           load_state_dict_checked,
                                           read_checkpoint)


def _model() -> nn.Module:
    torch.manual_seed(0)
    return nn.Sequential(nn.Conv2d(2, 3, 3), nn.BatchNorm2d(3),
                         nn.Flatten(), nn.Linear(12, 2))


def _optimizer_state(model):
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)
    model(torch.randn(2, 2, 4, 4)).sum().backward()
    opt.step()
    return opt.state_dict()


DAMAGE = ('none', 'nan', 'inf', 'negative-var', 'int-key', 'missing-key',
          'extra-key', 'shape', 'truncated', 'optimizer-nan', 'optimizer-lr',
          'not-a-dict')


@given(st.sampled_from(DAMAGE), st.integers(0, 10 ** 6))
def test_damaged_checkpoint(tmp_path_factory, damage, pick):
    model = _model()
    state = {k: v.clone() for k, v in model.state_dict().items()}
    optim = _optimizer_state(_model())
    floats = sorted(k for k, v in state.items() if v.is_floating_point())
    key = floats[pick % len(floats)]
    names = [key]
    if damage in ('nan', 'inf'):
        state[key].view(-1)[pick % state[key].numel()] = float(damage)
    elif damage == 'negative-var':
        key = next(k for k in state if k.endswith('running_var'))
        state[key][0] = -1.0
        names = [key, 'running_var']
    elif damage == 'int-key':
        state[pick % 7] = state.pop(key)
        names = ['keys']
    elif damage == 'missing-key':
        del state[key]
    elif damage == 'extra-key':
        state['head.extra.weight'] = torch.zeros(1)
        names = ['head.extra.weight']
    elif damage == 'shape':
        state[key] = torch.zeros(state[key].numel() + 1)
        names = [key]
    elif damage == 'optimizer-nan':
        slot = sorted(optim['state'])[pick % len(optim['state'])]
        optim['state'][slot]['exp_avg'].view(-1)[0] = float('nan')
        names = ['exp_avg']
    elif damage == 'optimizer-lr':
        optim['param_groups'][0]['lr'] = -0.1
        names = ['lr']
    path = tmp_path_factory.mktemp('ck') / 'iter_3.pth'
    content = ({'state_dict': state, 'optimizer': optim,
                'meta': {'iter': 3, 'epoch': 0}}
               if damage != 'not-a-dict' else [state])
    torch.save(content, path)
    if damage == 'truncated':
        path.write_bytes(path.read_bytes()[:300 + pick % 500])
        names = ['truncated']
    elif damage == 'not-a-dict':
        names = ['dict']
    digest = hashlib.sha1(path.read_bytes()).hexdigest()
    target = _model()
    for p in target.parameters():
        nn.init.zeros_(p)

    def load():
        ck = read_checkpoint(str(path), map_location='cpu')
        check_optimizer_state(ck, f'--resume {path}')
        weights = checkpoint_state_dict(ck, str(path))
        load_state_dict_checked(target, weights, str(path))

    if damage == 'none':
        load()
        for k, v in model.state_dict().items():
            torch.testing.assert_close(target.state_dict()[k], v)
    else:
        with pytest.raises((ValueError, FileNotFoundError)) as info:
            load()
        message = str(info.value)
        assert '\n' not in message.strip(), message
        assert str(path) in message, message
        assert any(n in message for n in names), (names, message)
    assert hashlib.sha1(path.read_bytes()).hexdigest() == digest
