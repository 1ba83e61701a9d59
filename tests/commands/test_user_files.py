"""Nothing a user owns is destroyed, whatever the spelling of a path.

For each command: an output that is, contains or lies inside one of its
inputs is refused with one line naming both, exit 2, and every file of the
sandbox has the checksum it had before (a link or ``..`` does not get
round it).  ``make-synthetic --overwrite`` deletes exactly the files its
manifest lists; ``train`` does not overwrite another config's run; every
out-of-range flag ends in one line with the range; ``evaluate`` names the
sample that holds too many boxes by its token.
"""
from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path
from typing import Dict

import pytest

import iabev_plugin
from iabev_plugin.cli import main

REPO = Path(iabev_plugin.__file__).resolve().parents[1]
TINY_CONFIG = str(REPO / 'configs' / 'tests' / 'bevdepth_tiny_synthetic.py')
WORLD = ['--scenes', '1', '--samples-per-scene', '1', '--cams', '6',
         '--image-size', '32', '64', '--no-progress']


def _tree(root: Path) -> Dict[str, str]:
    """Relative path -> SHA-256 of every file / link target ('<dir>' for a
    folder, 'link:TARGET' for a link) under ``root``."""
    out = {}
    for p in sorted(root.rglob('*')):
        rel = p.relative_to(root).as_posix()
        if p.is_symlink():
            out[rel] = f'link:{os.readlink(p)}'
        elif p.is_file():
            out[rel] = hashlib.sha256(p.read_bytes()).hexdigest()
        else:
            out[rel] = '<dir>'
    return out


def _one_error(capsys, command: str) -> str:
    err = [ln for ln in capsys.readouterr().err.splitlines() if ln.strip()]
    assert len(err) == 1, err
    assert err[0].startswith(f'iabev {command}: error: '), err
    return err[0]


@pytest.fixture
def sandbox(tmp_path):
    """User files: a results JSON, a COCO images file, a config, a
    checkpoint; a link to the folder."""
    user = tmp_path / 'user'
    user.mkdir()
    (user / 'results.json').write_text('[]')
    (user / 'images.json').write_text('{"images": [], "categories": []}')
    (user / 'model.py').write_text('x = 1\n')
    (user / 'model.png').write_text('x = 1\n')   # browse --out: a picture name
    (user / 'model.pth').write_bytes(b'weights')
    (tmp_path / 'link').symlink_to(user)
    return tmp_path


def _refusals(t: Path):
    u, link = t / 'user', t / 'link'
    return [
        # convert-instances --out == its input (via the link, via ..)
        ('convert-instances', [u / 'results.json', '--images',
                               u / 'images.json', '--out', u / 'results.json'],
         'is the results file'),
        ('convert-instances', [u / 'results.json', '--images',
                               u / 'images.json', '--out',
                               link / 'images.json'], 'is the --images file'),
        ('convert-instances', [u / 'results.json', '--images',
                               u / 'images.json', '--out',
                               t / 'user' / '..' / 'link' / 'results.json'],
         'is the results file'),
        # diagnose-stereo --out == the checkpoint it diagnoses
        ('diagnose-stereo', [u / 'model.py', u / 'model.pth', '--out',
                             link / 'model.pth'], 'is the checkpoint'),
        # export replaces --out whole: it must not hold the checkpoint
        ('export', [u / 'model.py', u / 'model.pth', '--out', link],
         f'--out {link} contains the config {u / "model.py"}'),
        ('export', [t / 'model.py', u / 'model.pth', '--out', t / 'link'],
         f'contains the checkpoint {u / "model.pth"}'),
        # evaluate writes metrics_summary.json into --out
        ('evaluate', [u / 'metrics_summary.json', '--infos', u / 'model.pth',
                      '--out', link], 'is the results file'),
        ('browse', [u / 'model.png', '--out', link / 'model.png'],
         'is the config'),
    ]


def test_an_output_is_never_an_input(sandbox, capsys):
    (sandbox / 'user' / 'metrics_summary.json').write_text('{"results": {}}')
    before = _tree(sandbox)
    for command, argv, expected in _refusals(sandbox):
        assert main([command, *map(str, argv)]) == 2, command
        line = _one_error(capsys, command)
        assert expected in line, line
    assert _tree(sandbox) == before


