"""The ``iabev`` command (also ``python -m iabev_plugin``).

Each subcommand lives in :mod:`iabev_plugin.commands` as a module with
``add_parser(subparsers)`` (which sets ``func``) and is listed in ``COMMANDS``.

Bad input ends in one line on stderr, ``iabev COMMAND: error: MESSAGE``, and
exit code 2 (the message names the file, key or value; see
``docs/architecture.md``, "Validation"); SIGINT / SIGTERM end in one line and
exit code 128 + the signal number, after the command removed its partial
output.  ``IABEV_TRACEBACK=1`` shows the traceback of an error instead.
"""
from __future__ import annotations

import argparse
import importlib
import os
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
    parser = argparse.ArgumentParser(
        prog='iabev', description='IA-BEV / BEVDepth on mmengine, pure PyTorch')
    sub = parser.add_subparsers(dest='command', metavar='COMMAND')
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


def main(argv: Optional[List[str]] = None) -> int:
    from iabev_plugin.utils.signals import Interrupted, signals_as_interrupt
    args = build_parser().parse_args(argv)
    try:
        with signals_as_interrupt():
            return int(args.func(args) or 0)
    except KeyboardInterrupt as err:
        name = err.signal_name if isinstance(err, Interrupted) else 'SIGINT'
        print(f'iabev {args.command}: interrupted by {name}; partial output '
              'removed', file=sys.stderr)
        return err.exit_code if isinstance(err, Interrupted) else 130
    except BAD_INPUT_ERRORS as err:
        if os.environ.get('IABEV_TRACEBACK'):
            raise
        # Bad input: one clear line, no traceback (the message names the
        # file / key and what was expected).
        print(f'iabev {args.command}: error: {error_message(err)}',
              file=sys.stderr)
        return 2


if __name__ == '__main__':
    sys.exit(main())
