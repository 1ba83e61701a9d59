"""Every shipped config, inherited by an mmdet3d user config
(``default_scope='mmdet3d'``), builds: model, datasets (with their
pipelines), hooks, optimizer wrapper and evaluators - through mmengine's root
registries, as mmdet3d's runner builds them.  And every ``type`` in our
configs is scoped: ``iabev.`` for ours, ``mmengine.`` for mmengine's.

Datasets are built lazily (the nuScenes info files are not here).
"""
import copy
import importlib.util
import sys
from pathlib import Path

import pytest
from mmengine.config import Config
from mmengine.evaluator import Evaluator
from mmengine.optim import build_optim_wrapper
from mmengine.registry import DATASETS, HOOKS, MODELS, DefaultScope

REPO = Path(__file__).resolve().parents[2]
CONFIGS = REPO / 'configs'
ALL_CONFIGS = sorted(p.relative_to(CONFIGS).as_posix()
                     for p in CONFIGS.rglob('*.py')
                     if p.relative_to(CONFIGS).parts[0] not in
                     ('mmdet3d', '_base_'))
# old names kept as aliases of the new ones (tests/configs/test_config_names.py
# checks they load the same config): built once, under the new name
BUILT_CONFIGS = [rel for rel in ALL_CONFIGS
                 if '# ALIAS (old name' not in (CONFIGS / rel).read_text()]
MMDET3D = all(importlib.util.find_spec(m) is not None
              for m in ('mmcv', 'mmdet', 'mmdet3d'))
USER_CONFIG = '''\
_base_ = ['{base}']
default_scope = 'mmdet3d'
custom_imports = dict(imports=['iabev_plugin', 'iabev_plugin.compat.mmcv_lite'],
                      allow_failed_imports=False)
'''


def types_of(tree, path=''):
    """``(dotted path, value)`` of every ``type`` key in a config tree."""
    if isinstance(tree, dict):
        for key, value in tree.items():
            where = f'{path}.{key}' if path else str(key)
            if key == 'type':
                yield where, value
            yield from types_of(value, where)
    elif isinstance(tree, (list, tuple)):
        for i, value in enumerate(tree):
            yield from types_of(value, f'{path}[{i}]')


def _our_names() -> set:
    import iabev_plugin.datasets.transforms  # noqa: F401  (register all)
    import iabev_plugin.engine  # noqa: F401
    import iabev_plugin.evaluation  # noqa: F401
    import iabev_plugin.models  # noqa: F401
    import iabev_plugin.visualization  # noqa: F401
    from iabev_plugin import registry
    from mmengine.registry import Registry
    return {name for value in vars(registry).values()
            if isinstance(value, Registry) and value.scope == registry.SCOPE
            for name in value._module_dict}


OURS = _our_names()


@pytest.mark.parametrize('rel', ALL_CONFIGS)
def test_every_type_is_scoped(rel):
    cfg = Config.fromfile(str(CONFIGS / rel), import_custom_modules=False)
    found = list(types_of(cfg.to_dict()))
    assert found
    # ours in scope iabev; mmengine's own (hooks, loops, optimizers, ...) in
    # scope mmengine: 'iabev.EMAHook' would not resolve (mmengine looks a
    # scoped name up in that scope's registry only, not in its parents)
    wrong = []
    for where, obj_type in found:
        scope, _, name = str(obj_type).rpartition('.')
        if scope not in ('iabev', 'mmengine') or \
                (scope == 'mmengine') == (name in OURS):
            wrong.append((where, obj_type))
    assert not wrong, f'{rel}: {wrong}'


def _lazy(dataset: dict) -> dict:
    """A dataset config (and the datasets it wraps) with ``lazy_init``."""
    dataset = dict(dataset, lazy_init=True)
    if isinstance(dataset.get('dataset'), dict):
        dataset['dataset'] = _lazy(dataset['dataset'])
    return dataset


def _evaluator_cfgs(cfg):
    for key in ('val_evaluator', 'test_evaluator'):
        value = cfg.get(key)
        if value:
            yield key, value


@pytest.mark.skipif(not MMDET3D, reason='make install-mmdet3d')
@pytest.mark.parametrize('rel', BUILT_CONFIGS)
def test_builds_under_the_mmdet3d_scope(rel, tmp_path, monkeypatch):
    user = tmp_path / 'user_config.py'
    user.write_text(USER_CONFIG.format(base=CONFIGS / rel))
    cfg = Config.fromfile(str(user))        # imports the custom modules
    assert cfg.default_scope == 'mmdet3d'
    # AmpOptimWrapper (the GPU recipes) refuses to be built without a GPU;
    # the lookup and the construction are what this test is about
    monkeypatch.setattr('mmengine.optim.optimizer.amp_optimizer_wrapper.'
                        'is_cuda_available', lambda: True)
    with DefaultScope.overwrite_default_scope('mmdet3d'):
        model = MODELS.build(copy.deepcopy(cfg.model))
        assert type(model).__module__.startswith('iabev_plugin.models.')
        assert type(model.data_preprocessor).__module__.startswith(
            'iabev_plugin.')
        for split in ('train', 'val', 'test'):
            loader = cfg.get(f'{split}_dataloader')
            if not loader:
                continue
            dataset = DATASETS.build(_lazy(loader['dataset']))
            assert type(dataset).__module__.startswith('iabev_plugin.')
            inner = getattr(dataset, 'dataset', dataset)
            transforms = inner.pipeline.transforms
            assert transforms and all(
                type(t).__module__.startswith('iabev_plugin.')
                for t in transforms), (split, transforms)
        hooks = [HOOKS.build(copy.deepcopy(h))
                 for h in (cfg.get('default_hooks') or {}).values() if h]
        hooks += [HOOKS.build(copy.deepcopy(h))
                  for h in cfg.get('custom_hooks') or []]
        assert hooks
        wrapper = build_optim_wrapper(model, copy.deepcopy(cfg.optim_wrapper))
        expected = cfg.optim_wrapper.type.split('.')[-1]
        assert type(wrapper).__name__ == expected
        assert len(wrapper.optimizer.param_groups) >= 1
        for key, ev in _evaluator_cfgs(cfg):
            evaluator = Evaluator(copy.deepcopy(ev))
            assert evaluator.metrics and all(
                type(m).__module__.startswith('iabev_plugin.evaluation')
                for m in evaluator.metrics), key
    # our metric resolved without mmdet3d.evaluation (it needs
    # lyft_dataset_sdk, which we do not install)
    assert 'mmdet3d.evaluation' not in sys.modules