def test_create_data_stays_in_its_folder(synthetic_root, tmp_path, capsys):
    before = _tree(synthetic_root)
    for argv, expected in (
            (['--out', tmp_path / 'infos', '--prefix', '../x'],
             "--prefix '../x': expected a plain file-name part"),
            # info files inside the database's own table folder
            (['--out', synthetic_root / 'v1.0-trainval'],
             'lies inside the database tables')):
        assert main(['create-data', 'nuscenes', '--root', str(synthetic_root),
                     '--no-progress', *map(str, argv)]) == 2
        assert expected in _one_error(capsys, 'create-data')
    # a blank prefix is refused by the parser (as any blank value)
    assert main(['create-data', 'nuscenes', '--root', str(synthetic_root),
                 '--no-progress', '--out', str(tmp_path / 'infos'),
                 '--prefix', '']) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["iabev create-data nuscenes: error: argument --prefix: "
                   "expected a non-empty value, got '' (see iabev "
                   'create-data nuscenes --help)']
    assert _tree(synthetic_root) == before
    assert not (tmp_path / 'x_infos_train.pkl').exists()
    assert list(tmp_path.iterdir()) == []


# --------------------------------------------------------- make-synthetic
def _world(out: Path, *extra) -> None:
    assert main(['make-synthetic', '--out', str(out), *WORLD, *extra]) == 0


def test_overwrite_deletes_only_what_the_world_wrote(tmp_path, capsys):
    """The issue's three files (a photo among the camera images, a
    hand-fixed info file, a hidden draft in maps/) and a world file the user
    edited are all matched by the old file patterns; none is deleted."""
    world = tmp_path / 'world'
    _world(world)
    user_files = {'samples/CAM_FRONT/my_holiday.jpg': b'photo',
                  'nuscenes_infos_train_hand_fixed.pkl': b'fixed',
                  'maps/.draft.tmp': b'draft'}
    edited = sorted((world / 'samples' / 'CAM_BACK').glob('*.jpg'))[0]
    for rel, data in user_files.items():
        (world / rel).write_bytes(data)
        before = _tree(tmp_path)
        assert main(['make-synthetic', '--out', str(world), '--overwrite',
                     '--seed', '1', *WORLD]) == 2
        line = _one_error(capsys, 'make-synthetic')
        assert f'did not write: {rel}; nothing was deleted' in line, line
        assert _tree(tmp_path) == before
        (world / rel).unlink()
    edited.write_bytes(edited.read_bytes() + b'\0')
    before = _tree(tmp_path)
    assert main(['make-synthetic', '--out', str(world), '--overwrite',
                 *WORLD]) == 2
    line = _one_error(capsys, 'make-synthetic')
    assert 'changed since it wrote them: samples/CAM_BACK/' in line, line
    assert _tree(tmp_path) == before


def test_overwrite_removes_the_info_files_create_data_wrote_into_the_world(
        tmp_path):
    world = tmp_path / 'world'
    _world(world)
    assert main(['create-data', 'nuscenes', '--root', str(world), '--out',
                 str(world), '--no-progress']) == 0
    assert (world / 'nuscenes_infos_train.pkl').is_file()
    _world(world, '--overwrite', '--seed', '1')
    # the new world only: its infos would be of the old one
    assert not list(world.glob('*_infos_*.pkl'))
    assert [p.name for p in tmp_path.iterdir()] == ['world']


def test_overwrite_through_a_link_replaces_the_world_it_points_to(tmp_path):
    real = tmp_path / 'real'
    _world(real)
    old = _tree(real)
    (tmp_path / 'link').symlink_to(real)
    _world(tmp_path / 'link', '--overwrite', '--seed', '1')
    assert sorted(p.name for p in tmp_path.iterdir()) == ['link', 'real']
    assert (tmp_path / 'link').is_symlink()
    assert _tree(real) != old and (real / 'synthetic_world.json').is_file()


def test_world_files_have_the_umask_mode(tmp_path):
    old = os.umask(0o027)
    try:
        _world(tmp_path / 'world')
    finally:
        os.umask(old)
    for name in ('synthetic_world.json', 'synthetic_world.files.json',
                 'v1.0-trainval/sample.json', 'instances2d/segmentor.json'):
        assert os.stat(tmp_path / 'world' / name).st_mode & 0o777 == 0o640, name
    assert os.stat(tmp_path / 'world').st_mode & 0o777 == 0o750


def test_an_image_size_that_cannot_be_rendered_is_refused_first(tmp_path,
                                                                capsys):
    assert main(['make-synthetic', '--out', str(tmp_path / 'w'),
                 '--image-size', '100000', '100000', '--no-progress']) == 2
    line = _one_error(capsys, 'make-synthetic')
    assert 'image_size 100000x100000' in line and '16,777,216 pixels' in line
    assert list(tmp_path.iterdir()) == []


