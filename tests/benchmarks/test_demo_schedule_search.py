"""benchmarks/demo_schedule_search.py's ``--cfg-options``: values parse as
Python literals and land in the dataloader's pipeline items (by index),
which is what the training run builds from."""
import sys
from pathlib import Path

import pytest
from mmengine.config import Config

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / 'benchmarks'))
import demo_schedule_search as bench  # noqa: E402


def test_overrides_parse_literals_and_strings():
    out = bench.parse_overrides(['a.b=(0, 0)', 'lr=1e-3', 'flip=False',
                                 'name=iabev.BEVAug'])
    assert out == {'a.b': (0, 0), 'lr': 1e-3, 'flip': False,
                   'name': 'iabev.BEVAug'}


@pytest.mark.parametrize('item', ['no_equals', '=3'])
def test_malformed_override_is_refused_by_name(item):
    with pytest.raises(SystemExit, match=repr(item)):
        bench.parse_overrides([item])


def test_override_reaches_the_train_pipeline_item():
    import iabev_plugin  # noqa: F401
    cfg = Config.fromfile(
        str(ROOT / 'configs/bevdepth/bevdepth_r18_2key_synthetic_cpu.py'))
    pipeline = cfg.train_dataloader.dataset.pipeline
    index = next(i for i, t in enumerate(pipeline)
                 if t.type == 'iabev.BEVAug')
    assert tuple(pipeline[index].rot_lim) != (0, 0)
    cfg.merge_from_dict(bench.parse_overrides(
        [f'train_dataloader.dataset.pipeline.{index}.rot_lim=(0, 0)']))
    item = cfg.train_dataloader.dataset.pipeline[index]
    assert item.type == 'iabev.BEVAug' and tuple(item.rot_lim) == (0, 0)
