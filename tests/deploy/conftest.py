"""Fixtures of the export tests: the tiny test configs on the session's
synthetic world, their models with weights that exercise every branch, and
checkpoints of them."""
import copy
from pathlib import Path

import pytest
import torch
from mmengine.config import Config
from mmengine.registry import DefaultScope

import iabev_plugin  # noqa: F401  (registers the modules)
from iabev_plugin.registry import DATASETS

from export_helpers import CONFIGS, build_tiny_model



@pytest.fixture(scope='session')
def tiny_env(synthetic_infos):
    """Environment of the tiny configs (their data folders)."""
    return dict(IABEV_TINY_DATA_ROOT=f"{synthetic_infos['root']}/",
                IABEV_TINY_INFO_ROOT=f"{Path(synthetic_infos['train']).parent}/")


@pytest.fixture(scope='module', autouse=True)
def one_thread_and_env(tiny_env, suite_threads):
    threads = torch.get_num_threads()
    torch.set_num_threads(suite_threads)
    with pytest.MonkeyPatch.context() as mp:
        for key, value in tiny_env.items():
            mp.setenv(key, value)
        with DefaultScope.overwrite_default_scope('iabev'):
            yield
    torch.set_num_threads(threads)


@pytest.fixture(scope='module')
def tiny_cfgs(one_thread_and_env):
    return {name: Config.fromfile(str(path)) for name, path in CONFIGS.items()}


@pytest.fixture(scope='module')
def tiny_models(tiny_cfgs):
    return {name: build_tiny_model(cfg) for name, cfg in tiny_cfgs.items()}


@pytest.fixture(scope='module')
def val_sets(tiny_cfgs):
    """The tiny configs' test datasets (4 val samples of one scene)."""
    return {name: DATASETS.build(copy.deepcopy(cfg.test_dataloader.dataset))
            for name, cfg in tiny_cfgs.items()}


@pytest.fixture(scope='module')
def checkpoints(tiny_models, tmp_path_factory):
    folder = tmp_path_factory.mktemp('export_ckpts')
    out = {}
    for name, model in tiny_models.items():
        out[name] = folder / f'{name}.pth'
        torch.save({'state_dict': model.state_dict(), 'meta': {}}, out[name])
    return out