def test_render_memory_is_checked_against_what_is_available():
    from iabev_plugin.datasets.synthetic.generator import (
        RENDER_BYTES_PER_PIXEL, check_render_memory)
    need = 1000 * 2000 * RENDER_BYTES_PER_PIXEL
    check_render_memory((1000, 2000), 2, available=2 * need)
    with pytest.raises(ValueError, match=r'1000x2000: rendering needs about '
                       r'1\.0 GiB .* 2 process\(es\)\), but 0\.5 GiB .* at most '
                       r'1,000,000 pixels'):
        check_render_memory((1000, 2000), 2, available=need)


# ------------------------------------------------------------------- train
def test_train_refuses_a_work_dir_of_another_run(tmp_path, capsys,
                                                 synthetic_infos, monkeypatch):
    """The work dir of another config's run (or of a run that recorded no
    config) is refused, its files unchanged, unless --resume / --force."""
    from iabev_plugin.engine.work_dir import RUN_RECORD
    monkeypatch.setenv('IABEV_TINY_DATA_ROOT', f"{synthetic_infos['root']}/")
    monkeypatch.setenv('IABEV_TINY_INFO_ROOT',
                       f"{Path(synthetic_infos['train']).parent}/")
    work = tmp_path / 'work'
    work.mkdir()
    (work / 'iter_2.pth').write_bytes(b'a BEVDepth run')
    (work / 'last_checkpoint').write_text(str(work / 'iter_2.pth'))
    before = _tree(tmp_path)
    argv = ['train', TINY_CONFIG, '--work-dir', str(work)]
    assert main(argv) == 2
    line = _one_error(capsys, 'train')
    assert 'holds the checkpoints of another run (last_checkpoint, ' \
        'iter_2.pth) that recorded no config' in line, line
    assert _tree(tmp_path) == before
    (work / RUN_RECORD).write_text(json.dumps(
        {'config': 'configs/bevdepth/x.py', 'digest': '0' * 64}))
    before = _tree(tmp_path)
    assert main(argv) == 2
    line = _one_error(capsys, 'train')
    assert 'of a run of another config (configs/bevdepth/x.py, digest ' \
        '000000000000' in line and '--force' in line, line
    assert _tree(tmp_path) == before


def test_config_digest_ignores_where_a_run_goes():
    from mmengine.config import Config

    from iabev_plugin.engine.work_dir import config_digest
    a = Config(dict(model=dict(type='BEVDepth', x=1), work_dir='a'))
    b = Config(dict(model=dict(type='BEVDepth', x=1), work_dir='b',
                    load_from='k.pth', resume=True))
    c = Config(dict(model=dict(type='IABEV', x=1), work_dir='a'))
    assert config_digest(a) == config_digest(b) != config_digest(c)


