"""iabev_plugin.compat.mmcv_lite: mmdet3d 1.4 imports on mmcv-lite, and every
compiled op it stands for raises a clear error when called.

Run in a fresh interpreter (no conftest stand-in, no module imported before),
as a user's ``custom_imports`` would.
"""
import importlib.util
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
MISSING = [m for m in ('mmcv', 'mmdet', 'mmdet3d')
           if importlib.util.find_spec(m) is None]
pytestmark = pytest.mark.skipif(
    bool(MISSING), reason=f'{MISSING} not installed (make install-mmdet3d)')
TIMEOUT_S = 300
# ops that mmdet3d's CPU-incompatible parts need (rotated NMS / IoU, voxels,
# sparse conv, ball query): they must be among the stood-in ones
EXPECTED_OPS = {'nms_rotated', 'box_iou_rotated', 'hard_voxelize_forward',
                'dynamic_voxelize_forward', 'ball_query_forward',
                'iou3d_nms3d_forward'}

PROBE = r'''
import json, sys
import iabev_plugin, iabev_plugin.models, iabev_plugin.datasets
import iabev_plugin.evaluation, iabev_plugin.engine, iabev_plugin.visualization
before = 'mmcv._ext' in sys.modules          # our package alone: untouched
import iabev_plugin.compat.mmcv_lite as compat
import mmdet3d.engine, mmdet3d.utils, mmdet3d.models, mmdet3d.datasets
import mmdet3d.structures, mmdet3d.visualization
from mmcv.utils.ext_loader import check_ops_exist
from mmengine.utils.dl_utils import mmcv_full_available
ext = sys.modules['mmcv._ext']
errors = {}
for name in compat.requested_ops():
    try:
        getattr(ext, name)(1, x=2)
        errors[name] = None
    except compat.MmcvLiteOpUnavailable as exc:
        errors[name] = str(exc)
import mmcv.ops
try:
    import torch
    mmcv.ops.nms_rotated(torch.rand(3, 5), torch.rand(3), 0.5)
    via_mmcv = None
except compat.MmcvLiteOpUnavailable as exc:
    via_mmcv = str(exc)
print(json.dumps(dict(before=before, stand_in=compat.STAND_IN,
                      again=compat.install(), full=mmcv_full_available(),
                      ops_exist=check_ops_exist(), errors=errors,
                      via_mmcv=via_mmcv)))
'''


def test_mmdet3d_imports_and_every_stood_in_op_raises(tmp_path):
    env = dict(os.environ, PYTHONPATH=str(REPO), OMP_NUM_THREADS='1')
    proc = subprocess.run([sys.executable, '-c', PROBE], cwd=str(tmp_path),
                          env=env, capture_output=True, text=True,
                          timeout=TIMEOUT_S)
    assert proc.returncode == 0, proc.stderr[-3000:]
    out = json.loads(proc.stdout.strip().splitlines()[-1])
    assert out['before'] is False
    if not out['stand_in']:
        pytest.skip('a full (compiled) mmcv is installed: nothing stood in')
    assert out['again'] is True                 # idempotent
    # nothing takes the stand-in for a full mmcv
    assert out['full'] is False and out['ops_exist'] is False
    errors = out['errors']
    assert EXPECTED_OPS <= set(errors), sorted(EXPECTED_OPS - set(errors))
    assert len(errors) > 50
    for name, message in errors.items():
        assert message is not None, f'{name} did not raise'
        assert f'mmcv._ext.{name} is a compiled mmcv op' in message
        assert 'mmcv-lite has no compiled ops' in message
    assert out['via_mmcv'].startswith('mmcv._ext.nms_rotated is a compiled')


def test_run_script_through_the_module(tmp_path):
    """``python -m iabev_plugin.compat.mmcv_lite SCRIPT ARGS``: the script
    runs as ``__main__`` with its arguments and the stand-in in place."""
    script = tmp_path / 'probe.py'
    script.write_text(
        'import sys, mmdet3d.utils\n'
        'print(sys.argv[1:], sys.modules["mmcv._ext"].IS_STAND_IN)\n')
    env = dict(os.environ, PYTHONPATH=str(REPO), OMP_NUM_THREADS='1')
    proc = subprocess.run([sys.executable, '-m', 'iabev_plugin.compat.mmcv_lite',
                           str(script), 'a', '--b'], cwd=str(tmp_path),
                          env=env, capture_output=True, text=True,
                          timeout=TIMEOUT_S)
    assert proc.returncode == 0, proc.stderr[-3000:]
    lines = proc.stdout.strip().splitlines()
    if lines[-1].endswith('False'):
        pytest.skip('a full (compiled) mmcv is installed')
    assert lines[-1] == "['a', '--b'] True"
    missing = subprocess.run(
        [sys.executable, '-m', 'iabev_plugin.compat.mmcv_lite',
         str(tmp_path / 'absent.py')], cwd=str(tmp_path), env=env,
        capture_output=True, text=True, timeout=TIMEOUT_S)
    assert missing.returncode == 2
    assert 'absent.py' in missing.stderr and 'does not exist' in missing.stderr
