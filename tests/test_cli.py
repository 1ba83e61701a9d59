"""The CLI's one-line errors (iabev_plugin.cli)."""
import pytest

from iabev_plugin.cli import error_message, main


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
