"""``torchrun --nproc_per_node 2 -m iabev_plugin train ... --launcher pytorch``
on CPU, as the README prints it: gloo is chosen by the device, and the two
ranks' parameters agree after every step (tiny BEVDepth config)."""
import os
import re
import socket
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from mmengine.config import Config

from iabev_plugin.engine import (choose_backend, prepare_distributed,
                                 safe_torch_load)

REPO = Path(__file__).resolve().parents[2]
TINY_CONFIG = str(REPO / 'configs' / 'tests' / 'bevdepth_tiny_synthetic.py')
WORLD_SIZE = 2
ITERS = 2
TIMEOUT_S = 300


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(('127.0.0.1', 0))
        return s.getsockname()[1]


# A hook the test's config imports: every rank writes its parameters before
# training and after every step, and the samples it trained on.
DUMP_HOOK = '''
import torch
from mmengine.hooks import Hook
from mmengine.dist import get_rank
from iabev_plugin.registry import HOOKS


@HOOKS.register_module()
class RankParamsDumpHook(Hook):
    priority = 'LOWEST'          # after the optimizer step

    def _dump(self, runner, tag, extra=None):
        model = getattr(runner.model, 'module', runner.model)
        params = {k: v.detach().clone() for k, v in model.named_parameters()}
        torch.save(dict(params=params, **(extra or {})),
                   f'{runner.work_dir}/rank{get_rank()}_{tag}.pt')

    def before_train(self, runner):
        self._dump(runner, 'init', dict(wrapper=type(runner.model).__name__))

    def after_train_iter(self, runner, batch_idx, data_batch=None,
                         outputs=None):
        samples = [s.metainfo.get('sample_idx') for s in
                   data_batch['data_samples']]
        self._dump(runner, f'iter{runner.iter + 1}', dict(samples=samples))
'''
USER_CONFIG = '''
_base_ = ['{base}']
custom_imports = dict(imports=['iabev_plugin', 'rank_params_dump_hook'],
                      allow_failed_imports=False)
custom_hooks = _base_.custom_hooks + [dict(type='iabev.RankParamsDumpHook')]
train_cfg = dict(max_iters={iters})
'''


def test_torchrun_two_cpu_processes_with_gloo(synthetic_infos, tmp_path):
    """The README's command as printed (no backend option): gloo is chosen on
    CPU, both ranks train on different samples and hold the same parameters
    after every step."""
    work_dir = tmp_path / 'work'
    (tmp_path / 'rank_params_dump_hook.py').write_text(DUMP_HOOK)
    config = tmp_path / 'tiny_ddp.py'
    config.write_text(USER_CONFIG.format(base=TINY_CONFIG, iters=ITERS))
    env = dict(os.environ,
               IABEV_TINY_DATA_ROOT=f"{synthetic_infos['root']}/",
               IABEV_TINY_INFO_ROOT=f"{Path(synthetic_infos['train']).parent}/",
               PYTHONPATH=os.pathsep.join([str(REPO), str(tmp_path)]),
               OMP_NUM_THREADS='1', CUDA_VISIBLE_DEVICES='')
    cmd = [sys.executable, '-m', 'torch.distributed.run',
           '--nproc_per_node', str(WORLD_SIZE), '--master_addr', '127.0.0.1',
           '--master_port', str(_free_port()),
           '-m', 'iabev_plugin', 'train', str(config), '--launcher', 'pytorch',
           '--work-dir', str(work_dir)]
    proc = subprocess.run(cmd, cwd=str(tmp_path), env=env, capture_output=True,
                          text=True, timeout=TIMEOUT_S)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    logs = list(work_dir.glob('*/*.log'))
    assert len(logs) == 1            # rank 0 writes the log
    text = logs[0].read_text()
    assert 'Distributed launcher: pytorch' in text
    assert 'Distributed training: True' in text
    assert "backend='gloo'" in text or '"backend": "gloo"' in text or \
        "'backend': 'gloo'" in text
    # mmengine's "GPU number" is the world size.
    assert re.search(rf'GPU number: {WORLD_SIZE}\b', text)
    iters = re.findall(r'Iter\(train\) \[(\d+)/(\d+)\]', text)
    assert iters == [(str(i), str(ITERS)) for i in range(1, ITERS + 1)]
    ckpt = safe_torch_load(str(work_dir / f'iter_{ITERS}.pth'))
    assert ckpt['meta']['iter'] == ITERS
    assert all(torch.isfinite(v).all() for v in ckpt['state_dict'].values()
               if v.is_floating_point())
    # The wrapper was DDP and its prefix is stripped in the checkpoint.
    assert not any(k.startswith('module.') for k in ckpt['state_dict'])

    def dump(rank, tag):
        return torch.load(str(work_dir / f'rank{rank}_{tag}.pt'),
                          weights_only=True)
    init = [dump(r, 'init') for r in range(WORLD_SIZE)]
    assert init[0]['wrapper'] == 'MMDistributedDataParallel'
    previous = init[0]['params']
    for step in range(1, ITERS + 1):
        ranks = [dump(r, f'iter{step}') for r in range(WORLD_SIZE)]
        # different data on the two ranks (the distributed sampler) ...
        assert ranks[0]['samples'] != ranks[1]['samples'], step
        # ... and yet the same parameters, bit for bit (averaged gradients)
        params = [d['params'] for d in ranks]
        assert params[0].keys() == params[1].keys()
        for name in params[0]:
            assert torch.equal(params[0][name], params[1][name]), (step, name)
        # and the step changed them
        moved = sum(not torch.equal(params[0][k], previous[k])
                    for k in previous)
        assert moved > len(previous) // 2, (step, moved, len(previous))
        previous = params[0]


def test_cpu_distributed_with_nccl_is_a_clear_error():
    cfg = Config(dict(launcher='pytorch', env_cfg=dict(dist_cfg=dict(backend='nccl'))))
    with pytest.raises(ValueError, match='env_cfg.dist_cfg.backend=gloo'):
        prepare_distributed(cfg, cuda=False)


def test_the_backend_follows_the_device_unless_the_config_sets_one():
    unset = Config(dict(launcher='pytorch', env_cfg=dict(dist_cfg=dict())))
    assert choose_backend(unset, cuda=False) == 'gloo'
    assert choose_backend(unset, cuda=True) == 'nccl'
    assert choose_backend(Config(dict(launcher='pytorch')), cuda=True) == 'nccl'
    chosen = Config(dict(launcher='pytorch',
                         env_cfg=dict(dist_cfg=dict(backend='gloo'))))
    assert choose_backend(chosen, cuda=True) == 'gloo'
    # on CUDA the choice goes to mmengine's init_dist through the config
    prepare_distributed(unset, cuda=True)
    assert unset.env_cfg.dist_cfg.backend == 'nccl'
    assert 'model_wrapper_cfg' not in unset
    # our runtime sets no backend
    runtime = Config.fromfile(str(REPO / 'configs' / '_base_' /
                                  'default_runtime.py'))
    assert 'backend' not in runtime.env_cfg.dist_cfg


def test_non_distributed_config_is_left_alone():
    cfg = Config(dict(launcher='none', env_cfg=dict(dist_cfg=dict(backend='nccl'))))
    prepare_distributed(cfg)
    assert 'model_wrapper_cfg' not in cfg
