"""The console: in quiet mode mmengine's INFO lines (environment, config,
log lines) reach only the log file, warnings still reach the console, and
each training run / test pass shows one progress bar; verbose mode gives
mmengine's full output back."""
import logging
import re
import sys
import types
import uuid

import pytest
import torch
from mmengine.model import BaseModel

from iabev_plugin.engine import console
from iabev_plugin.engine.runner import CheckedRunner


@pytest.fixture(autouse=True)
def _restore_verbose():
    # the library defaults before (a command run in-process earlier in the
    # session, e.g. with --no-progress, leaves its choice) and after
    console.set_verbose(True)
    console.set_bars(True)
    yield
    console.set_verbose(True)
    console.set_bars(True)


class _Toy(BaseModel):
    def __init__(self):
        super().__init__()
        self.w = torch.nn.Parameter(torch.zeros(1))

    def forward(self, inputs, mode='loss'):
        x = torch.stack(list(inputs)).float()
        return dict(loss=((x - self.w) ** 2).mean())


def _runner(tmp_path, max_iters=3):
    data = [dict(inputs=torch.tensor(float(i))) for i in range(4)]
    loader = dict(dataset=data, batch_size=2,
                  sampler=dict(type='InfiniteSampler', shuffle=False),
                  collate_fn=dict(type='default_collate'))
    from mmengine.config import Config
    from mmengine.registry import MODELS
    MODELS.register_module('IabevConsoleToy', module=_Toy, force=True)
    return CheckedRunner.from_cfg(Config(dict(
        model=dict(type='IabevConsoleToy'), work_dir=str(tmp_path),
        train_dataloader=loader,
        optim_wrapper=dict(optimizer=dict(type='SGD', lr=0.1)),
        train_cfg=dict(by_epoch=False, max_iters=max_iters),
        default_hooks=dict(logger=dict(type='LoggerHook', interval=1),
                           checkpoint=None),
        log_processor=dict(by_epoch=False),
        # a name of its own: mmengine reuses the logger (and the stream it
        # was made with) of a runner built in the same second
        experiment_name=f'console_test_{uuid.uuid4().hex}',
        custom_hooks=[dict(type='iabev.ConsoleProgressHook', desc='toy')],
        default_scope='mmengine')))


def _log_text(runner):
    runner.logger.handlers[-1].flush()
    with open(runner.logger.log_file) as f:
        return f.read()


@pytest.mark.parametrize('verbose', [False, True])
def test_dumps_go_to_the_log_file_and_the_console_shows_one_bar(
        tmp_path, capsys, verbose):
    console.set_verbose(verbose)
    runner = _runner(tmp_path)
    runner.train()
    runner.logger.warning('a warning the user must see')
    out, err = capsys.readouterr()
    log = _log_text(runner)
    # the log file has everything in both modes
    for text in ('System environment', 'Config:', 'Iter(train) [3/3]',
                 'a warning the user must see'):
        assert text in log
    assert 'a warning the user must see' in out
    if verbose:
        assert 'System environment' in out and 'Iter(train) [3/3]' in out
        assert 'toy train' not in err          # mmengine's lines, no bar
    else:
        assert 'System environment' not in out and 'Config:' not in out
        assert 'Iter(train)' not in out
        bars = re.findall(r'toy train: *100%.*?3/3', err)
        assert bars, err
    # the model trained (the loop ran, the bar counted real iterations)
    assert runner.iter == 3 and float(runner.model.w.detach()) != 0.0


def test_filter_is_on_console_handlers_only_and_once(tmp_path):
    logger = logging.getLogger('iabev-test-console')
    stream = logging.StreamHandler()
    file = logging.FileHandler(tmp_path / 'x.log')
    logger.handlers[:] = [stream, file]
    console.filter_console(logger)
    console.filter_console(logger)
    assert sum(isinstance(f, console.ConsoleFilter)
               for f in stream.filters) == 1
    assert not file.filters
    info = logging.LogRecord('x', logging.INFO, __file__, 1, 'm', None, None)
    warn = logging.LogRecord('x', logging.WARNING, __file__, 1, 'm', None,
                             None)
    notice = logging.LogRecord('x', logging.WARNING, __file__, 1,
                               '"FileClient" will be deprecated in future.',
                               None, None)
    console.set_verbose(False)
    assert not stream.filter(info) and stream.filter(warn)
    assert not stream.filter(notice)
    console.set_verbose(True)
    assert stream.filter(info) and stream.filter(notice)
    file.close()


def test_bar_counts_test_passes_and_resumed_runs(capsys):
    console.set_verbose(False)
    hook = console.ConsoleProgressHook()
    runner = types.SimpleNamespace(
        work_dir='/tmp/work_dirs/demo/iabev', max_iters=10, iter=4,
        test_dataloader=[0, 1, 2], message_hub=None)
    with console.label('IA-BEV'):
        hook.before_train(runner)         # resumed at iteration 4
        for i in range(6):
            hook.after_train_iter(runner, i)
        hook.after_train(runner)
        hook.before_test_epoch(runner)
        for i in range(3):
            hook.after_test_iter(runner, i)
        hook.after_test_epoch(runner)
    err = capsys.readouterr().err
    assert re.search(r'IA-BEV train: *100%.*10/10', err), err
    assert re.search(r'IA-BEV test: *100%.*3/3', err), err
    # without a label: the work dir's name
    hook.before_test_epoch(runner)
    hook.after_test_epoch(runner)
    assert 'iabev test' in capsys.readouterr().err
    runner.work_dir = 'work_dirs/ablate/sbl_only/seed2'   # iabev ablate's
    hook.before_test_epoch(runner)
    hook.after_test_epoch(runner)
    assert 'sbl_only/seed2 test' in capsys.readouterr().err


def test_add_progress_hook_is_idempotent():
    from mmengine.config import Config
    cfg = Config(dict(custom_hooks=[dict(type='iabev.CPUThreadsHook')]))
    console.add_progress_hook(cfg)
    console.add_progress_hook(cfg)
    types_ = [h['type'] for h in cfg.custom_hooks]
    assert types_ == ['iabev.CPUThreadsHook', 'iabev.ConsoleProgressHook']


def test_no_bars_when_switched_off(capsys):
    console.set_verbose(False)
    console.set_bars(False)              # iabev demo --no-progress
    hook = console.ConsoleProgressHook(desc='x')
    runner = types.SimpleNamespace(work_dir='w', max_iters=2, iter=0,
                                   message_hub=None)
    hook.before_train(runner)
    hook.after_train_iter(runner, 0)
    hook.after_train(runner)
    assert 'x train' not in capsys.readouterr().err


def test_a_run_that_raises_ends_its_bar_before_the_error(tmp_path, capsys):
    """The error line of a failed run starts a line of its own (the CLI's
    one-line errors are found by their start)."""
    console.set_verbose(False)
    runner = _runner(tmp_path, max_iters=5)
    console.close_bars_on_error(runner)
    hook = next(h for h in runner.hooks
                if isinstance(h, console.ConsoleProgressHook))

    def boom(*a, **k):
        if runner.iter == 2:
            raise FloatingPointError('loss is nan')
    runner.model.register_forward_pre_hook(boom)
    with pytest.raises(FloatingPointError):
        runner.train()
    assert hook._bar is None                 # closed, not left open
    print('iabev train: error: loss is nan', file=sys.stderr)
    err = capsys.readouterr().err
    assert any(line.startswith('iabev train: error:')
               for line in err.splitlines()), err
