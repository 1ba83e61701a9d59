"""Checked command-line values: every number a flag brings in is checked
where it enters (argparse ``type=`` / ``action=``), so a bad value ends in
one line naming the flag and the accepted range, before any work starts.

``int_in(low, high)`` and ``float_in(low, high)`` make argparse types;
``UniqueValues`` refuses a list flag with repeated values (``--seeds 0 0``
would count one run twice).  :func:`check_not_blank` refuses an empty or
whitespace-only value of any flag or positional: the ``iabev`` parser
(``iabev_plugin.cli._Parser``) applies it to every value of every
subcommand, so no path flag can take ``''`` (which ``Path('')`` reads as the
current folder) however it is declared.
"""
from __future__ import annotations

import argparse
import math
from typing import Callable, Optional


def check_not_blank(action: argparse.Action, text: str) -> None:
    """Raise ``argparse.ArgumentError`` naming ``action`` when ``text`` is
    empty or only whitespace (an empty ``--out`` would write into the
    current folder, an empty class name would match nothing)."""
    if isinstance(text, str) and not text.strip():
        raise argparse.ArgumentError(
            action, f'expected a non-empty value, got {text!r}')


def _range_text(low, high, low_open: bool = False) -> str:
    if low is not None and high is not None:
        return f'{"(" if low_open else "["}{low}, {high}]'
    if low is not None:
        return f'{">" if low_open else ">="} {low}'
    if high is not None:
        return f'<= {high}'
    return 'any'


def int_in(low: Optional[int] = None, high: Optional[int] = None
           ) -> Callable[[str], int]:
    """An argparse type: an integer in ``[low, high]`` (None: unbounded)."""
    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(
                f'expected an integer {_range_text(low, high)}, got {text!r}'
            ) from None
        if (low is not None and value < low) or \
                (high is not None and value > high):
            raise argparse.ArgumentTypeError(
                f'expected an integer {_range_text(low, high)}, got {value}')
        return value
    parse.__name__ = 'integer'
    return parse


def float_in(low: Optional[float] = None, high: Optional[float] = None,
             low_open: bool = False) -> Callable[[str], float]:
    """An argparse type: a finite number in ``[low, high]`` (``(low, high]``
    with ``low_open``); NaN and infinities are refused."""
    def parse(text: str) -> float:
        what = f'a finite number {_range_text(low, high, low_open)}'
        try:
            value = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(
                f'expected {what}, got {text!r}') from None
        if not math.isfinite(value) or \
                (low is not None and (value <= low if low_open
                                      else value < low)) or \
                (high is not None and value > high):
            raise argparse.ArgumentTypeError(f'expected {what}, got {text}')
        return value
    parse.__name__ = 'number'
    return parse


class UniqueValues(argparse.Action):
    """``nargs='+'`` whose values must all differ."""

    def __call__(self, parser, namespace, values, option_string=None):
        seen, repeated = set(), []
        for value in values:
            if value in seen and value not in repeated:
                repeated.append(value)
            seen.add(value)
        if repeated:
            parser.error(f'argument {option_string or self.dest}: '
                         f'{", ".join(map(str, repeated))} given more than '
                         'once (each value counts once: a repeated seed '
                         'would report one run as two)')
        setattr(namespace, self.dest, values)
