"""Checked command-line values (iabev_plugin.utils.cli_args)."""
import argparse

import pytest

from iabev_plugin.utils.cli_args import (UniqueValues, check_not_blank,
                                         float_in, int_in)


def test_int_in():
    parse = int_in(1, 6)
    assert parse('1') == 1 and parse('6') == 6
    for bad, shown in (('0', '0'), ('7', '7'), ('2.5', "'2.5'"), ('x', "'x'")):
        with pytest.raises(argparse.ArgumentTypeError,
                           match=rf'expected an integer \[1, 6\], got {shown}'):
            parse(bad)
    assert int_in(0)('123456') == 123456
    with pytest.raises(argparse.ArgumentTypeError, match='>= 0, got -1'):
        int_in(0)('-1')


def test_float_in_refuses_non_finite_and_out_of_range():
    parse = float_in(0.05, 8.0)
    assert parse('0.05') == 0.05 and parse('8') == 8.0
    for bad in ('inf', '-inf', 'nan', '0.001', '8.5', 'abc'):
        with pytest.raises(argparse.ArgumentTypeError,
                           match=r'a finite number \[0.05, 8.0\]'):
            parse(bad)
    positive = float_in(0.0, low_open=True)
    assert positive('1e-9') == 1e-9
    with pytest.raises(argparse.ArgumentTypeError, match='> 0.0, got 0$'):
        positive('0')


def test_unique_values():
    class Stop(Exception):
        pass

    class Parser(argparse.ArgumentParser):
        def error(self, message):
            raise Stop(message)
    p = Parser()
    p.add_argument('--seeds', type=int, nargs='+', action=UniqueValues)
    assert p.parse_args(['--seeds', '0', '1', '2']).seeds == [0, 1, 2]
    with pytest.raises(Stop, match='--seeds: 0, 1 given more than once'):
        p.parse_args(['--seeds', '0', '1', '0', '1', '1'])


def test_check_not_blank():
    action = argparse.Action(['--out'], 'out')
    for good in ('x', ' x ', '.', '0'):
        check_not_blank(action, good)
    for bad in ('', ' ', '\t\n'):
        with pytest.raises(argparse.ArgumentError,
                           match=r'argument --out: expected a non-empty '
                                 r'value, got'):
            check_not_blank(action, bad)
