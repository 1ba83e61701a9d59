"""``iabev train`` / ``iabev test`` end to end on the tiny BEVDepth config.

The CLI runs in-process (``iabev_plugin.cli.main``).  Two things keep that
fast and sound:

* mmengine formats the config with yapf five times per run (log, dump,
  visualizer, checkpoint meta), several seconds on the shared cores; the
  tests replace the formatter by the identity (the text stays valid Python,
  only its layout changes) - nothing the tests check depends on it;
* mmengine names a run (logger, message hub, visualizer singletons) by its
  config name and a timestamp in whole seconds, so two runs in one process
  must not start in the same second (``_run_cli`` waits for the next one).
"""
import copy
import json
import math
import re
import time
from pathlib import Path

import numpy as np
import pytest
import torch

import iabev_plugin  # noqa: F401
from iabev_plugin.cli import main
from iabev_plugin.engine import safe_torch_load

REPO = Path(__file__).resolve().parents[2]
TINY_CONFIG = str(REPO / 'configs' / 'tests' / 'bevdepth_tiny_synthetic.py')
TOTAL_ITERS = 6      # > one epoch of the 4 training samples
CUT_ITERS = 3        # the interrupted run stops here; the resumed run re-creates
                     # the data iterator across the epoch boundary
NUM_TEST_SAMPLES = 4
_last_end = [0.0]


def _run_cli(argv, builds_runner=True):
    """``iabev ARGV`` in-process; a call that may build a Runner starts in a
    later second than the previous such call ended."""
    if not builds_runner:
        return main([str(a) for a in argv])
    while int(time.time()) <= int(_last_end[0]):
        time.sleep(0.05)
    try:
        return main([str(a) for a in argv])
    finally:
        _last_end[0] = time.time()


@pytest.fixture(scope='module', autouse=True)
def tiny_env(synthetic_infos):
    """The tiny config pointed at the session's synthetic world, one thread
    (speed and bitwise-reproducible reductions), identity config formatter."""
    import mmengine.config.config as mm_config
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv('IABEV_TINY_DATA_ROOT', f"{synthetic_infos['root']}/")
        mp.setenv('IABEV_TINY_INFO_ROOT', f"{Path(synthetic_infos['train']).parent}/")
        mp.setattr(mm_config, 'FormatCode', lambda text, **kw: (text, False))
        yield
    torch.set_num_threads(threads)


@pytest.fixture(scope='module')
def trained(tmp_path_factory):
    """An uninterrupted run of TOTAL_ITERS iterations."""
    work_dir = tmp_path_factory.mktemp('train_full')
    rc = _run_cli(['train', TINY_CONFIG, '--work-dir', work_dir,
                   '--cfg-options', f'train_cfg.max_iters={TOTAL_ITERS}'])
    assert rc == 0
    return work_dir


def _scalars(work_dir: Path) -> list:
    """Training records of ``vis_data/scalars.json`` of every run in the dir."""
    rows = []
    for path in sorted(work_dir.glob('*/vis_data/scalars.json')):
        rows += [json.loads(line) for line in path.read_text().splitlines()]
    return [r for r in rows if 'loss' in r]


def test_train_writes_checkpoint_and_log(trained):
    ckpt = trained / f'iter_{TOTAL_ITERS}.pth'
    assert ckpt.is_file()
    assert (trained / 'last_checkpoint').read_text().strip() == str(ckpt)
    state = safe_torch_load(str(ckpt))
    assert state['meta']['iter'] == TOTAL_ITERS
    assert any(k.startswith('depth_net.') for k in state['state_dict'])
    assert all(torch.isfinite(v).all() for v in state['state_dict'].values()
               if v.is_floating_point())
    logs = list(trained.glob('*/*.log'))
    assert len(logs) == 1
    text = logs[0].read_text()
    lines = re.findall(r'Iter\(train\) \[(\d+)/(\d+)\].*?\bloss: ([\d.]+).*?'
                       r'loss_depth: ([\d.]+)', text)
    assert [int(i) for i, _, _, _ in lines] == list(range(1, TOTAL_ITERS + 1))
    assert all(int(n) == TOTAL_ITERS for _, n, _, _ in lines)
    # The log's numbers are the recorded scalars (4 decimals in the log).
    rows = _scalars(trained)
    assert [r['iter'] for r in rows] == list(range(1, TOTAL_ITERS + 1))
    for (_, _, loss, depth), row in zip(lines, rows):
        assert math.isfinite(row['loss']) and row['loss'] > row['loss_depth'] > 0
        assert float(loss) == pytest.approx(row['loss'], abs=1e-4)
        assert float(depth) == pytest.approx(row['loss_depth'], abs=1e-4)


