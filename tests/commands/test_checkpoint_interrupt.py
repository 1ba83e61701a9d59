"""Interrupts and a full disk while ``iabev train`` writes a checkpoint.

One subprocess runs four jobs of the tiny BEVDepth config (python and torch
start once), each ``iabev train`` through :func:`iabev_plugin.cli.main`:

A. one iteration, uninterrupted (``iter_1.pth``, ``last_checkpoint``);
B. ``--resume`` of A to two iterations, SIGTERM while ``iter_2.pth`` is
   being serialized (``torch.save`` meets an object whose pickling sends
   the signal: the interruption always lands inside the write);
C. a fresh run, SIGINT at the same place;
D. ``--resume`` of A with the file size limited (``RLIMIT_FSIZE``) below
   the checkpoint's size: the write of ``iter_2.pth`` fails half-way, as on
   a full disk;
E. ``--resume`` of A, SIGTERM while mmengine formats the config for the
   checkpoint's meta (yapf, seconds on these cores): mmengine's bare
   ``except`` turns the interrupt into a ``SyntaxError`` holding the whole
   config (the issue's "1,000 lines, exit 1").

Afterwards: exit codes 143 / 130 / 2 / 143, one line on stderr each, A's files
byte for byte unchanged, no checkpoint under a final name that is not
complete, and no temporary file left.  (mmengine 0.10.7 writes in place: D
left a truncated ``iter_2.pth``.)
"""
from __future__ import annotations

import hashlib
import json
import os
import re
import signal
import subprocess
import sys
from pathlib import Path

import pytest

import iabev_plugin

PACKAGE_ROOT = Path(iabev_plugin.__file__).resolve().parents[1]
TINY_CONFIG = str(PACKAGE_ROOT / 'configs' / 'tests' /
                  'bevdepth_tiny_synthetic.py')
# Below the tiny model's checkpoint (about 12 MB), above its logs.
FILE_SIZE_LIMIT = 2 * 2 ** 20

_SCRIPT = r'''
import json, os, resource, signal, sys, time
import mmengine.config.config as mm_config
import torch
torch.set_num_threads(1)
from iabev_plugin.cli import main

job = {'signal': None, 'format_signal': None}

def format_code(text, **kwargs):
    """yapf takes seconds here: the identity, which for job E sends the
    signal while formatting for a checkpoint."""
    frame = sys._getframe(1)
    while frame is not None and frame.f_code.co_name != 'save_checkpoint':
        frame = frame.f_back
    if frame is not None and job['format_signal'] is not None:
        os.kill(os.getpid(), job['format_signal'])
        time.sleep(0.5)
    return text, False
mm_config.FormatCode = format_code
real_save = torch.save

class Bomb:
    """Pickled inside the checkpoint: sends the job's signal mid-write."""
    def __reduce__(self):
        os.kill(os.getpid(), job['signal'])
        time.sleep(0.5)           # the handler runs at the next bytecode
        return (int, (0,))

def save(obj, f, *args, **kwargs):
    if job['signal'] is not None and isinstance(obj, dict) and 'meta' in obj:
        obj = dict(obj, zz_interrupt=Bomb())
    return real_save(obj, f, *args, **kwargs)
torch.save = save

codes = []
for sig, where, fsize, argv in json.loads(sys.argv[1]):
    time.sleep(1.1)      # mmengine names a run by its start second
    sig = getattr(signal, sig) if sig else None
    job['signal'] = sig if where == 'save' else None
    job['format_signal'] = sig if where == 'format' else None
    soft, hard = resource.getrlimit(resource.RLIMIT_FSIZE)
    if fsize:
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)   # EFBIG, not death
        resource.setrlimit(resource.RLIMIT_FSIZE, (fsize, hard))
    try:
        codes.append(main(argv))
    finally:
        resource.setrlimit(resource.RLIMIT_FSIZE, (soft, hard))
    sys.stderr.write('--- end of job\n')
print(json.dumps(codes))
'''


