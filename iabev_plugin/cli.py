"""The ``iabev`` command (also ``python -m iabev_plugin``).

Each subcommand lives in :mod:`iabev_plugin.commands` as a module with
``add_parser(subparsers)`` (which sets ``func``) and is listed in ``COMMANDS``.

Bad input ends in one line on stderr, ``iabev COMMAND: error: MESSAGE``, and
exit code 2 (the message names the file, key or value; see
``docs/architecture.md``, "Validation"); SIGINT / SIGTERM end in one line and
exit code 128 + the signal number, after the command removed its partial
output.  ``IABEV_TRACEBACK=1`` (a boolean: 1/0, true/false, yes/no) shows
the traceback of an error instead.  Argument parsing, imports, a closed
output pipe (``iabev test ... | head``) and any unexpected exception are
inside the same boundary (:func:`main`).
"""
from __future__ import annotations

import argparse
import contextlib
import importlib
import os
import stat
import sys
from typing import List, Optional

COMMANDS = (
    'make_synthetic',
    'convert_instances',
    'create_data',
    'browse',
    'train',
    'test',
    'evaluate',
    'demo',
    'ablate',
    'diagnose_stereo',
    'export',
)

# What bad input raises: the message is meant for the user.  OSError covers
# a folder where a file was expected, permissions, a full disk (its message
# names the file); FloatingPointError a training run that diverged.
BAD_INPUT_ERRORS = (FileNotFoundError, ValueError, KeyError, OSError,
                    FloatingPointError)


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(
        prog='iabev', description='IA-BEV / BEVDepth on mmengine, pure PyTorch')
    sub = parser.add_subparsers(dest='command', metavar='COMMAND',
                                parser_class=_Parser)
    sub.required = True
    for name in COMMANDS:
        importlib.import_module(f'iabev_plugin.commands.{name}').add_parser(sub)
    return parser


def error_message(err: BaseException) -> str:
    """The one-line text of a bad-input error."""
    if isinstance(err, KeyError) and err.args:
        # str(KeyError) is the repr of its message (quoted); show the text.
        message = str(err.args[0])
    elif isinstance(err, OSError) and err.filename is not None \
            and err.strerror:
        message = f'{err.filename}: {err.strerror}'
    else:
        message = str(err) or type(err).__name__
    lines = [ln.strip() for ln in message.strip().splitlines() if ln.strip()]
    if any(ln.startswith('Original Traceback') for ln in lines):
        # re-raised from a data-loader worker: its first line names the
        # worker, its last line is the error (``ValueError: message``)
        text = lines[-1].split(': ', 1)[-1]
        return f'{text} ({lines[0].rstrip(".")})'
    return ' '.join(lines)


TRACEBACK_ENV = 'IABEV_TRACEBACK'
_TRUE = ('1', 'true', 'yes', 'on')
_FALSE = ('', '0', 'false', 'no', 'off')


class UsageError(Exception):
    """A command line argparse refuses (unknown flag, bad value, ...)."""

    def __init__(self, prog: str, message: str) -> None:
        super().__init__(message)
        self.prog = prog


class _Parser(argparse.ArgumentParser):
    """An ``ArgumentParser`` whose errors reach :func:`main`'s boundary as
    :class:`UsageError` (one line, exit 2) instead of exiting on the spot."""

    def error(self, message: str):   # type: ignore[override]
        raise UsageError(self.prog, message)

    def _get_value(self, action, arg_string):
        # every value of every flag / positional passes here, whatever its
        # ``type``: the one place that refuses a blank path (or name)
        # (a subcommand's strings are checked by its own parser)
        from iabev_plugin.utils.cli_args import check_not_blank
        if action.nargs not in (argparse.PARSER, argparse.REMAINDER):
            check_not_blank(action, arg_string)
        return super()._get_value(action, arg_string)


def traceback_requested(environ=None) -> bool:
    """``IABEV_TRACEBACK`` read as a boolean (1/0, true/false, yes/no, on/off).

    Raises:
        ValueError: any other value (so that a typo is not read as "no").
    """
    value = (os.environ if environ is None else environ).get(TRACEBACK_ENV, '')
    text = value.strip().lower()
    if text in _TRUE:
        return True
    if text in _FALSE:
        return False
    raise ValueError(f'{TRACEBACK_ENV}={value!r}: expected one of 1, 0, true, '
                     'false, yes, no, on, off')


