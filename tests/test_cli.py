"""The CLI's one-line errors (iabev_plugin.cli): one boundary for argument
parsing, imports, closed pipes, interrupts and unexpected errors."""
import os
import subprocess
import sys
from pathlib import Path

import pytest

import iabev_plugin
from iabev_plugin.cli import error_message, main, traceback_requested


def test_error_message_is_one_line():
    assert error_message(KeyError('a.json: lacks "x"')) == 'a.json: lacks "x"'
    assert error_message(PermissionError(13, 'Permission denied', '/r/o')) == \
        '/r/o: Permission denied'
    assert error_message(ValueError('a\nb')) == 'a b'
    # re-raised by torch's DataLoader from a worker process
    worker = ValueError(
        'Caught ValueError in DataLoader worker process 1.\n'
        'Original Traceback (most recent call last):\n'
        '  File "x.py", line 3, in f\n    raise ValueError(m)\n'
        'ValueError: seg.json: images[a.jpg][0]: RLE runs cover 5 pixels\n')
    assert error_message(worker) == ('seg.json: images[a.jpg][0]: RLE runs cover '
                                     '5 pixels (Caught ValueError in DataLoader '
                                     'worker process 1)')


def test_traceback_on_request(tmp_path, monkeypatch, capsys):
    argv = ['convert-instances', str(tmp_path / 'no.json'), '--images',
            str(tmp_path / 'no.json'), '--out', str(tmp_path / 'o.json')]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.startswith('iabev convert-instances: error: ') and 'no.json' in err
    monkeypatch.setenv('IABEV_TRACEBACK', '1')
    with pytest.raises(FileNotFoundError, match='no.json'):
        main(argv)


# ------------------------------------------------------- the error boundary
PACKAGE_ROOT = Path(iabev_plugin.__file__).resolve().parents[1]


def test_iabev_traceback_is_a_boolean(tmp_path, monkeypatch, capsys):
    for value, expected in (('1', True), ('true', True), ('YES', True),
                            ('on', True), ('0', False), ('false', False),
                            ('no', False), ('', False), (' Off ', False)):
        assert traceback_requested({'IABEV_TRACEBACK': value}) is expected
    assert traceback_requested({}) is False
    argv = ['convert-instances', str(tmp_path / 'no.json'), '--images',
            str(tmp_path / 'no.json'), '--out', str(tmp_path / 'o.json')]
    monkeypatch.setenv('IABEV_TRACEBACK', '0')     # "0" was read as "show"
    assert main(argv) == 2
    assert capsys.readouterr().err.startswith('iabev convert-instances: error:')
    monkeypatch.setenv('IABEV_TRACEBACK', 'maybe')
    assert main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["iabev convert-instances: error: IABEV_TRACEBACK='maybe': "
                   'expected one of 1, 0, true, false, yes, no, on, off']


# Every command that takes --cfg-options, with what it needs before them.
_CFG_COMMANDS = {
    'train': ['train', 'c.py'],
    'test': ['test', 'c.py', 'k.pth'],
    'browse': ['browse', 'c.py', '--out', 'x.png'],
    'demo': ['demo'],
    'ablate': ['ablate'],
    'diagnose-stereo': ['diagnose-stereo', 'c.py', 'k.pth'],
    'export': ['export', 'c.py', 'k.pth', '--out', 'o'],
}


