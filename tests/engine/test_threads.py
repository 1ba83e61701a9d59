"""Threads from the free cores: the load measurement on /proc-format
counters, the choice, and the hook's effect on torch (restored after)."""
from types import SimpleNamespace

import pytest
import torch

from iabev_plugin.engine.threads import (PIN_VARIABLE, CPUThreadsHook,
                                         _read_proc_stat, _read_self_stat,
                                         choose_threads, others_busy_cores)


@pytest.fixture(autouse=True)
def _unpinned(monkeypatch):
    """These tests drive the load measurement: a suite run with the count
    pinned (``IABEV_CPU_THREADS=N make test`` / the numerics passes) would
    bypass it; the pin itself is tested with its own setenv below."""
    monkeypatch.delenv(PIN_VARIABLE, raising=False)


def test_reads_proc_stat_format(tmp_path):
    stat = tmp_path / 'stat'
    # user nice system idle iowait irq softirq steal guest guest_nice
    stat.write_text('cpu  100 5 50 800 20 3 2 0 7 0\ncpu0 1 2 3 4 5 6 7 8\n')
    busy, total = _read_proc_stat(str(stat))
    assert (busy, total) == (100 + 5 + 50 + 3 + 2, 980)   # guest is in user
    self_stat = tmp_path / 'self'
    # pid (comm with ) spaces) state ppid ... utime=14th stime=15th field
    fields = ['S'] + [str(i) for i in range(4, 14)] + ['70', '30'] + ['0'] * 30
    self_stat.write_text('42 (python a) b) ' + ' '.join(fields))
    assert _read_self_stat(str(self_stat)) == 100
    assert _read_self_stat() > 0            # this process, the real file
    busy1, total1 = _read_proc_stat()
    assert 0 <= busy1 <= total1


def test_others_busy_cores_subtracts_this_process():
    machine = iter([(1000, 4000), (1000 + 150, 4000 + 200)])
    own = iter([500, 550])
    # 2 cores, 200 jiffies over the window: 150 busy, 50 of them ours
    others = others_busy_cores(0.1, read_machine=lambda: next(machine),
                               read_self=lambda: next(own), num_cores=2,
                               sleep=lambda s: None)
    assert others == pytest.approx((150 - 50) / 200 * 2)


def test_others_busy_cores_unreadable_is_none():
    def broken():
        raise OSError('no /proc')
    assert others_busy_cores(0.1, read_machine=broken,
                             sleep=lambda s: None) is None


@pytest.mark.parametrize('others,available,expected', [
    (0.0, 2, 2), (0.2, 2, 2),          # background noise leaves both cores
    (0.3, 2, 1), (0.9, 2, 1), (1.0, 2, 1),
    (1.9, 2, 1),                       # never fewer than one
    (1.2, 4, 3), (1.3, 4, 2),          # 0.2 of a core is noise, 0.3 is not
    (None, 3, 3),                      # unknown load: as many as available
    (0.0, 1, 1)])
def test_choose_threads(others, available, expected):
    assert choose_threads(others, available) == expected


def _runner(iteration=0):
    infos = {}
    hub = SimpleNamespace(update_info=lambda k, v: infos.__setitem__(k, v))
    return SimpleNamespace(model=torch.nn.Linear(2, 2), iter=iteration,
                           message_hub=hub, infos=infos)


def test_hook_sets_the_free_cores_once_and_restores_after():
    before = torch.get_num_threads()
    loads = iter([0.95, 0.0])
    hook = CPUThreadsHook(max_threads=2, measure=lambda w: next(loads))
    runner = _runner()
    try:
        hook.before_train(runner)
        assert torch.get_num_threads() == 1
        assert runner.infos['cpu_threads'] == 1
        for i in range(200):              # 'at_start': no later choice
            hook.after_train_iter(runner, i)
        assert torch.get_num_threads() == 1 and len(hook.history) == 1
        hook.after_train(runner)
        assert torch.get_num_threads() == before
    finally:
        torch.set_num_threads(before)


def test_adaptive_hook_follows_the_load():
    before = torch.get_num_threads()
    loads = iter([0.0, 1.0, 0.0])
    hook = CPUThreadsHook(policy='adaptive', interval=10, max_threads=2,
                          measure=lambda w: next(loads))
    runner = _runner()
    try:
        hook.before_train(runner)
        assert torch.get_num_threads() == 2
        seen = []
        for i in range(20):
            runner.iter = i
            hook.after_train_iter(runner, i)
            seen.append(torch.get_num_threads())
        assert seen[:9] == [2] * 9 and seen[9:19] == [1] * 10 and seen[19] == 2
        assert [h[0] for h in hook.history] == [0, 10, 20]
    finally:
        torch.set_num_threads(before)


def test_hook_default_bound_is_torchs_count_and_gpu_models_are_left_alone():
    before = torch.get_num_threads()
    try:
        torch.set_num_threads(1)
        hook = CPUThreadsHook(measure=lambda w: 0.0)
        hook.before_train(_runner())
        assert hook.max_threads == 1 and torch.get_num_threads() == 1
        if torch.cuda.is_available():
            gpu = CPUThreadsHook(measure=lambda w: 1.0 / 0)
            runner = _runner()
            runner.model = runner.model.cuda()
            gpu.before_train(runner)        # never measures
            assert not gpu.history
    finally:
        torch.set_num_threads(before)


def test_bad_arguments_are_named():
    with pytest.raises(ValueError, match="policy must be 'at_start'"):
        CPUThreadsHook(policy='fast')
    with pytest.raises(ValueError, match='interval must be >= 1'):
        CPUThreadsHook(interval=0)


def test_environment_pins_the_count(monkeypatch):
    before = torch.get_num_threads()
    monkeypatch.setenv('IABEV_CPU_THREADS', '1')
    hook = CPUThreadsHook(max_threads=2, measure=lambda w: 1 / 0)   # unused
    try:
        hook.before_train(_runner())
        assert torch.get_num_threads() == 1 and hook.history[0][2] == 1
    finally:
        torch.set_num_threads(before)
    for bad in ('0', 'two', '-3'):
        monkeypatch.setenv('IABEV_CPU_THREADS', bad)
        with pytest.raises(ValueError, match='IABEV_CPU_THREADS'):
            CPUThreadsHook(max_threads=2).before_train(_runner())
    torch.set_num_threads(before)
