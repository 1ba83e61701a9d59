"""SIGTERM / SIGKILL / SIGINT during ``make-synthetic`` and ``create-data``.

The commands run in a subprocess that sends the signal to itself at a
chosen point of the work (a patched function counts its calls), so the
interruption always lands mid-render / mid-conversion.  Afterwards:

* SIGTERM / SIGINT: exit code 128 + signal, one line on stderr, no
  traceback, what was there before unchanged, no partial or hidden output;
* SIGKILL (no cleanup can run): the hidden temporary world is there, and
  the next run removes it (for create-data the leftovers of a killed writer
  are made in-process: the cleanup goes by their names and process id);
* a re-run leaves exactly the output of an uninterrupted run (byte for
  byte) and nothing else.

One subprocess runs both SIGTERM jobs (the CLI returns from a SIGTERM, so
the process goes on to the next job): python and torch start once.
"""
from __future__ import annotations

import hashlib
import json
import os
import signal
import subprocess
import sys
from pathlib import Path
from typing import Dict, List, Tuple

import pytest

import iabev_plugin
from iabev_plugin.cli import main

PACKAGE_ROOT = Path(iabev_plugin.__file__).resolve().parents[1]
WORLD = ['--scenes', '2', '--samples-per-scene', '2', '--cams', '2',
         '--image-size', '32', '64', '--no-progress']
RENDER = 'iabev_plugin.datasets.synthetic.generator:camera_frame'
CONVERT = 'iabev_plugin.datasets.converters.nuscenes_converter:_sample_info'

# Runs the jobs [[MODULE:ATTR, N, SIGNAL, ARGV], ...] one after the other:
# ``iabev ARGV`` with MODULE.ATTR patched so that its N-th call sends SIGNAL
# to the process; prints the exit codes (JSON) on stdout.
_SCRIPT = r'''
import importlib, json, os, signal, sys
from iabev_plugin.cli import main
codes = []
for target, n, sig, argv in json.loads(sys.argv[1]):
    module_name, attr = target.rsplit(':', 1)
    module = importlib.import_module(module_name)
    original, calls = getattr(module, attr), [0]
    def counted(*args, _n=n, _sig=getattr(signal, sig), _orig=original,
                _calls=calls, **kwargs):
        _calls[0] += 1
        if _calls[0] == _n:
            os.kill(os.getpid(), _sig)
        return _orig(*args, **kwargs)
    setattr(module, attr, counted)
    codes.append(main(argv))
    setattr(module, attr, original)
print(json.dumps(codes))
'''


def _interrupted(jobs: List[Tuple[str, int, str, List]], cwd: Path):
    env = dict(os.environ, PYTHONPATH=str(PACKAGE_ROOT), OMP_NUM_THREADS='1')
    env.pop('IABEV_TRACEBACK', None)
    jobs = [[t, n, s, [str(a) for a in argv]] for t, n, s, argv in jobs]
    return subprocess.run([sys.executable, '-c', _SCRIPT, json.dumps(jobs)],
                          cwd=cwd, env=env, capture_output=True, text=True,
                          timeout=300)


def _tree(root: Path) -> Dict[str, str]:
    """Relative path -> SHA-1 of every file (and '<dir>' of folders)."""
    return {p.relative_to(root).as_posix():
            hashlib.sha1(p.read_bytes()).hexdigest() if p.is_file() else '<dir>'
            for p in sorted(root.rglob('*'))}


def _interrupt_line(command: str, sig: str) -> str:
    return f'iabev {command}: interrupted by {sig}; partial output removed'


def _make_world(out: Path, seed: int, *extra: str) -> None:
    assert main(['make-synthetic', '--out', str(out), '--seed', str(seed),
                 *WORLD, *extra]) == 0


@pytest.fixture(scope='module')
def reference(synthetic_root, tmp_path_factory) -> Dict[str, Path]:
    """Uninterrupted outputs: the ``WORLD`` of seed 3, the session world's
    infos."""
    ref = tmp_path_factory.mktemp('reference')
    _make_world(ref / 'world', 3)
    assert main(['create-data', 'nuscenes', '--root', str(synthetic_root),
                 '--out', str(ref / 'infos'), '--no-progress']) == 0
    return {'world': ref / 'world', 'infos': ref / 'infos'}


@pytest.fixture(scope='module')
def sigterm_runs(synthetic_root, tmp_path_factory) -> dict:
    """SIGTERM while ``make-synthetic --overwrite`` renders the 5th camera
    image (an older world is in place), then while ``create-data`` converts
    the 3rd sample (infos of an earlier run are in place)."""
    ms, cd = (tmp_path_factory.mktemp(n) for n in ('sigterm_ms', 'sigterm_cd'))
    _make_world(ms / 'world', 4)
    (cd / 'infos').mkdir()
    for split in ('train', 'val'):
        (cd / 'infos' / f'nuscenes_infos_{split}.pkl').write_bytes(b'old')
    before = {'ms': _tree(ms), 'cd': _tree(cd)}
    ms_argv = ['make-synthetic', '--out', ms / 'world', '--seed', '3',
               '--overwrite', *WORLD]
    cd_argv = ['create-data', 'nuscenes', '--root', synthetic_root, '--out',
               cd / 'infos', '--no-progress']
    proc = _interrupted([(RENDER, 5, 'SIGTERM', ms_argv),
                         (CONVERT, 3, 'SIGTERM', cd_argv)], ms)
    return dict(proc=proc, ms=ms, cd=cd, before=before, ms_argv=ms_argv,
                cd_argv=cd_argv)