@pytest.mark.parametrize('command', sorted(_CFG_COMMANDS))
@pytest.mark.parametrize('item, expected', [
    ('x', "--cfg-options: expected KEY=VALUE, got 'x'"),
    ('=1', "--cfg-options: expected KEY=VALUE, got '=1'"),
    ('a=[1,2', "--cfg-options: 'a=[1,2': unbalanced [] brackets"),
    ('a=1,2]', "--cfg-options: 'a=1,2]': unbalanced [] brackets"),
    # mmengine's parser recursed without end on this one
    ('a=(1,[2)]', "--cfg-options: 'a=(1,[2)]': mismatched brackets"),
])
def test_cfg_options_errors_are_one_line_in_every_command(command, item,
                                                          expected, capsys):
    """Parsed during argument parsing, inside the boundary (mmengine's plain
    DictAction failed an assert with a traceback)."""
    assert main(_CFG_COMMANDS[command] + ['--cfg-options', item]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(f'iabev {command}: error: '), err
    assert expected in err[0]


def test_usage_errors_are_one_line(capsys):
    for argv, expected in ((['nope'], "iabev: error: argument COMMAND: "
                            "invalid choice: 'nope'"),
                           (['train'], 'iabev train: error: the following '
                            'arguments are required: config'),
                           (['make-synthetic', '--out', 'x', '--bogus'],
                            'iabev: error: unrecognized arguments: --bogus')):
        assert main(argv) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith(expected), err


def test_unexpected_errors_and_import_errors_are_one_line(monkeypatch, capsys,
                                                          tmp_path):
    import iabev_plugin.commands.convert_instances as ci

    def bug(args):
        raise RuntimeError('index out of range\nsecond line')
    argv = ['convert-instances', 'r.json', '--images', 'i.json', '--out',
            str(tmp_path / 'o.json')]
    monkeypatch.setattr(ci, 'run', bug)
    # the parser keeps the function it was built with: rebuild it per call
    assert main(argv) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ['iabev convert-instances: internal error: RuntimeError: '
                   'index out of range second line (IABEV_TRACEBACK=1 shows '
                   'the traceback)']

    def missing(args):
        raise ModuleNotFoundError("No module named 'onnx'", name='onnx')
    monkeypatch.setattr(ci, 'run', missing)
    assert main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(
        "iabev convert-instances: error: cannot import onnx"), err
    monkeypatch.setenv('IABEV_TRACEBACK', 'yes')
    with pytest.raises(ModuleNotFoundError):
        main(argv)


# Runs ``iabev make-synthetic`` with stdout a pipe nobody reads any more (as
# in ``iabev test ... | head -2`` once head has exited); the command logs
# through a handler made during the run, like mmengine's logger.
_CLOSED_PIPE = r'''
import logging, os, sys
r, w = os.pipe()
os.close(r)
os.dup2(w, 1)
import iabev_plugin.commands.make_synthetic as ms
from iabev_plugin.cli import main
original = ms.run
def logged(args):
    log = logging.getLogger('run')
    log.addHandler(logging.StreamHandler(sys.stdout))
    log.setLevel(logging.INFO)
    for i in range(3):
        log.info('line %d of the log', i)
    print('x' * 100000)              # more than a pipe holds
    return original(args)
ms.run = logged
code = main(sys.argv[1:])
sys.stderr.write(f'exit {code}\n')
sys.exit(code)
'''


def test_a_closed_output_pipe_is_not_an_error(tmp_path):
    env = dict(os.environ, PYTHONPATH=str(PACKAGE_ROOT), OMP_NUM_THREADS='1')
    env.pop('IABEV_TRACEBACK', None)
    proc = subprocess.run(
        [sys.executable, '-c', _CLOSED_PIPE, 'make-synthetic', '--out',
         str(tmp_path / 'w'), '--scenes', '1', '--samples-per-scene', '1',
         '--cams', '1', '--image-size', '32', '64', '--no-progress'],
        capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    assert proc.stderr.strip().splitlines() == ['exit 0']   # no logging errors
    assert (tmp_path / 'w' / 'synthetic_world.json').is_file()


def test_an_interrupt_that_a_library_turned_into_another_error(monkeypatch,
                                                              capsys,
                                                              tmp_path):
    """mmengine's ``Config.pretty_text`` catches everything raised while yapf
    formats the config (a SIGTERM during a checkpoint's meta) and raises a
    ``SyntaxError`` holding the whole config: still exit 143, one line."""
    import signal

    import iabev_plugin.commands.convert_instances as ci
    from iabev_plugin.utils.signals import Interrupted

    def formats(args):
        try:
            raise Interrupted(signal.SIGTERM)
        except:  # noqa: E722  (as mmengine does)
            raise SyntaxError('Failed to format the config file, please '
                              'check the syntax of: \n' + 'x = 1\n' * 1000)
    monkeypatch.setattr(ci, 'run', formats)
    assert main(['convert-instances', 'r.json', '--images', 'i.json',
                 '--out', str(tmp_path / 'o.json')]) == 143
    assert capsys.readouterr().err.strip().splitlines() == [
        'iabev convert-instances: interrupted by SIGTERM; partial output '
        'removed']


def _value_arguments():
    """``(argv prefix, action)`` of every flag / positional that takes a
    value, in every (nested) subcommand of the real parser: a flag added
    later is in this list without anyone writing it down."""
    import argparse

    from iabev_plugin.cli import build_parser

    found = []

    def walk(parser, prefix):
        for action in parser._actions:
            if isinstance(action, argparse._SubParsersAction):
                for name, sub in action.choices.items():
                    walk(sub, prefix + [name])
            elif action.nargs != 0 and not isinstance(
                    action, argparse._HelpAction):
                found.append((prefix, action))
    walk(build_parser(), [])
    return found


_VALUE_ARGUMENTS = _value_arguments()


def test_the_value_argument_list_holds_every_path_flag():
    """A guard on the generator below: it sees the subcommands' path flags
    (nested ``create-data nuscenes`` included)."""
    names = {(' '.join(p), a.option_strings[0] if a.option_strings else a.dest)
             for p, a in _VALUE_ARGUMENTS}
    for expected in (('make-synthetic', '--out'), ('create-data nuscenes',
                     '--root'), ('train', 'config'), ('train', '--resume'),
                     ('test', 'checkpoint'), ('evaluate', '--infos'),
                     ('export', '--out'), ('ablate', '--data-dir'),
                     ('diagnose-stereo', '--ann-file'), ('demo', '--data-root'),
                     ('browse', '--out'), ('convert-instances', '--images')):
        assert expected in names, expected
    assert len({p[0] for p, _ in _VALUE_ARGUMENTS}) == 11


@pytest.mark.parametrize('blank', ['', '   '])
@pytest.mark.parametrize(
    'prefix, action', _VALUE_ARGUMENTS,
    ids=[' '.join(p + [a.option_strings[0] if a.option_strings else a.dest])
         for p, a in _VALUE_ARGUMENTS])
def test_a_blank_value_is_refused_for_every_argument(prefix, action, blank,
                                                     capsys):
    """``--out ''`` made make-synthetic write its world into the current
    folder (``Path('')`` is '.'): every value of every argument, paths first
    of all, is refused when blank, in one line naming the argument."""
    if action.option_strings:
        count = action.nargs if isinstance(action.nargs, int) else 1
        argv = prefix + [action.option_strings[0]] + [blank] * count
        shown = action.option_strings[0]
    else:
        # earlier positionals get a placeholder, this one the blank
        positionals = [a for p, a in _VALUE_ARGUMENTS
                       if p == prefix and not a.option_strings]
        before = positionals[:positionals.index(action)]
        argv = prefix + ['x.py'] * len(before) + [blank]
        shown = action.metavar or action.dest
    assert main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    assert err[0].startswith(f"iabev {' '.join(prefix)}: error: argument "
                             f'{shown}: expected a non-empty value, got '
                             f'{blank!r}'), err


def test_console_state_does_not_outlive_an_in_process_command(
        tmp_path, capsys, monkeypatch):
    """``demo`` switches the console to quiet mode without bars before it
    checks its paths; a second in-process call (or library use after it)
    must not inherit that."""
    from iabev_plugin.engine import console
    before = console.console_state()
    assert before['verbose'] and before['bars']
    calls = []
    real = console.set_bars

    def spy(enabled):
        calls.append(enabled)
        real(enabled)
    import iabev_plugin.commands.demo as demo
    monkeypatch.setattr(demo, 'set_bars', spy)
    same = str(tmp_path / 'w')
    assert main(['demo', '--no-progress', '--work-dir', same,
                 '--data-root', same]) == 2
    assert calls == [False]          # the command did switch it off ...
    assert 'iabev demo: error: ' in capsys.readouterr().err
    assert console.console_state() == before     # ... and it ended with it
    assert console.is_verbose()
