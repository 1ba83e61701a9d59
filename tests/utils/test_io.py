"""Atomic writes and the cleanup of leftovers of killed writers."""
import os
import re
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


# ------------------------------------------------------------ modes, fsync
@pytest.fixture
def umask_027():
    old = os.umask(0o027)
    yield
    os.umask(old)


def _mode(path):
    return os.stat(path).st_mode & 0o777


def test_outputs_get_the_umask_mode_not_the_temporary_one(tmp_path, umask_027):
    """mkstemp / mkdtemp make 0600 / 0700: info files, synthetic_world.json,
    parity.json and ablate outputs were unreadable to the group."""
    from iabev_plugin.utils.io import make_temporary_dir
    with atomic_write(tmp_path / 'a.json') as f:
        f.write('{}')
    with atomic_paths([tmp_path / 'b.pkl', tmp_path / 'c.pkl']) as tmps:
        for t in tmps:
            t.write_bytes(b'x')
    folder = make_temporary_dir(tmp_path, '.d.tmp-')
    plain = tmp_path / 'plain'
    plain.write_text('x')                 # what open() gives under the umask
    assert _mode(plain) == 0o640
    assert [_mode(tmp_path / n) for n in ('a.json', 'b.pkl', 'c.pkl')] == \
        [0o640] * 3
    assert _mode(folder) == 0o750


def test_atomic_write_fsyncs_before_the_rename(tmp_path, monkeypatch):
    """The content reaches the disk before the final name exists (a full disk
    fails the write, not a later read)."""
    import iabev_plugin.utils.io as io_mod
    target = tmp_path / 'a.json'
    seen = []
    real_fsync = os.fsync

    def fsync(fd):
        seen.append(target.exists())
        return real_fsync(fd)
    monkeypatch.setattr(io_mod.os, 'fsync', fsync)
    with atomic_write(target) as f:
        f.write('{}')
    assert seen and seen[0] is False and target.read_text() == '{}'


def test_a_failed_fsync_leaves_the_old_file_and_no_temporary(tmp_path,
                                                             monkeypatch):
    import errno
    import iabev_plugin.utils.io as io_mod
    target = tmp_path / 'a.json'
    target.write_text('old')

    def full(fd):
        raise OSError(errno.ENOSPC, 'No space left on device')
    monkeypatch.setattr(io_mod.os, 'fsync', full)
    with pytest.raises(OSError, match='No space'):
        with atomic_write(target) as f:
            f.write('new')
    assert [p.name for p in tmp_path.iterdir()] == ['a.json']
    assert target.read_text() == 'old'


# ------------------------------------------------------- inputs vs outputs
def test_an_output_that_is_contains_or_lies_in_an_input_is_refused(tmp_path):
    from iabev_plugin.utils.io import check_outputs_apart
    data = tmp_path / 'data'
    data.mkdir()
    results = data / 'results.json'
    results.write_text('{}')
    (tmp_path / 'link').symlink_to(data)
    os.link(results, tmp_path / 'hard.json')
    refused = {
        str(results): 'is',
        str(tmp_path / 'link' / 'results.json'): 'is',        # via a link
        str(data / '..' / 'data' / 'results.json'): 'is',     # via ..
        str(tmp_path / 'hard.json'): 'is',                    # a hard link
        str(tmp_path): 'contains',
        str(tmp_path / 'link'): 'contains',
        str(data / 'results.json' / 'x'): 'lies inside',
    }
    for out, relation in refused.items():
        with pytest.raises(ValueError, match=f'--out {re.escape(out)} '
                           f'{relation} the results file'):
            check_outputs_apart({'--out': out}, {'results file': results})
    for out in (data / 'other.json', tmp_path / 'data2', tmp_path / 'dat'):
        check_outputs_apart({'--out': out}, {'results file': results,
                                             'nothing': None})


def test_file_name_parts(tmp_path):
    from iabev_plugin.utils.io import check_file_name_part
    assert check_file_name_part('nuscenes', '--prefix') == 'nuscenes'
    for bad in ('../x', 'a/b', '', '.hidden', '..', 'a\\b'):
        with pytest.raises(ValueError, match='--prefix'):
            check_file_name_part(bad, '--prefix')