def _digest(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _top_files(folder: Path) -> dict:
    """Name -> SHA-256 of the work dir's checkpoint files (``*.pth``,
    ``last_checkpoint``) and hidden files (temporaries); the config dump and
    the run record say what the latest command asked for."""
    return {p.name: _digest(p) for p in sorted(folder.iterdir())
            if p.is_file() and (p.suffix == '.pth' or p.name.startswith('.')
                                or p.name == 'last_checkpoint')}


@pytest.fixture(scope='module')
def runs(synthetic_infos, tmp_path_factory):
    base = tmp_path_factory.mktemp('ckpt_interrupt')
    resumed, fresh = base / 'resumed', base / 'fresh'

    def train(work_dir, iters, *extra):
        return ['train', TINY_CONFIG, '--work-dir', str(work_dir),
                '--cfg-options', f'train_cfg.max_iters={iters}', *extra]
    jobs = [[None, None, 0, train(resumed, 1)],
            ['SIGTERM', 'save', 0, train(resumed, 2, '--resume')],
            ['SIGINT', 'save', 0, train(fresh, 2)],
            [None, None, FILE_SIZE_LIMIT, train(resumed, 2, '--resume')],
            ['SIGTERM', 'format', 0, train(resumed, 2, '--resume')]]
    env = dict(os.environ, PYTHONPATH=str(PACKAGE_ROOT), OMP_NUM_THREADS='1',
               IABEV_CPU_THREADS='1',
               IABEV_TINY_DATA_ROOT=f"{synthetic_infos['root']}/",
               IABEV_TINY_INFO_ROOT=f"{Path(synthetic_infos['train']).parent}/")
    env.pop('IABEV_TRACEBACK', None)
    # A's files, recorded from inside the run: job A ends before B starts,
    # so the script is run in two parts
    first = subprocess.run([sys.executable, '-c', _SCRIPT,
                            json.dumps(jobs[:1])], cwd=base, env=env,
                           capture_output=True, text=True, timeout=600)
    assert first.returncode == 0, first.stderr[-3000:]
    after_a = _top_files(resumed)
    proc = subprocess.run([sys.executable, '-c', _SCRIPT,
                           json.dumps(jobs[1:])], cwd=base, env=env,
                          capture_output=True, text=True, timeout=600)
    return dict(proc=proc, after_a=after_a, resumed=resumed, fresh=fresh)


# a line of the training run's progress bar (engine/console.py; on stderr,
# closed before the error line is printed): progress, not an error
_BAR = re.compile(r'^.* train: +\d+%\|')


def _job_errors(stderr: str) -> list:
    """The stderr lines of each job (mmengine logs go to stdout) but the
    progress bar's."""
    jobs = stderr.split('--- end of job\n')[:-1]
    return [[ln for ln in j.strip().splitlines()
             if ln.strip() and not _BAR.match(ln)] for j in jobs]


def test_interrupt_and_full_disk_during_a_checkpoint_write(runs):
    proc = runs['proc']
    assert proc.returncode == 0, proc.stderr[-3000:]
    codes = json.loads(proc.stdout.strip().splitlines()[-1])
    assert codes == [128 + signal.SIGTERM, 128 + signal.SIGINT, 2,
                     128 + signal.SIGTERM]
    assert 'Traceback' not in proc.stderr
    term, intr, disk, term_format = _job_errors(proc.stderr)
    assert term_format == term
    assert term == ['iabev train: interrupted by SIGTERM; partial output '
                    'removed']
    assert intr == ['iabev train: interrupted by SIGINT; partial output '
                    'removed']
    assert len(disk) == 1 and disk[0].startswith('iabev train: error: ') \
        and 'File too large' in disk[0], disk


def test_nothing_partial_is_left_and_the_earlier_run_is_unchanged(runs):
    after_a = runs['after_a']
    assert {'iter_1.pth', 'last_checkpoint'} <= set(after_a)
    # B, D and E did not complete iteration 2's checkpoint: A's files are as
    # they were (last_checkpoint still names iter_1.pth), nothing else
    assert _top_files(runs['resumed']) == after_a
    assert (runs['resumed'] / 'last_checkpoint').read_text().endswith(
        'iter_1.pth')
    fresh = _top_files(runs['fresh'])
    assert not [n for n in fresh if n.endswith('.pth') or
                n == 'last_checkpoint'], fresh
    for folder in (runs['resumed'], runs['fresh']):
        hidden = [p.name for p in folder.iterdir() if p.name.startswith('.')]
        assert hidden == [], hidden
