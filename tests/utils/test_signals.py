"""SIGINT / SIGTERM as an exception, and held back over renames that
belong together (iabev_plugin.utils.signals)."""
import os
import signal

import pytest

from iabev_plugin.utils import signals
from iabev_plugin.utils.signals import (Interrupted, deferred_signals,
                                        interruption_of, signals_as_interrupt)


def test_a_signal_waits_for_the_end_of_a_deferred_block(tmp_path):
    done = []
    with pytest.raises(Interrupted) as info:
        with signals_as_interrupt():
            with deferred_signals():
                os.kill(os.getpid(), signal.SIGTERM)
                # the handler would raise here without the block
                (tmp_path / 'a').write_text('moved aside')
                (tmp_path / 'b').write_text('moved into place')
                done.append(True)
            done.append('never: the handler raises when the block ends')
    assert done == [True] and info.value.exit_code == 143
    assert sorted(p.name for p in tmp_path.iterdir()) == ['a', 'b']


def test_interruption_of_looks_through_other_errors():
    try:
        with signals_as_interrupt():
            try:
                os.kill(os.getpid(), signal.SIGINT)
            except BaseException:
                raise SyntaxError('a library that catches everything')
    except SyntaxError as err:
        found = interruption_of(err)
    assert isinstance(found, Interrupted) and found.exit_code == 130
    # an error with no interrupt in its chain, raised after the handler
    # ran (a library swallowed the interrupt): the received signal counts
    assert interruption_of(ValueError('x')).signum == signal.SIGINT
    signals.RECEIVED.clear()
    assert interruption_of(ValueError('x')) is None


def test_an_interrupt_during_the_world_swap_leaves_the_new_world(tmp_path,
                                                                 monkeypatch):
    """SIGTERM between moving the old world aside and renaming the new one
    into place: the new world is in place, the old one is gone, nothing
    hidden is left (before, the interrupt left neither)."""
    from iabev_plugin.datasets.synthetic import generator as gen
    old, new = tmp_path / 'world', tmp_path / '.world.tmp-1-abcdef12'
    for folder, text in ((old, 'old'), (new, 'new')):
        folder.mkdir()
        (folder / 'f').write_text(text)
    real_replace, calls = os.replace, []

    def replace(src, dst):
        calls.append(dst)
        real_replace(src, dst)
        if len(calls) == 1:       # the old world moved aside
            os.kill(os.getpid(), signal.SIGTERM)
    monkeypatch.setattr(gen.os, 'replace', replace)
    with pytest.raises(Interrupted):
        with signals_as_interrupt():
            gen._swap_into_place(new, old)
    assert len(calls) == 2
    assert [p.name for p in tmp_path.iterdir()] == ['world']
    assert (old / 'f').read_text() == 'new'
