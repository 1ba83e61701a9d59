"""Atomic writes and the cleanup of leftovers of killed writers."""
import os
import subprocess
import sys

import pytest

from iabev_plugin.utils.io import (atomic_paths, atomic_write, pid_alive,
                                   remove_stale_temporaries, temp_file_pattern)


def _dead_pid():
    proc = subprocess.Popen([sys.executable, '-c', 'pass'])
    proc.wait()
    return proc.pid


def test_temporaries_of_dead_writers_are_removed_on_the_next_write(tmp_path):
    dead = _dead_pid()
    assert not pid_alive(dead) and pid_alive(os.getpid())
    stale = tmp_path / f'.a.json.{dead}.x1y2z3.tmp'
    old_style = tmp_path / '.a.json.k3j4h5g6.tmp'       # no pid: older version
    alive = tmp_path / f'.a.json.{os.getppid()}.abc.tmp'  # a writer still running
    other = tmp_path / f'.b.json.{dead}.abc.tmp'          # another target
    for p in (stale, old_style, alive, other):
        p.write_text('partial')
    with atomic_write(tmp_path / 'a.json') as f:
        f.write('{}')
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(
        ['a.json', alive.name, other.name])
    assert remove_stale_temporaries(tmp_path, temp_file_pattern('b.json')) == [other]


def test_atomic_paths_rename_all_or_none(tmp_path):
    a, b = tmp_path / 'a.pkl', tmp_path / 'b.pkl'
    a.write_text('old a')
    b.write_text('old b')
    with pytest.raises(KeyboardInterrupt):
        with atomic_paths([a, b]) as (ta, tb):
            ta.write_text('new a')
            raise KeyboardInterrupt        # e.g. SIGTERM while writing b
    assert (a.read_text(), b.read_text()) == ('old a', 'old b')
    assert sorted(p.name for p in tmp_path.iterdir()) == ['a.pkl', 'b.pkl']
    with atomic_paths([a, b]) as (ta, tb):
        ta.write_text('new a')
        tb.write_text('new b')
    assert (a.read_text(), b.read_text()) == ('new a', 'new b')
    assert sorted(p.name for p in tmp_path.iterdir()) == ['a.pkl', 'b.pkl']
