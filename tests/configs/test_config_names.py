"""Config names (OpenMMLab's ``{algorithm}_{backbone}_{neck}_{N}xb{B}-
{schedule}_{dataset}``), the old names as aliases, the metafiles, and the
packaged configs (``.mim``, ``iabev::`` bases) from outside the repository."""
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest
from mmengine.config import Config
from mmengine.fileio import load

import iabev_plugin  # noqa: F401  (enables iabev:: bases)
from iabev_plugin.utils.packaged_configs import (CONFIG_ROOT, MIM_DIR,
                                                 resolve_config_path)

REPO = Path(__file__).resolve().parents[2]
CONFIGS = REPO / 'configs'
README = (REPO / 'README.md').read_text()
NAME = re.compile(r'(?P<algorithm>[a-z0-9-]+)_(?P<backbone>[a-z0-9-]+)_'
                  r'(?P<neck>[a-z0-9]+)_(?P<gpus>\d+)xb(?P<batch>\d+)-'
                  r'(?P<schedule>[a-z0-9-]+)_(?P<dataset>[a-z0-9-]+)\.py')
ALIAS = re.compile(r"^# ALIAS \(old name.*\n# see README.*\n_base_ = "
                   r"\['\./(?P<target>[^']+)'\]\n$", re.M)
MODEL_CONFIGS = sorted(p for p in CONFIGS.rglob('*.py')
                       if p.relative_to(CONFIGS).parts[0] not in
                       ('_base_', 'tests', 'mmdet3d'))


def _is_alias(path: Path) -> bool:
    return '# ALIAS (old name' in path.read_text()


ALIASES = [p for p in MODEL_CONFIGS if _is_alias(p)]
NAMED = [p for p in MODEL_CONFIGS if not _is_alias(p)]


def test_there_are_new_names_and_aliases():
    # every config of the rename has its old name; configs added after it
    # (the demo's light-head pair) have none
    targets = {ALIAS.search(a.read_text())['target'] for a in ALIASES}
    assert len(NAMED) >= 30 and len(ALIASES) == len(targets) >= 30
    newer = {p.name for p in NAMED} - targets
    assert newer == {
        'bevdepth-2key-lighthead_r18_secondfpn_1xb2-1600it_synthetic-cpu.py',
        'iabev-2key-lighthead_r18_secondfpn_1xb2-1000it_synthetic-cpu.py'}


@pytest.mark.parametrize('path', NAMED, ids=lambda p: p.name)
def test_name_follows_the_openmmlab_scheme(path):
    m = NAME.fullmatch(path.name)
    assert m, path.name
    cfg = Config.fromfile(str(path), import_custom_modules=False)
    # the name says what the config holds
    backbone = {'iabev.ResNet': f"r{cfg.model.img_backbone.get('depth')}",
                'iabev.ConvNeXt': 'convnext-b'}[cfg.model.img_backbone.type]
    assert m['backbone'] == backbone
    assert m['neck'] == 'secondfpn'
    assert m['algorithm'].split('-')[0] == \
        cfg.model.type.split('.')[-1].lower()
    if m['dataset'].startswith('nus'):     # the paper's 64 samples a step
        assert int(m['gpus']) * int(m['batch']) == \
            cfg.auto_scale_lr.base_batch_size
    else:                                  # the CPU configs: one process
        assert m['gpus'] == '1'
    assert int(m['batch']) == cfg.train_dataloader.batch_size
    schedule = m['schedule'].split('-')[-1]
    train_cfg = cfg.train_cfg
    assert schedule == (f'{train_cfg.max_epochs}e' if 'max_epochs' in
                        train_cfg else f'{train_cfg.max_iters}it')
    assert ('cbgs' in m['schedule']) == \
        (cfg.train_dataloader.dataset.type == 'iabev.CBGSDataset')
    assert ('ema' in m['schedule']) == any(
        h.type == 'mmengine.EMAHook' for h in cfg.get('custom_hooks', []))


