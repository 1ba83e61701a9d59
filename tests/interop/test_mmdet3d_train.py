"""mmdet3d's own ``tools/train.py`` trains our tiny IA-BEV from a user config
under ``default_scope='mmdet3d'``: 2 iterations and a val pass, in a fresh
interpreter (no conftest stand-in; the config's ``custom_imports`` and the
package's :mod:`iabev_plugin.compat.mmcv_lite` are all there is).

Without ``tools/train.py`` in the installed wheel (``mmdet3d/.mim/tools``),
the same run goes through mmengine's ``Runner.from_cfg``, which is what that
script does.
"""
import importlib.util
import math
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from iabev_plugin.engine import safe_torch_load

pytest.importorskip('mmdet3d', reason='make install-mmdet3d')

REPO = Path(__file__).resolve().parents[2]
TINY_IABEV = REPO / 'configs' / 'tests' / 'iabev_tiny_synthetic.py'
MMDET3D_DIR = Path(importlib.util.find_spec('mmdet3d').origin).parent
TRAIN_PY = MMDET3D_DIR / '.mim' / 'tools' / 'train.py'
ITERS = 2
TIMEOUT_S = 420
# what the README's mmdet3d section tells a user to write
USER_CONFIG = '''\
_base_ = ['{base}']
default_scope = 'mmdet3d'
custom_imports = dict(imports=['iabev_plugin', 'iabev_plugin.compat.mmcv_lite'],
                      allow_failed_imports=False)
train_cfg = dict(max_iters={iters}, val_interval={iters})
val_dataloader = dict(_delete_=True, **_base_.test_dataloader)
val_evaluator = _base_.test_evaluator
val_cfg = dict(_delete_=True, type='iabev.ValLoop')
'''
RUNNER_FROM_CFG = '''\
import sys
from mmengine.config import Config
from mmengine.runner import Runner
cfg = Config.fromfile(sys.argv[1])
cfg.work_dir = sys.argv[2]
Runner.from_cfg(cfg).train()
'''


def test_mmdet3d_train_py_runs_our_config(synthetic_infos, tmp_path):
    config = tmp_path / 'my_iabev_in_mmdet3d.py'
    config.write_text(USER_CONFIG.format(base=TINY_IABEV, iters=ITERS))
    work_dir = tmp_path / 'work'
    if TRAIN_PY.is_file():
        cmd = [sys.executable, '-m', 'iabev_plugin.compat.mmcv_lite',
               str(TRAIN_PY), str(config), '--work-dir', str(work_dir)]
    else:
        cmd = [sys.executable, '-c', RUNNER_FROM_CFG, str(config),
               str(work_dir)]
    env = dict(os.environ, PYTHONPATH=str(REPO), OMP_NUM_THREADS='1',
               IABEV_CPU_THREADS='1', CUDA_VISIBLE_DEVICES='',
               IABEV_TINY_DATA_ROOT=f"{synthetic_infos['root']}/",
               IABEV_TINY_INFO_ROOT=f"{Path(synthetic_infos['val']).parent}/")
    proc = subprocess.run(cmd, cwd=str(tmp_path), env=env,
                          capture_output=True, text=True, timeout=TIMEOUT_S)
    output = proc.stdout + proc.stderr
    assert proc.returncode == 0, output[-4000:]
    assert 'MmcvLiteOpUnavailable' not in output
    logs = list(work_dir.glob('*/*.log'))
    assert len(logs) == 1
    text = logs[0].read_text()
    assert "default_scope = 'mmdet3d'" in text
    iters = re.findall(r'Iter\(train\) \[(\d+)/(\d+)\]', text)
    assert iters == [(str(i), str(ITERS)) for i in range(1, ITERS + 1)]
    losses = [float(v) for v in re.findall(r'Iter\(train\).*? loss: ([\d.]+)',
                                           text)]
    assert len(losses) == ITERS and all(math.isfinite(v) for v in losses)
    # the val pass ran both of our metrics
    val = re.search(r'Iter\(val\) \[\d+/\d+\].*NuScenes/NDS: ([\d.]+).*'
                    r'depth/AbsRel: ([\d.]+)', text)
    assert val, text[-3000:]
    nds, abs_rel = map(float, val.groups())
    assert 0.0 <= nds <= 1.0 and abs_rel > 0.0
    # the model mmdet3d's runner built and trained is our IA-BEV
    state = safe_torch_load(str(work_dir / f'iter_{ITERS}.pth'))['state_dict']
    assert any(k.startswith('stereo.') for k in state)
    assert any(k.startswith('depth_net.decoders.') for k in state)
    assert all(torch.isfinite(v).all() for v in state.values()
               if v.is_floating_point())
