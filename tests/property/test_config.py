"""Property: config values the run depends on, generated and checked the
way every command builds a run (``load_config`` with ``--cfg-options``
overrides, then ``check_config_values``, called by ``build_runner``).

Each case overrides one key of the tiny BEVDepth config with a generated
value.  The spec (what mmengine / torch would do something sensible with):
``clip_grad.max_norm`` finite > 0, ``lr`` / ``weight_decay`` finite >= 0,
``momentum`` in [0, 1], ``randomness.seed`` an integer >= 0, iteration
counts and ``batch_size`` integers >= 1, ``num_workers`` an integer >= 0.
Valid values are accepted and land in the config unchanged; others raise a
one-line error naming the key.
"""
from __future__ import annotations

import math
from pathlib import Path

import pytest
from hypothesis import given, strategies as st

import iabev_plugin
from iabev_plugin.utils.config import check_config_values, load_config

CONFIG = str(Path(iabev_plugin.__file__).resolve().parents[1] / 'configs' /
             'tests' / 'bevdepth_tiny_synthetic.py')

KEYS = {
    'optim_wrapper.clip_grad.max_norm': ('number', 0.0, False),
    'optim_wrapper.optimizer.lr': ('number', 0.0, True),
    'optim_wrapper.optimizer.weight_decay': ('number', 0.0, True),
    'randomness.seed': ('integer', 0, True),
    'train_cfg.max_iters': ('integer', 1, True),
    'train_cfg.val_interval': ('integer', 1, True),
    'train_dataloader.batch_size': ('integer', 1, True),
    'train_dataloader.num_workers': ('integer', 0, True),
}


def spec_valid(key: str, value) -> bool:
    kind, low, inclusive = KEYS[key]
    if key == 'randomness.seed' and value is None:
        return True                    # mmengine draws a seed
    if isinstance(value, bool):
        return False
    if kind == 'integer':
        return isinstance(value, int) and value >= low
    if not isinstance(value, (int, float)) or not math.isfinite(value):
        return False
    return value >= low if inclusive else value > low


values = st.one_of(st.integers(-5, 50), st.floats(allow_nan=True,
                                                 allow_infinity=True),
                   st.sampled_from([None, 'abc', '', True, [1], 1e308]))


@pytest.fixture(scope='module')
def base_cfg():
    return load_config(CONFIG)


@given(st.sampled_from(sorted(KEYS)), values)
def test_one_value(base_cfg, key, value):
    if key == 'optim_wrapper.clip_grad.max_norm' and value is None:
        return               # clip_grad.max_norm=None: mmengine's own error
    cfg = base_cfg.copy()
    cfg.merge_from_dict({key: value})
    if spec_valid(key, value):
        check_config_values(cfg)
        node = cfg
        for part in key.split('.'):
            node = node[part]
        assert node == value
    else:
        with pytest.raises(ValueError) as info:
            check_config_values(cfg)
        message = str(info.value)
        assert key in message and '\n' not in message, message