def _parse_metrics(stdout: str) -> dict:
    out = {}
    for line in stdout.splitlines():
        match = re.fullmatch(r'(\S+/\S+)\s+(\S+)', line.strip())
        if match:
            out[match.group(1)] = float(match.group(2))
    return out


def _independent_depth_metrics(tiny_cfg_path: str, ckpt: Path):
    """AbsRel and pixel count of the checkpoint's expected depth on the test
    split, computed here: model + data built by hand, numpy formula."""
    from mmengine.config import Config
    from mmengine.dataset import pseudo_collate
    from mmengine.registry import DefaultScope
    from iabev_plugin.registry import DATASETS, MODELS
    cfg = Config.fromfile(tiny_cfg_path)
    with DefaultScope.overwrite_default_scope('iabev'):
        model = MODELS.build(copy.deepcopy(cfg.model))
        model.load_state_dict(safe_torch_load(str(ckpt))['state_dict'])
        model.eval()
        dataset = DATASETS.build(copy.deepcopy(cfg.test_dataloader.dataset))
        total, count = 0.0, 0
        for i in range(len(dataset)):
            data = model.data_preprocessor(pseudo_collate([dataset[i]]), False)
            with torch.no_grad():
                sample = model(**data, mode='predict')[0]
            pred = sample.pred_depth.double().numpy()
            gt = sample.gt_depth.double().numpy()
            valid = gt > 0
            total += (np.abs(pred[valid] - gt[valid]) / gt[valid]).sum()
            count += int(valid.sum())
    return len(dataset), total / count, count


def test_test_command_reports_metrics(trained, capsys):
    ckpt = trained / f'iter_{TOTAL_ITERS}.pth'
    capsys.readouterr()
    rc = _run_cli(['test', TINY_CONFIG, ckpt, '--work-dir', trained / 'test'])
    assert rc == 0
    metrics = _parse_metrics(capsys.readouterr().out)
    for key in ('NuScenes/mAP', 'NuScenes/NDS', 'depth/AbsRel'):
        assert key in metrics, sorted(metrics)
    assert 0.0 <= metrics['NuScenes/mAP'] <= 1.0
    # NDS from its parts (nuScenes: (5 mAP + sum of 5 clipped TP scores) / 10).
    tp = [metrics[f'NuScenes/m{e}'] for e in ('ATE', 'ASE', 'AOE', 'AVE', 'AAE')]
    nds = (5 * metrics['NuScenes/mAP'] + sum(1 - min(1.0, e) for e in tp)) / 10
    assert metrics['NuScenes/NDS'] == pytest.approx(nds, abs=2e-4)
    num, abs_rel, pixels = _independent_depth_metrics(TINY_CONFIG, ckpt)
    assert num == NUM_TEST_SAMPLES
    assert metrics['depth/num_pixels'] == pixels > 0
    assert metrics['depth/AbsRel'] == pytest.approx(abs_rel, abs=1e-4)


def _error_line(capsys, command: str) -> str:
    err = capsys.readouterr().err
    lines = [ln for ln in err.splitlines() if ln.startswith(f'iabev {command}: error:')]
    assert len(lines) == 1, err
    return lines[0]


def test_bad_cfg_option_key_is_a_one_line_error(capsys, tmp_path):
    # An unknown path, and an argument the named module does not take: both
    # refused before anything is built, with the likely intended key.
    rc = _run_cli(['train', TINY_CONFIG, '--work-dir', tmp_path,
                   '--cfg-options', 'train_cfg.max_itres=2'], builds_runner=False)
    assert rc == 2
    line = _error_line(capsys, 'train')
    assert 'train_cfg.max_itres' in line and 'max_iters' in line
    rc = _run_cli(['train', TINY_CONFIG, '--work-dir', tmp_path,
                   '--cfg-options', 'model.depth_net.mid_chanels=8'],
                  builds_runner=False)
    assert rc == 2
    line = _error_line(capsys, 'train')
    assert "'mid_chanels'" in line and 'DepthNet' in line and 'mid_channels' in line
    rc = _run_cli(['train', TINY_CONFIG, '--work-dir', tmp_path,
                   '--cfg-options', 'model.bbox_head.separate_head.head_cnv=8'],
                  builds_runner=False)
    assert rc == 2
    assert 'head_cnv' in _error_line(capsys, 'train')
    assert not list(tmp_path.iterdir())