# ------------------------------------------------------------------- flags
@pytest.mark.parametrize('argv, expected', [
    (['browse', 'c.py', '--out', 'x.png', '--scale', '0.001'],
     'argument --scale: expected a finite number [0.05, 8.0], got 0.001'),
    (['browse', 'c.py', '--out', 'x.png', '--scale', 'inf'],
     'argument --scale: expected a finite number [0.05, 8.0], got inf'),
    (['browse', 'c.py', '--out', 'x.png', '--index', '-1'],
     'argument --index: expected an integer >= 0, got -1'),
    (['export', 'c.py', 'k.pth', '--out', 'o', '--opset', '99'],
     'argument --opset: expected an integer [18, '),
    (['export', 'c.py', 'k.pth', '--out', 'o', '--samples', '0'],
     'argument --samples: expected an integer >= 1, got 0'),
    (['ablate', '--seeds', '0', '0'], 'argument --seeds: 0 given more than '
     'once'),
    (['ablate', '--iters', '0'], 'argument --iters: expected an integer >= 1'),
    (['make-synthetic', '--out', 'w', '--cams', '7'],
     'argument --cams: expected an integer [1, 6], got 7'),
    (['make-synthetic', '--out', 'w', '--seed', '-1'],
     'argument --seed: expected an integer >= 0, got -1'),
    (['make-synthetic', '--out', 'w', '--image-size', '8', '8'],
     'argument --image-size: expected an integer >= 16, got 8'),
    (['convert-instances', 'r', '--images', 'i', '--out', 'o',
      '--score-thr', 'nan'], 'argument --score-thr: expected a finite number '
     '[0.0, 1.0], got nan'),
    (['diagnose-stereo', 'c.py', 'k.pth', '--max-samples', '0'],
     'argument --max-samples: expected an integer >= 1, got 0'),
    (['demo', '--iters', '-5'], 'argument --iters: expected an integer >= 1'),
])
def test_flags_are_checked_where_they_enter(argv, expected, capsys, tmp_path,
                                            monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert main(argv) == 2
    assert expected in _one_error(capsys, argv[0])
    assert list(tmp_path.iterdir()) == []


# ---------------------------------------------------------------- evaluate
def test_too_many_boxes_names_the_sample_token(synthetic_infos, tmp_path,
                                               capsys):
    from iabev_plugin.datasets.converters import load_infos
    tokens = [i['token'] for i in
              load_infos(synthetic_infos['val'])['data_list']]
    box = {'translation': [1.0, 2.0, 0.5], 'size': [1.8, 4.0, 1.5],
           'rotation': [1, 0, 0, 0], 'velocity': [0, 0],
           'detection_name': 'car', 'detection_score': 0.5,
           'attribute_name': 'vehicle.parked'}
    results = {t: [] for t in tokens}
    results[tokens[-1]] = [dict(box, sample_token=tokens[-1])] * 501
    path = tmp_path / 'results_nusc.json'
    path.write_text(json.dumps({'meta': {'use_camera': True},
                                'results': results}))
    assert main(['evaluate', str(path), '--infos', str(synthetic_infos['val']),
                 '--out', str(tmp_path / 'metrics')]) == 2
    line = _one_error(capsys, 'evaluate')
    assert f'sample {tokens[-1]}: 501 predicted boxes' in line, line
    assert 'at most 500' in line
    assert not (tmp_path / 'metrics').exists()


def test_the_config_in_its_work_dir_is_not_dumped_over(tmp_path):
    """``iabev train work_dirs/x/x.py --work-dir work_dirs/x``: mmengine
    dumped the merged config over the user's file."""
    from mmengine.config import Config

    from iabev_plugin.engine.runner import CheckedRunner

    class Logger:
        lines = []

        def info(self, text):
            self.lines.append(text)
    config = tmp_path / 'x.py'
    config.write_text("_base_ = []\nmodel = dict(type='M')  # the user's\n")
    before = config.read_bytes()
    runner = CheckedRunner.__new__(CheckedRunner)   # no model is built
    runner.cfg = Config.fromfile(str(config))
    runner._work_dir = str(tmp_path)
    runner._logger = Logger()
    CheckedRunner.logger = property(lambda self: self._logger)
    try:
        runner.dump_config()
        assert config.read_bytes() == before
        assert 'not dumped over it' in Logger.lines[-1]
        runner._work_dir = str(tmp_path / 'other')
        os.makedirs(runner._work_dir)
        runner.dump_config()
        dumped = (tmp_path / 'other' / 'x.py').read_text()
        assert "type='M'" in dumped and '_base_' not in dumped
        assert os.listdir(runner._work_dir) == ['x.py']   # no temporary
    finally:
        del CheckedRunner.logger


def test_resume_or_force_take_a_work_dir_of_another_run(tmp_path):
    from mmengine.config import Config

    from iabev_plugin.engine.work_dir import (RUN_RECORD, claim_work_dir,
                                              config_digest, read_run_record)
    work = tmp_path / 'work'
    cfg = Config(dict(model=dict(type='IABEV'), work_dir=str(work)))
    claim_work_dir(cfg, 'a.py')                       # an empty work dir
    assert read_run_record(work) == {'config': 'a.py',
                                     'digest': config_digest(cfg)}
    (work / 'iter_1.pth').write_bytes(b'x')
    claim_work_dir(cfg, 'a.py')                       # the same config again
    other = Config(dict(model=dict(type='BEVDepth'), work_dir=str(work)))
    with pytest.raises(ValueError, match='of a run of another config '
                       r'\(a\.py'):
        claim_work_dir(other, 'b.py')
    assert read_run_record(work)['config'] == 'a.py'
    claim_work_dir(other, 'b.py', resume=True)
    assert read_run_record(work)['config'] == 'b.py'
    claim_work_dir(cfg, 'a.py', force=True)
    assert read_run_record(work)['digest'] == config_digest(cfg)
    assert sorted(p.name for p in work.iterdir()) == ['iabev_run.json',
                                                      'iter_1.pth']
    assert RUN_RECORD == 'iabev_run.json'
