"""The shared validation layer (iabev_plugin.utils.validation)."""
import json
import pickle

import numpy as np
import pytest
import torch
from pycocotools import mask as mask_utils

from iabev_plugin.utils.validation import (check_number, check_output_dir,
                                           check_output_file, check_rle,
                                           load_state_dict_checked,
                                           read_checkpoint, read_json,
                                           read_pickle, rle_run_lengths)


def _runs(mask):
    """Reference run lengths (column-major, zeros first)."""
    flat = mask.T.ravel()
    edges = np.flatnonzero(np.diff(flat)) + 1
    runs = np.diff(np.concatenate([[0], edges, [flat.size]]))
    return np.concatenate([[0], runs]) if flat[0] else runs


def test_rle_run_lengths_match_pycocotools():
    rng = np.random.default_rng(0)
    for t in range(200):
        h, w = rng.integers(1, 70, 2)
        mask = rng.random((h, w)) < rng.random() if t % 2 else \
            np.zeros((h, w), bool)
        if t % 2 == 0:
            mask[rng.integers(0, h):, rng.integers(0, w):] = True
        rle = mask_utils.encode(np.asfortranarray(mask.astype(np.uint8)))
        runs = rle_run_lengths(rle['counts'].decode())
        np.testing.assert_array_equal(runs, _runs(mask))
        assert check_rle({'size': [int(h), int(w)],
                          'counts': rle['counts'].decode()}, 'x') == (h, w)


def test_check_rle_names_what_is_wrong():
    mask = np.zeros((4, 6), np.uint8)
    mask[1:3, 2:5] = 1
    good = mask_utils.encode(np.asfortranarray(mask))['counts'].decode()
    short = mask_utils.encode(np.asfortranarray(mask[:3]))['counts'].decode()
    where = 'f.json: images[a.jpg][2]'
    with pytest.raises(ValueError, match=r'a\.jpg\]\[2\]: RLE runs cover 18 pixels.*24'):
        check_rle({'size': [4, 6], 'counts': short}, where)
    with pytest.raises(ValueError, match=r"character '~' at position 1"):
        check_rle({'size': [4, 6], 'counts': '0~'}, where)
    with pytest.raises(ValueError, match='middle of a number'):
        check_rle({'size': [4, 6], 'counts': good + 'o'}, where)   # 'o' = more
    with pytest.raises(ValueError, match='positive integers'):
        check_rle({'size': [4, -6], 'counts': good}, where)
    with pytest.raises(ValueError, match=r'differs from the image size \[5, 6\]'):
        check_rle({'size': [4, 6], 'counts': good}, where, image_hw=(5, 6))
    with pytest.raises(ValueError, match='COCO RLE dict'):
        check_rle([[1, 2, 3]], where)


def test_check_number():
    assert check_number(0.5, 'x', 0, 1) == 0.5
    for bad in (float('nan'), float('inf'), 'a', None, True, 2.0):
        with pytest.raises(ValueError, match='score'):
            check_number(bad, 'score', 0, 1)


def test_output_paths(tmp_path):
    f = tmp_path / 'f'
    f.write_text('x')
    assert check_output_dir(tmp_path / 'new' / 'deep') == tmp_path / 'new' / 'deep'
    with pytest.raises(ValueError, match=r'/f is a file, expected a folder'):
        check_output_dir(f)
    with pytest.raises(ValueError, match=r'/f is a file, so no folder'):
        check_output_dir(f / 'a' / 'b')
    with pytest.raises(ValueError, match='is a folder, expected a file'):
        check_output_file(tmp_path)
    with pytest.raises(ValueError, match=r'/f is a file, not a folder'):
        check_output_file(f / 'x.json')
    assert f.read_text() == 'x' and not (tmp_path / 'new').exists()


def test_read_json_and_pickle_name_the_file(tmp_path):
    good = tmp_path / 'good.json'
    good.write_text(json.dumps({'a': [1, 2]}))
    assert read_json(good) == {'a': [1, 2]}
    cut = tmp_path / 'cut.json'
    cut.write_text(good.read_text()[:8])
    with pytest.raises(ValueError, match=r'cut\.json is not valid JSON.*line 1'):
        read_json(cut)
    binary = tmp_path / 'bin.json'
    binary.write_bytes(b'\xff\xfe\x00')
    with pytest.raises(ValueError, match=r'bin\.json is not a UTF-8'):
        read_json(binary)
    with pytest.raises(FileNotFoundError, match='nope.json'):
        read_json(tmp_path / 'nope.json')
    with pytest.raises(ValueError, match='is a folder'):
        read_json(tmp_path)
    pkl = tmp_path / 'x.pkl'
    pkl.write_bytes(pickle.dumps({'a': 1})[:-3])
    with pytest.raises(ValueError, match=r'x\.pkl is not a readable pickle'):
        read_pickle(pkl)


def test_read_checkpoint(tmp_path):
    path = tmp_path / 'c.pth'
    torch.save({'state_dict': {'w': torch.ones(2)}}, path)
    assert torch.equal(read_checkpoint(str(path))['state_dict']['w'], torch.ones(2))
    cut = tmp_path / 'cut.pth'
    cut.write_bytes(path.read_bytes()[:100])
    with pytest.raises(ValueError, match=r'cut\.pth is not a readable'):
        read_checkpoint(str(cut))
    with pytest.raises(ValueError, match='is a folder'):
        read_checkpoint(str(tmp_path))
    torch.save([1, 2], tmp_path / 'list.pth')
    with pytest.raises(ValueError, match='expected a dict'):
        read_checkpoint(str(tmp_path / 'list.pth'))


def test_load_state_dict_checked_reports_keys_after_load_hooks():
    class Renaming(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.new = torch.nn.Linear(2, 2)
            self._register_load_state_dict_pre_hook(self._rename)

        @staticmethod
        def _rename(state_dict, prefix, *args):
            for key in [k for k in state_dict if k.startswith(prefix + 'old.')]:
                state_dict[prefix + 'new.' + key[len(prefix) + 4:]] = \
                    state_dict.pop(key)

    src = torch.nn.Linear(2, 2)
    state = {f'old.{k}': v for k, v in src.state_dict().items()}
    model = Renaming()
    report = load_state_dict_checked(model, dict(state), 'old.pth')
    assert report.missing_keys == [] and report.unexpected_keys == []
    assert torch.equal(model.new.weight, src.weight)
    state['old.extra'] = torch.zeros(1)
    with pytest.raises(ValueError, match=r"old\.pth.*'new\.extra'.*--no-strict"):
        load_state_dict_checked(model, dict(state), 'old.pth')
    report = load_state_dict_checked(model, dict(state), 'old.pth', strict=False)
    assert report.unexpected_keys == ['new.extra']   # as the hook renamed it