class _QuietPipe:
    """``sys.stdout`` for a pipe whose reader may stop reading (``iabev test
    | head -2``): once the pipe is closed, the rest of the output (prints and
    log lines) goes to the null device, so the command finishes its work and
    returns its own exit code instead of failing in a ``print``."""

    def __init__(self, stream) -> None:
        self._stream = stream
        self.closed_by_reader = False

    def _silence(self) -> None:
        self.closed_by_reader = True
        devnull = os.open(os.devnull, os.O_WRONLY)
        try:
            os.dup2(devnull, self._stream.fileno())
        finally:
            os.close(devnull)

    def write(self, text: str) -> int:
        try:
            return self._stream.write(text)
        except BrokenPipeError:
            self._silence()
            return len(text)

    def flush(self) -> None:
        try:
            self._stream.flush()
        except BrokenPipeError:
            self._silence()
            with contextlib.suppress(BrokenPipeError):
                self._stream.flush()

    def __getattr__(self, name):
        return getattr(self._stream, name)


def _pipe_stdout() -> Optional[_QuietPipe]:
    """Install :class:`_QuietPipe` when stdout is a pipe."""
    try:
        mode = os.fstat(sys.stdout.fileno()).st_mode
    except (AttributeError, OSError, ValueError):
        return None      # not a real file (a test's capture, a closed fd)
    if not stat.S_ISFIFO(mode):
        return None
    wrapper = _QuietPipe(sys.stdout)
    sys.stdout = wrapper
    return wrapper


def _command_name(argv: Optional[List[str]]) -> str:
    """The subcommand in ``argv`` (for messages before parsing finished)."""
    names = {n.replace('_', '-') for n in COMMANDS}
    for arg in (sys.argv[1:] if argv is None else argv):
        if arg in names:
            return arg
    return ''


def main(argv: Optional[List[str]] = None) -> int:
    """Run ``iabev ARGV``; every failure ends here in one line on stderr.

    Exit codes: 0 done; 1 a command's own "not met" / an internal error;
    2 bad input or a bad command line; 128 + N stopped by signal N (130
    SIGINT, 143 SIGTERM).
    """
    from iabev_plugin.utils.signals import (Interrupted, interruption_of,
                                            signals_as_interrupt)
    prog = ' '.join(filter(None, ('iabev', _command_name(argv))))
    pipe = None
    console = sys.modules.get('iabev_plugin.engine.console')
    console_before = None if console is None else console.console_state()
    try:
        show_traceback = traceback_requested()
    except ValueError as err:
        print(f'{prog}: error: {err}', file=sys.stderr)
        return 2
    try:
        with signals_as_interrupt():
            pipe = _pipe_stdout()
            args = build_parser().parse_args(argv)
            prog = f'iabev {args.command}'
            code = int(args.func(args) or 0)
            sys.stdout.flush()
            return code
    except SystemExit as err:   # --help / --version (argparse prints them)
        with contextlib.suppress(BrokenPipeError):
            sys.stdout.flush()
        return err.code if isinstance(err.code, int) else 0
    except BaseException as err:  # noqa: B036 (sorted out right here)
        interrupt = interruption_of(err)
        if interrupt is None or isinstance(err, GeneratorExit):
            code = _report(err, prog, show_traceback)
            if code is None:
                raise
            return code
        if show_traceback and not isinstance(err, KeyboardInterrupt):
            raise
        # also when a library turned the interrupt into another error
        name = interrupt.signal_name if isinstance(interrupt, Interrupted) \
            else 'SIGINT'
        print(f'{prog}: interrupted by {name}; partial output removed',
              file=sys.stderr)
        return interrupt.exit_code if isinstance(interrupt, Interrupted) \
            else 130
    finally:
        # the console mode a command set (quiet, no bars) ends with it
        console = sys.modules.get('iabev_plugin.engine.console')
        if console is not None:
            console.restore_console_state(console_before)
        if pipe is not None:
            with contextlib.suppress(BrokenPipeError):
                pipe.flush()
            sys.stdout = pipe._stream


def _report(err: BaseException, prog: str, show_traceback: bool
            ) -> Optional[int]:
    """Print the one line of an error that is not an interruption and give
    the exit code; None: let it propagate (the traceback was asked for, or
    it is no ``Exception``)."""
    if show_traceback or not isinstance(err, Exception):
        return None
    if isinstance(err, UsageError):
        print(f'{err.prog}: error: {err} (see {err.prog} --help)',
              file=sys.stderr)
        return 2
    if isinstance(err, ImportError):
        # a missing optional dependency (onnx, the nuscenes-devkit, ...) or
        # a broken install: name the module, not a traceback
        print(f'{prog}: error: cannot import {err.name or "a module"}: {err} '
              '(is the package and its extra installed?)', file=sys.stderr)
        return 2
    if isinstance(err, BAD_INPUT_ERRORS):
        # Bad input: one clear line, no traceback (the message names the
        # file / key and what was expected).
        print(f'{prog}: error: {error_message(err)}', file=sys.stderr)
        return 2
    # a bug: still one line unless asked
    print(f'{prog}: internal error: {type(err).__name__}: '
          f'{error_message(err)} ({TRACEBACK_ENV}=1 shows the traceback)',
          file=sys.stderr)
    return 1


if __name__ == '__main__':
    sys.exit(main())