@pytest.mark.parametrize('alias', ALIASES, ids=lambda p: p.name)
def test_old_name_is_a_thin_alias_listed_in_the_readme(alias):
    m = ALIAS.search(alias.read_text())
    assert m, f'{alias}: not a thin alias'
    target = alias.parent / m['target']
    assert target.is_file() and not _is_alias(target)
    old = alias.relative_to(CONFIGS).as_posix()
    new = target.relative_to(CONFIGS).as_posix()
    assert f'| `{old}` | `{new}` |' in README, (old, new)
    a = Config.fromfile(str(alias), import_custom_modules=False).to_dict()
    b = Config.fromfile(str(target), import_custom_modules=False).to_dict()
    assert a == b


def test_metafiles_list_the_paper_numbers_of_existing_configs():
    index = load(str(REPO / 'model-index.yml'))
    names = set()
    for meta in index['Import']:
        models = load(str(REPO / meta))['Models']
        for model in models:
            path = REPO / model['Config']
            assert path.is_file() and not _is_alias(path), model['Config']
            assert path.stem == model['Name']
            names.add(model['Name'])
            for result in model['Results']:
                assert set(result['Metrics']) >= {'mAP', 'NDS'}
    # Table 1, IA-BEV R50 (nuScenes val)
    iabev = load(str(CONFIGS / 'iabev' / 'metafile.yml'))['Models']
    main = next(m for m in iabev if m['Name'] ==
                'iabev-2key_r50_secondfpn_8xb8-cbgs-ema-20e_nus-256x704')
    assert main['Results'][0]['Metrics']['NDS'] == 0.516
    assert main['Results'][0]['Metrics']['mAP'] == 0.400
    assert len(names) >= 10


def test_the_package_ships_the_configs():
    assert Path(MIM_DIR, 'model-index.yml').is_file()
    packaged = sorted(p.relative_to(CONFIG_ROOT).as_posix()
                      for p in Path(CONFIG_ROOT).rglob('*.py'))
    assert packaged == sorted(p.relative_to(CONFIGS).as_posix()
                              for p in CONFIGS.rglob('*.py'))
    setup = (REPO / 'setup.cfg').read_text()
    assert '.mim/configs/**/*.py' in setup and '.mim/model-index.yml' in setup


def test_iabev_bases_and_configs_paths_resolve_from_any_directory(
        tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    user = tmp_path / 'mine.py'
    user.write_text("_base_ = ['iabev::tests/iabev_tiny_synthetic.py']\n"
                    "stereo_channels = 8\n")
    cfg = Config.fromfile(str(user), import_custom_modules=False)
    assert cfg.model.type == 'iabev.IABEV'
    from iabev_plugin.apis.demo import BASELINE_CONFIG, DEFAULT_CONFIG
    for rel in (DEFAULT_CONFIG, BASELINE_CONFIG):
        resolved = resolve_config_path(rel)
        assert os.path.isabs(resolved) and os.path.isfile(resolved), rel
    new = 'iabev/iabev-2key_r50_secondfpn_8xb8-24e_nus-256x704.py'
    assert resolve_config_path(f'iabev::{new}') == \
        os.path.join(CONFIG_ROOT, new)
    with pytest.raises(FileNotFoundError, match='iabev::iabev/absent.py'):
        resolve_config_path('iabev::iabev/absent.py')
    assert resolve_config_path('elsewhere/x.py') == 'elsewhere/x.py'


def test_iabev_train_from_outside_the_repository(synthetic_infos, tmp_path):
    env = dict(os.environ, PYTHONPATH=str(REPO), OMP_NUM_THREADS='1',
               IABEV_CPU_THREADS='1', CUDA_VISIBLE_DEVICES='',
               IABEV_TINY_DATA_ROOT=f"{synthetic_infos['root']}/",
               IABEV_TINY_INFO_ROOT=f"{Path(synthetic_infos['train']).parent}/")
    work = tmp_path / 'work'
    proc = subprocess.run(
        [sys.executable, '-m', 'iabev_plugin', 'train',
         'iabev::tests/bevdepth_tiny_synthetic.py', '--work-dir', str(work),
         '--cfg-options', 'train_cfg.max_iters=1'],
        cwd=str(tmp_path), env=env, capture_output=True, text=True,
        timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert (work / 'iter_1.pth').is_file()