def test_sigterm_exits_cleanly_with_one_line(sigterm_runs):
    proc = sigterm_runs['proc']
    assert proc.returncode == 0, proc.stderr
    assert json.loads(proc.stdout.strip().splitlines()[-1]) == \
        [128 + signal.SIGTERM] * 2
    assert 'Traceback' not in proc.stderr
    assert proc.stderr.strip().splitlines() == [
        _interrupt_line('make-synthetic', 'SIGTERM'),
        _interrupt_line('create-data', 'SIGTERM')]


def test_sigterm_during_make_synthetic_then_rerun(sigterm_runs, reference):
    ms = sigterm_runs['ms']
    assert _tree(ms) == sigterm_runs['before']['ms']   # the old world, nothing else
    assert main([str(a) for a in sigterm_runs['ms_argv']]) == 0
    assert [p.name for p in ms.iterdir()] == ['world']
    assert _tree(ms / 'world') == _tree(reference['world'])


def test_sigterm_during_create_data_then_rerun(sigterm_runs, reference):
    cd = sigterm_runs['cd']
    assert _tree(cd) == sigterm_runs['before']['cd']   # the old infos, no temporaries
    assert main([str(a) for a in sigterm_runs['cd_argv']]) == 0
    assert _tree(cd / 'infos') == _tree(reference['infos'])


def test_sigkill_during_make_synthetic_is_cleaned_by_the_next_run(
        tmp_path, reference):
    out = tmp_path / 'world'
    proc = _interrupted([(RENDER, 5, 'SIGKILL',
                          ['make-synthetic', '--out', out, '--seed', '3', *WORLD])],
                        tmp_path)
    assert proc.returncode == -signal.SIGKILL
    left = [p.name for p in tmp_path.iterdir()]
    assert len(left) == 1 and left[0].startswith('.world.tmp-'), left
    assert any((tmp_path / left[0]).rglob('*.jpg'))     # it was mid-render
    _make_world(out, 3)
    assert [p.name for p in tmp_path.iterdir()] == ['world']
    assert _tree(out) == _tree(reference['world'])


def test_sigint_during_make_synthetic(tmp_path, monkeypatch, capsys):
    """In-process: the CLI's handler turns SIGINT into a clean exit and puts
    the previous handler back."""
    import iabev_plugin.datasets.synthetic.generator as gen
    original, calls = gen.camera_frame, []

    def counted(*args, **kwargs):
        calls.append(1)
        if len(calls) == 3:
            os.kill(os.getpid(), signal.SIGINT)
        return original(*args, **kwargs)
    monkeypatch.setattr(gen, 'camera_frame', counted)
    handler = signal.getsignal(signal.SIGINT)
    capsys.readouterr()
    assert main(['make-synthetic', '--out', str(tmp_path / 'w'), *WORLD]) == 130
    assert capsys.readouterr().err.strip() == _interrupt_line('make-synthetic',
                                                              'SIGINT')
    assert list(tmp_path.iterdir()) == []
    assert signal.getsignal(signal.SIGINT) is handler


def _dead_pid() -> int:
    proc = subprocess.Popen([sys.executable, '-c', 'pass'])
    proc.wait()
    return proc.pid


def test_leftovers_of_a_killed_create_data_are_cleaned(tmp_path, synthetic_root,
                                                      reference):
    """The temporaries of a writer that is gone (named as ``atomic_paths``
    names them) go on the next run; those of a writer still running stay."""
    from iabev_plugin.utils.io import atomic_paths
    out = tmp_path / 'infos'
    targets = [out / f'nuscenes_infos_{s}.pkl' for s in ('train', 'val')]
    with pytest.raises(KeyboardInterrupt):
        with atomic_paths(targets) as tmps:
            names = [t.name for t in tmps]
            raise KeyboardInterrupt
    dead, alive = _dead_pid(), os.getppid()
    for name in names:
        (out / name.replace(f'.{os.getpid()}.', f'.{dead}.')).write_bytes(b'cut')
    running = out / names[0].replace(f'.{os.getpid()}.', f'.{alive}.')
    running.write_bytes(b'being written')
    assert main(['create-data', 'nuscenes', '--root', str(synthetic_root),
                 '--out', str(out), '--no-progress']) == 0
    assert running.read_bytes() == b'being written'
    running.unlink()
    assert _tree(out) == _tree(reference['infos'])
