"""The ``iabev`` command (also ``python -m iabev_plugin``).

Each subcommand lives in :mod:`iabev_plugin.commands` as a module with
``add_parser(subparsers)`` (which sets ``func``) and is listed in ``COMMANDS``.
"""
from __future__ import annotations

import argparse
import importlib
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
    'export',
)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog='iabev', description='IA-BEV / BEVDepth on mmengine, pure PyTorch')
    sub = parser.add_subparsers(dest='command', metavar='COMMAND')
    sub.required = True
    for name in COMMANDS:
        importlib.import_module(f'iabev_plugin.commands.{name}').add_parser(sub)
    return parser


def main(argv: Optional[List[str]] = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except (FileNotFoundError, ValueError, KeyError) as err:
        # Bad input: one clear line, no traceback (the message names the
        # file / key and what was expected).
        # str(KeyError) is the repr of its message (quoted); show the text.
        message = err.args[0] if isinstance(err, KeyError) and err.args else err
        print(f'iabev {args.command}: error: {message}', file=sys.stderr)
        return 2


if __name__ == '__main__':
    sys.exit(main())