def test_typo_in_a_module_argument_names_the_argument(capsys, tmp_path):
    """A typo inside the model part of a config file (not an override) is
    found when the Runner builds the model: one line naming it."""
    config = tmp_path / 'typo.py'
    config.write_text(f'_base_ = [{TINY_CONFIG!r}]\n'
                      'model = dict(depth_net=dict(mid_chanels=8))\n')
    rc = _run_cli(['train', config, '--work-dir', tmp_path / 'work'])
    assert rc == 2
    line = _error_line(capsys, 'train')
    assert 'DepthNet' in line and "'mid_chanels'" in line
    assert not list((tmp_path / 'work').glob('*.pth'))


def test_missing_checkpoint_names_the_file(capsys, tmp_path):
    missing = tmp_path / 'nope' / 'iter_9.pth'
    assert _run_cli(['test', TINY_CONFIG, missing], builds_runner=False) == 2
    assert str(missing) in _error_line(capsys, 'test')
    assert _run_cli(['train', TINY_CONFIG, '--work-dir', tmp_path,
                     '--resume', missing], builds_runner=False) == 2
    assert str(missing) in _error_line(capsys, 'train')
    assert _run_cli(['train', str(tmp_path / 'no_config.py')],
                    builds_runner=False) == 2
    assert 'no_config.py' in _error_line(capsys, 'train')


def test_resume_reproduces_the_uninterrupted_run(trained, tmp_path):
    """Train CUT_ITERS, resume to TOTAL_ITERS: the same weights, optimizer
    state and per-iteration losses as the uninterrupted run, bit for bit up
    to float noise (dropout included: ``IterationSeedHook``)."""
    assert _run_cli(['train', TINY_CONFIG, '--work-dir', tmp_path,
                     '--cfg-options', f'train_cfg.max_iters={CUT_ITERS}']) == 0
    assert (tmp_path / f'iter_{CUT_ITERS}.pth').is_file()
    assert _run_cli(['train', TINY_CONFIG, '--work-dir', tmp_path, '--resume',
                     '--cfg-options', f'train_cfg.max_iters={TOTAL_ITERS}']) == 0
    full = safe_torch_load(str(trained / f'iter_{TOTAL_ITERS}.pth'))
    resumed = safe_torch_load(str(tmp_path / f'iter_{TOTAL_ITERS}.pth'))
    assert full['state_dict'].keys() == resumed['state_dict'].keys()
    for key, value in full['state_dict'].items():
        other = resumed['state_dict'][key]
        if value.is_floating_point():
            torch.testing.assert_close(other, value, atol=1e-6, rtol=0, msg=key)
        else:
            assert torch.equal(other, value), key
    moments = zip(full['optimizer']['state'].values(),
                  resumed['optimizer']['state'].values())
    for a, b in moments:
        torch.testing.assert_close(b['exp_avg'], a['exp_avg'], atol=1e-6, rtol=0)
    full_rows = {r['iter']: r for r in _scalars(trained)}
    resumed_rows = {r['iter']: r for r in _scalars(tmp_path)}
    assert sorted(resumed_rows) == list(range(1, TOTAL_ITERS + 1))
    for it in range(1, TOTAL_ITERS + 1):
        for key in ('loss', 'loss_depth', 'lr'):
            assert resumed_rows[it][key] == pytest.approx(full_rows[it][key],
                                                          rel=1e-6), (it, key)


def test_amp_flag_picks_the_wrapper_the_device_supports():
    from mmengine.config import Config

    from iabev_plugin.commands.train import apply_amp
    base = dict(optim_wrapper=dict(type='AutocastOptimWrapper', dtype='bfloat16',
                                   enabled=True, optimizer=dict(type='AdamW')))
    cpu = Config(base)
    apply_amp(cpu, cuda=False)
    assert cpu.optim_wrapper.type == 'iabev.AutocastOptimWrapper'
    assert cpu.optim_wrapper.dtype == 'auto'
    gpu = Config(base)
    apply_amp(gpu, cuda=True)
    assert gpu.optim_wrapper.type == 'mmengine.AmpOptimWrapper'
    assert 'enabled' not in gpu.optim_wrapper
    assert gpu.optim_wrapper.optimizer.type == 'AdamW'
