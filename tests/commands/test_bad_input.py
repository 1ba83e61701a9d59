"""Bad input through every ``iabev`` command (issue 12).

Each case prepares a sandbox, runs ``iabev ARGV`` in-process
(``iabev_plugin.cli.main``) and asserts what a new user must get:

* the exit code is not 0;
* no traceback (no exception escapes ``main``; nothing on stderr looks like
  one) and exactly one ``iabev COMMAND: error:`` line (or argparse's usage
  error), which names the offending file, key or value;
* every file that existed before (the sandbox and the shared read-only
  world, infos and checkpoints) is unchanged (checksums), and nothing new
  is left behind except what a case allows (a run's log folder; never a
  checkpoint or a hidden temporary).

The outcome of a case is classified the way the issue counted them (data
loss, traceback, silent, partial output, unclear, clear).  With
``IABEV_BAD_INPUT_REPORT=FILE`` every case appends its outcome to FILE (one
JSON line); ``python tests/commands/test_bad_input.py FILE...`` prints the
table by kind.  Running this module against another checkout of the package
(``PYTHONPATH``) rates that version: the configs come from the package's
own tree.
"""
from __future__ import annotations

import copy
import fnmatch
import hashlib
import json
import os
import pickle
import shutil
import sys
import time
import traceback
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Dict, List, Optional, Sequence

import numpy as np
import pytest

import iabev_plugin
from iabev_plugin.cli import main

PACKAGE_ROOT = Path(iabev_plugin.__file__).resolve().parents[1]
CONFIGS = PACKAGE_ROOT / 'configs' / 'tests'
BEVDEPTH_CFG = str(CONFIGS / 'bevdepth_tiny_synthetic.py')
IABEV_CFG = str(CONFIGS / 'iabev_tiny_synthetic.py')
TINY_WORLD_ARGS = ['--scenes', '1', '--samples-per-scene', '1', '--cams', '1',
                   '--image-size', '32', '64', '--no-progress']
REPORT = os.environ.get('IABEV_BAD_INPUT_REPORT')
COMMAND_NAMES = ('make-synthetic', 'convert-instances', 'create-data', 'browse',
                 'train', 'test', 'evaluate', 'demo', 'ablate',
                 'diagnose-stereo', 'export')
_last_runner_end = [0.0]

# Outcome classes, worst first (the table).
OUTCOMES = ('data loss', 'traceback', 'silent', 'partial output', 'unclear',
            'clear')


# ---------------------------------------------------------------- sandbox
def _checksums(roots: Sequence[Path]) -> Dict[str, str]:
    out = {}
    for root in roots:
        for path in sorted(Path(root).rglob('*')):
            if path.is_file():
                out[str(path)] = hashlib.sha1(path.read_bytes()).hexdigest()
            elif path.is_dir():
                out[str(path)] = '<dir>'
    return out


@dataclass
class Ctx:
    """What a case's ``setup`` works with."""
    sb: Path                      # the case's sandbox (checksummed)
    shared: dict                  # read-only world / infos / checkpoints
    env: Dict[str, str] = field(default_factory=dict)

    def write(self, rel: str, content) -> Path:
        path = self.sb / rel
        path.parent.mkdir(parents=True, exist_ok=True)
        if isinstance(content, bytes):
            path.write_bytes(content)
        else:
            path.write_text(content if isinstance(content, str)
                            else json.dumps(content))
        return path

    def copy_world(self, rel: str = 'world', infos: bool = False) -> Path:
        dst = self.sb / rel
        shutil.copytree(self.shared['world'], dst)
        if infos:
            for split in ('train', 'val'):
                shutil.copy(self.shared['infos'][split], dst)
        return dst

    def tiny_data(self, data_root=None, info_root=None) -> None:
        """Point the tiny configs at another world / info folder."""
        if data_root is not None:
            self.env['IABEV_TINY_DATA_ROOT'] = f'{data_root}/'
        if info_root is not None:
            self.env['IABEV_TINY_INFO_ROOT'] = f'{info_root}/'


@dataclass
class Case:
    """One bad input: ``setup(ctx)`` returns the argv; ``expect`` are
    substrings the error line must contain (``{sb}`` = the sandbox)."""
    name: str
    kind: str
    setup: Callable[[Ctx], List]
    expect: Sequence[str]
    allow_new: Sequence[str] = ()     # fnmatch patterns (relative to the sandbox)
    runner: bool = False              # builds an mmengine Runner

    @property
    def command(self) -> str:
        return next(c for c in COMMAND_NAMES if self.name.startswith(c + '-'))


# ----------------------------------------------------------- the inputs
def _coco_images():
    return {'images': [{'id': 1, 'file_name': 'samples/CAM_FRONT/a.jpg',
                        'height': 4, 'width': 6}],
            'categories': [{'id': 3, 'name': 'car'}]}


def _rle(h=4, w=6):
    from pycocotools import mask as mask_utils
    m = np.zeros((h, w), np.uint8)
    m[1:3, 2:5] = 1
    rle = mask_utils.encode(np.asfortranarray(m))
    return {'size': [h, w], 'counts': rle['counts'].decode('ascii')}


def _short_rle(h=4, w=6):
    """Runs that cover fewer pixels than H x W (a mask of a smaller image)."""
    return _rle(h - 1, w) | {'size': [h, w]}


def _coco_results(**over):
    r = {'image_id': 1, 'category_id': 3, 'score': 0.9,
         'segmentation': _rle(), 'bbox': [2, 1, 3, 2]}
    r.update(over)
    return [r]


def _convert(ctx: Ctx, results=None, images=None, out='inst.json'):
    res = ctx.write('results.json', _coco_results() if results is None
                    else results) if not isinstance(results, Path) else results
    img = ctx.write('images.json', _coco_images() if images is None
                    else images) if not isinstance(images, Path) else images
    return ['convert-instances', res, '--images', img, '--out', ctx.sb / out]


def _segmentor_world(ctx: Ctx, edit: Callable[[dict], None]) -> List:
    """A copy of the world whose segmentor file ``edit`` spoils, browsed."""
    world = ctx.copy_world()
    seg = world / 'instances2d' / 'segmentor.json'
    doc = json.loads(seg.read_text())
    edit(doc)
    seg.write_text(json.dumps(doc))
    ctx.tiny_data(data_root=world)
    return ['browse', BEVDEPTH_CFG, '--out', ctx.sb / 'x.png']


def _spoil_every_instance(**changes) -> Callable[[dict], None]:
    """An edit of the segmentor file that spoils every instance (the
    transform checks an image's entries when it first decodes them)."""
    def edit(doc: dict) -> None:
        for entries in doc['images'].values():
            for entry in entries:
                for key, value in changes.items():
                    if key == 'counts':
                        entry['segmentation']['counts'] = value
                    else:
                        entry[key] = value
    return edit


def _ablate_select(ctx: Ctx, *args) -> List:
    """``ablate --select`` on a copy of the shared world (one train scene) as
    the evaluation world: the split is refused before anything is rendered
    or trained."""
    from iabev_plugin.apis.ablate import world_root
    world = json.loads((ctx.shared['world'] / 'synthetic_world.json')
                       .read_text())
    params = dict(seed=world['seed'], num_scenes=world['num_scenes'],
                  samples_per_scene=world['samples_per_scene'],
                  image_size=world['image_size'])
    rel = Path(world_root('d', params))
    ctx.copy_world(str(rel), infos=True)
    return ['ablate', '--select', *args, '--data-dir', ctx.sb / 'd',
            '--work-dir', ctx.sb / 'w', '--out', ctx.sb / 'f.json',
            '--eval-seed', str(params['seed']),
            '--eval-scenes', str(params['num_scenes']),
            '--eval-samples-per-scene', str(params['samples_per_scene']),
            '--image-size', *[str(v) for v in params['image_size']]]


def _stale_world(ctx: Ctx) -> List:
    """The world re-rendered at another image size has the same tokens but
    other intrinsics: the infos of the old render are stale."""
    world = ctx.copy_world()
    table = world / 'v1.0-trainval' / 'calibrated_sensor.json'
    records = json.loads(table.read_text())
    for rec in records:
        if rec['camera_intrinsic']:
            rec['camera_intrinsic'] = (np.asarray(rec['camera_intrinsic'])
                                       * [[0.5], [0.5], [1]]).tolist()
    table.write_text(json.dumps(records))
    ctx.tiny_data(data_root=world)
    return ['browse', BEVDEPTH_CFG, '--out', ctx.sb / 'x.png']


def _infos_dir(ctx: Ctx, content: bytes) -> List:
    for split in ('train', 'val'):
        ctx.write(f'infos/nuscenes_infos_{split}.pkl', content)
    ctx.tiny_data(info_root=ctx.sb / 'infos')
    return ['browse', BEVDEPTH_CFG, '--out', ctx.sb / 'x.png']


def _tables_copy(ctx: Ctx, table: str, content: str) -> Path:
    root = ctx.sb / 'nus'
    for part in ('v1.0-trainval', 'maps'):
        shutil.copytree(Path(ctx.shared['world']) / part, root / part)
    (root / 'v1.0-trainval' / f'{table}.json').write_text(content)
    return root


def _results(ctx: Ctx, edit=None) -> Path:
    from iabev_plugin.datasets.converters import load_infos
    tokens = [i['token'] for i in
              load_infos(ctx.shared['infos']['val'])['data_list']]
    doc = {'meta': {'use_camera': True}, 'results': {t: [] for t in tokens}}
    if edit is not None:
        edit(doc, tokens)
    return ctx.write('results_nusc.json', doc)


def _nan_box(doc, tokens):
    doc['results'][tokens[0]] = [{
        'sample_token': tokens[0], 'translation': [1.0, 2.0, float('nan')],
        'size': [1, 1, 1], 'rotation': [1, 0, 0, 0], 'velocity': [0, 0],
        'detection_name': 'car', 'detection_score': 0.5,
        'attribute_name': ''}]


def _evaluate(ctx: Ctx, results=None, infos=None, out='metrics') -> List:
    return ['evaluate', results or _results(ctx), '--infos',
            infos or ctx.shared['infos']['val'], '--out', ctx.sb / out]


def _train(ctx: Ctx, *extra) -> List:
    return ['train', BEVDEPTH_CFG, '--work-dir', ctx.sb / 'work', *extra]


def _test(ctx: Ctx, ckpt, config=BEVDEPTH_CFG, *extra) -> List:
    return ['test', config, ckpt, '--work-dir', ctx.sb / 'work', *extra]


def _syntax_error_config(ctx: Ctx) -> Path:
    return ctx.write('broken.py', f'_base_ = [{BEVDEPTH_CFG!r}]\n'
                                  'model = dict(depth_net=dict(\n')


def _user_folder(ctx: Ctx) -> Path:
    ctx.write('thesis/thesis.tex', '\\documentclass{article} 120 pages')
    ctx.write('thesis/notes.md', 'do not lose me')
    return ctx.sb / 'thesis'


def _demo(ctx: Ctx, data_root, *extra) -> List:
    return ['demo', '--config', BEVDEPTH_CFG, '--data-root', data_root,
            '--scenes', '2', '--samples-per-scene', '4', '--image-size', '96',
            '176', '--seed', '0', '--no-progress', *extra]


RUN_LOGS = ('work', 'work/*')     # a Runner's log folder is fine (fnmatch)


def _mkdir(ctx: Ctx, rel: str) -> Path:
    (ctx.sb / rel).mkdir(parents=True)
    return ctx.sb / rel


def _world_with(ctx: Ctx, user_file: str) -> Path:
    world = ctx.copy_world()
    (world / user_file).write_text('mine')
    return world


def _truncate_segmentor(ctx: Ctx) -> List:
    world = ctx.copy_world()
    seg = world / 'instances2d' / 'segmentor.json'
    seg.write_text(seg.read_text()[:500])
    ctx.tiny_data(data_root=world)
    return ['browse', BEVDEPTH_CFG, '--out', ctx.sb / 'x.png']

CASES = [
    # ------------------------------------------------------ make-synthetic
    Case('make-synthetic-overwrite-user-folder', 'overwrite of user files',
         lambda c: ['make-synthetic', '--out', _user_folder(c), '--overwrite',
                    *TINY_WORLD_ARGS],
         ['{sb}/thesis', 'not a synthetic world']),
    Case('make-synthetic-overwrite-world-with-user-file', 'overwrite of user files',
         lambda c: ['make-synthetic', '--out', _world_with(c, 'notes.md'),
                    '--overwrite', *TINY_WORLD_ARGS],
         ['{sb}/world', 'notes.md']),
    Case('make-synthetic-overwrite-a-file', 'overwrite of user files',
         lambda c: ['make-synthetic', '--out', c.write('data.txt', 'mine'),
                    '--overwrite', *TINY_WORLD_ARGS],
         ['{sb}/data.txt', 'is a file']),
    Case('make-synthetic-out-is-a-file', 'output path is a file',
         lambda c: ['make-synthetic', '--out', c.write('data.txt', 'mine'),
                    *TINY_WORLD_ARGS],
         ['{sb}/data.txt', 'is a file']),
    Case('make-synthetic-out-inside-a-file', 'output path inside a file',
         lambda c: ['make-synthetic', '--out', c.write('f', 'x') / 'w',
                    *TINY_WORLD_ARGS],
         ['{sb}/f', 'is a file']),
    Case('make-synthetic-zero-scenes', 'bad number',
         lambda c: ['make-synthetic', '--out', c.sb / 'w', '--scenes', '0'],
         ['--scenes', '0']),
    Case('make-synthetic-seven-cameras', 'bad number',
         lambda c: ['make-synthetic', '--out', c.sb / 'w', '--cams', '7'],
         ['--cams', '7']),
    Case('make-synthetic-tiny-images', 'bad number',
         lambda c: ['make-synthetic', '--out', c.sb / 'w', '--image-size',
                    '8', '8'], ['--image-size', '8']),
    # --------------------------------------------------- convert-instances
    Case('convert-instances-missing-results', 'missing input',
         lambda c: _convert(c, results=c.sb / 'nope.json'), ['{sb}/nope.json']),
    Case('convert-instances-results-is-a-folder', 'input path is a folder',
         lambda c: _convert(c, results=_mkdir(c, 'work')),
         ['{sb}/work', 'folder']),
    Case('convert-instances-truncated-results', 'truncated JSON',
         lambda c: _convert(c, results=c.write(
             'cut.json', json.dumps(_coco_results())[:40])),
         ['{sb}/cut.json', 'not valid JSON']),
    Case('convert-instances-truncated-images', 'truncated JSON',
         lambda c: _convert(c, images=c.write(
             'cut.json', json.dumps(_coco_images())[:30])),
         ['{sb}/cut.json', 'not valid JSON']),
    Case('convert-instances-images-not-coco', 'wrong file content',
         lambda c: _convert(c, images=[1, 2]),
         ['{sb}/images.json', 'COCO']),
    Case('convert-instances-bad-rle-string', 'bad RLE',
         lambda c: _convert(c, results=_coco_results(
             segmentation={'size': [4, 6], 'counts': 'ab~'})),
         ['{sb}/results.json', 'result [0]', 'samples/CAM_FRONT/a.jpg', "'~'"]),
    Case('convert-instances-short-rle', 'bad RLE',
         lambda c: _convert(c, results=_coco_results(
             segmentation=_short_rle())),
         ['{sb}/results.json', 'result [0]', 'samples/CAM_FRONT/a.jpg',
          '18 pixels']),
    Case('convert-instances-nan-score', 'bad number',
         lambda c: _convert(c, results=_coco_results(score=float('nan'))),
         ['{sb}/results.json', 'result [0]', 'score', 'nan']),
    Case('convert-instances-score-above-one', 'bad number',
         lambda c: _convert(c, results=_coco_results(score=7.5)),
         ['{sb}/results.json', 'result [0]', 'score', '7.5']),
    Case('convert-instances-out-is-a-folder', 'output path is a folder',
         lambda c: _convert(c, out=_mkdir(c, 'outdir').name),
         ['{sb}/outdir', 'folder']),
    Case('convert-instances-out-inside-a-file', 'output path inside a file',
         lambda c: _convert(c, out=c.write('f', 'x').name + '/inst.json'),
         ['{sb}/f', 'not a folder']),
    Case('convert-instances-unknown-category', 'unknown key',
         lambda c: _convert(c, images=dict(_coco_images(), categories=[
             {'id': 3, 'name': 'spaceship'}])),
         ['{sb}/results.json', 'spaceship']),
    # --------------------------------------------------------- create-data
    Case('create-data-missing-root', 'missing input',
         lambda c: ['create-data', 'nuscenes', '--root', c.sb / 'nope',
                    '--out', c.sb / 'infos'], ['{sb}/nope']),
    Case('create-data-truncated-table', 'truncated JSON',
         lambda c: ['create-data', 'nuscenes', '--root', _tables_copy(
             c, 'sample', '[{"token": "ab'), '--out', c.sb / 'infos'],
         ['{sb}/nus/v1.0-trainval/sample.json', 'not valid JSON']),
    Case('create-data-table-not-a-list', 'wrong file content',
         lambda c: ['create-data', 'nuscenes', '--root', _tables_copy(
             c, 'scene', '{"a": 1}'), '--out', c.sb / 'infos'],
         ['{sb}/nus/v1.0-trainval/scene.json', 'list of records']),
    Case('create-data-out-is-a-file', 'output path is a file',
         lambda c: ['create-data', 'nuscenes', '--root', c.shared['world'],
                    '--out', c.write('infos', 'x')], ['{sb}/infos', 'is a file']),
    Case('create-data-out-inside-a-file', 'output path inside a file',
         lambda c: ['create-data', 'nuscenes', '--root', c.shared['world'],
                    '--out', c.write('f', 'x') / 'infos'],
         ['{sb}/f', 'is a file']),
    Case('create-data-wrong-version', 'wrong file content',
         lambda c: ['create-data', 'nuscenes', '--root', c.shared['world'],
                    '--version', 'v1.0-mini', '--out', c.sb / 'infos'],
         ['v1.0-mini']),
    # -------------------------------------------------------------- browse
    Case('browse-out-is-a-folder', 'output path is a folder',
         lambda c: ['browse', BEVDEPTH_CFG, '--out', _mkdir(c, 'pics')],
         ['{sb}/pics', 'folder']),
    Case('browse-out-inside-a-file', 'output path inside a file',
         lambda c: ['browse', BEVDEPTH_CFG, '--out', c.write('f', 'x') / 'a.png'],
         ['{sb}/f', 'not a folder']),
    Case('browse-config-syntax-error', 'config error',
         lambda c: ['browse', _syntax_error_config(c), '--out', c.sb / 'x.png'],
         ['{sb}/broken.py', 'line 2', 'syntax']),
    Case('browse-cfg-option-without-value', 'config error',
         lambda c: ['browse', BEVDEPTH_CFG, '--out', c.sb / 'x.png',
                    '--cfg-options', 'bev'], ['--cfg-options', "'bev'"]),
    Case('browse-stale-infos', 'stale info file',
         _stale_world, ['nuscenes_infos_train.pkl', '{sb}/world',
                        'calibration']),
    Case('browse-segmentor-short-rle', 'bad RLE',
         lambda c: _segmentor_world(c, _spoil_every_instance(
             segmentation=_short_rle(96, 176))),
         ['{sb}/world/instances2d/segmentor.json', 'samples/CAM_', '[0]',
          'pixels']),
    Case('browse-segmentor-bad-rle-character', 'bad RLE',
         lambda c: _segmentor_world(c, _spoil_every_instance(counts='0\x7f1')),
         ['{sb}/world/instances2d/segmentor.json', 'samples/CAM_',
          'character']),
    Case('browse-segmentor-nan-score', 'bad number',
         lambda c: _segmentor_world(c, _spoil_every_instance(
             score=float('nan'))),
         ['{sb}/world/instances2d/segmentor.json', 'samples/CAM_', 'score']),
    Case('browse-segmentor-truncated', 'truncated JSON',
         lambda c: _truncate_segmentor(c),
         ['{sb}/world/instances2d/segmentor.json', 'not valid JSON']),
    Case('browse-truncated-infos', 'truncated pickle',
         lambda c: _infos_dir(c, Path(c.shared['infos']['train'])
                              .read_bytes()[:200]),
         ['{sb}/infos/nuscenes_infos_train.pkl', 'pickle']),
    Case('browse-infos-not-a-pickle', 'wrong file content',
         lambda c: _infos_dir(c, b'{"metainfo": {}}'),
         ['{sb}/infos/nuscenes_infos_train.pkl', 'pickle']),
    Case('browse-infos-of-another-shape', 'wrong file content',
         lambda c: _infos_dir(c, pickle.dumps({'metainfo': {}, 'data_list': [
             1, 2]})), ['{sb}/infos/nuscenes_infos_train.pkl']),
    # --------------------------------------------------------------- train
    Case('train-work-dir-is-a-file', 'output path is a file',
         lambda c: ['train', BEVDEPTH_CFG, '--work-dir', c.write('wd', 'x')],
         ['{sb}/wd', 'is a file']),
    Case('train-work-dir-inside-a-file', 'output path inside a file',
         lambda c: ['train', BEVDEPTH_CFG, '--work-dir',
                    c.write('f', 'x') / 'wd'], ['{sb}/f', 'is a file']),
    Case('train-resume-in-empty-work-dir', 'resume without checkpoint',
         lambda c: _train(c, '--resume') if _mkdir(c, 'work') else None,
         ['{sb}/work', 'no checkpoint'], allow_new=RUN_LOGS, runner=True),
    Case('train-resume-from-a-folder', 'checkpoint path is a folder',
         lambda c: _train(c, '--resume', c.shared['ckpt_dir']),
         [str('{ckpt_dir}'), 'folder']),
    Case('train-resume-truncated-checkpoint', 'truncated checkpoint',
         lambda c: _train(c, '--resume', c.shared['ckpt']['truncated']),
         ['{ckpt_dir}/truncated.pth'], allow_new=RUN_LOGS, runner=True),
    Case('train-resume-weights-only-checkpoint', 'wrong file content',
         lambda c: _train(c, '--resume', c.shared['ckpt']['bevdepth']),
         ['{ckpt_dir}/bevdepth.pth', 'meta'], allow_new=RUN_LOGS, runner=True),
    Case('train-nan-loss', 'non-finite training',
         lambda c: _train(c, '--cfg-options', 'optim_wrapper.optimizer.lr=1e12'),
         ['iteration', 'loss'], allow_new=RUN_LOGS, runner=True),
    Case('train-load-from-other-model', 'checkpoint of another model',
         lambda c: _train(c, '--cfg-options',
                          f"load_from={c.shared['ckpt']['iabev']}"),
         ['{ckpt_dir}/iabev.pth', 'depth_net.'], allow_new=RUN_LOGS,
         runner=True),
    Case('train-config-syntax-error', 'config error',
         lambda c: ['train', _syntax_error_config(c), '--work-dir',
                    c.sb / 'work'], ['{sb}/broken.py', 'line 2']),
    Case('train-cfg-option-without-value', 'config error',
         lambda c: _train(c, '--cfg-options', 'train_cfg.max_iters'),
         ['--cfg-options', 'train_cfg.max_iters']),
    Case('train-cfg-option-not-a-number', 'config error',
         lambda c: _train(c, '--cfg-options', 'train_cfg.max_iters=abc'),
         ['train_cfg.max_iters', 'abc']),
    Case('train-zero-iterations', 'bad number',
         lambda c: _train(c, '--cfg-options', 'train_cfg.max_iters=-1'),
         ['train_cfg.max_iters', '-1']),
    # ---------------------------------------------------------------- test
    Case('test-missing-checkpoint', 'missing input',
         lambda c: _test(c, c.sb / 'nope.pth'), ['{sb}/nope.pth']),
    Case('test-checkpoint-is-a-folder', 'checkpoint path is a folder',
         lambda c: _test(c, c.shared['ckpt_dir']), ['{ckpt_dir}', 'folder']),
    Case('test-truncated-checkpoint', 'truncated checkpoint',
         lambda c: _test(c, c.shared['ckpt']['truncated']),
         ['{ckpt_dir}/truncated.pth', 'truncated'], allow_new=RUN_LOGS,
         runner=True),
    Case('test-text-file-checkpoint', 'wrong file content',
         lambda c: _test(c, c.shared['ckpt']['text']),
         ['{ckpt_dir}/text.pth'], allow_new=RUN_LOGS, runner=True),
    Case('test-nan-checkpoint', 'non-finite checkpoint',
         lambda c: _test(c, c.shared['ckpt']['nan']),
         ['{ckpt_dir}/nan.pth', 'NaN'], allow_new=RUN_LOGS, runner=True),
    Case('test-checkpoint-of-bevdepth-for-iabev', 'checkpoint of another model',
         lambda c: _test(c, c.shared['ckpt']['bevdepth'], IABEV_CFG),
         ['{ckpt_dir}/bevdepth.pth', 'missing', '--no-strict'],
         allow_new=RUN_LOGS, runner=True),
    Case('test-checkpoint-of-iabev-for-bevdepth', 'checkpoint of another model',
         lambda c: _test(c, c.shared['ckpt']['iabev']),
         ['{ckpt_dir}/iabev.pth', 'does not have'], allow_new=RUN_LOGS,
         runner=True),
    Case('test-checkpoint-of-other-widths', 'checkpoint of another model',
         lambda c: _test(c, c.shared['ckpt']['wide']),
         ['{ckpt_dir}/wide.pth', 'size mismatch'], allow_new=RUN_LOGS,
         runner=True),
    Case('test-work-dir-is-a-file', 'output path is a file',
         lambda c: ['test', BEVDEPTH_CFG, c.shared['ckpt']['bevdepth'],
                    '--work-dir', c.write('wd', 'x')], ['{sb}/wd', 'is a file']),
    # ------------------------------------------------------------- ablate
    Case('ablate-unknown-arm', 'unknown key',
         lambda c: ['ablate', '--arms', 'baseline', 'spm_plus',
                    '--work-dir', c.sb / 'w', '--data-dir', c.sb / 'd'],
         ['--arms', 'spm_plus']),
    Case('ablate-same-world-twice', 'bad number',
         lambda c: ['ablate', '--pretrain-seed', '0', '--eval-seed', '0',
                    '--work-dir', c.sb / 'w', '--data-dir', c.sb / 'd',
                    '--out', c.sb / 'f.json'],
         ['must differ'], allow_new=['w']),
    Case('ablate-out-inside-a-file', 'output path inside a file',
         lambda c: ['ablate', '--out', c.write('f', 'x') / 'r.json',
                    '--work-dir', c.sb / 'w', '--data-dir', c.sb / 'd'],
         ['{sb}/f']),
    Case('ablate-zero-iterations', 'bad number',
         lambda c: ['ablate', '--iters', '0', '--work-dir', c.sb / 'w',
                    '--data-dir', c.sb / 'd', '--out', c.sb / 'f.json'],
         ['--iters'], allow_new=['w']),
    Case('ablate-unknown-group', 'unknown key',
         lambda c: ['ablate', '--arms', 'table6', '--work-dir', c.sb / 'w',
                    '--data-dir', c.sb / 'd'],
         ['--arms', 'table6', 'table4']),
    Case('ablate-holdout-without-select', 'bad number',
         lambda c: ['ablate', '--holdout-scenes', '2', '--work-dir',
                    c.sb / 'w', '--data-dir', c.sb / 'd'],
         ['--holdout-scenes', '--select']),
    Case('ablate-holdout-zero-scenes', 'bad number',
         lambda c: ['ablate', '--select', '--holdout-scenes', '0',
                    '--work-dir', c.sb / 'w', '--data-dir', c.sb / 'd'],
         ['--holdout-scenes', '0']),
    Case('ablate-holdout-leaves-no-fit-scene', 'bad number',
         lambda c: _ablate_select(c, '--holdout-scenes', '1'),
         ['--holdout-scenes 1', 'nuscenes_infos_train.pkl',
          '1 train scene']),
    Case('ablate-select-into-the-final-table', 'overwrite of user files',
         lambda c: ['ablate', '--select', '--out', c.write(
             'fidelity.json', {'protocol': {'iters': 200}}),
             '--work-dir', c.sb / 'w', '--data-dir', c.sb / 'd'],
         ['--out', '{sb}/fidelity.json', "'final' table"]),
    Case('ablate-select-in-a-final-work-dir', 'overwrite of user files',
         lambda c: ['ablate', '--select', '--work-dir', c.write(
             'w/ablation_state.json', {'protocol': {'iters': 200},
                                       'runs': {}}).parent,
             '--out', c.sb / 'f.json', '--data-dir', c.sb / 'd'],
         ['{sb}/w/ablation_state.json', "'final' protocol", '--work-dir']),
    # ------------------------------------------------------------- export
    Case('export-missing-checkpoint', 'missing input',
         lambda c: ['export', BEVDEPTH_CFG, c.sb / 'nope.pth', '--out',
                    c.sb / 'onnx'], ['{sb}/nope.pth']),
    Case('export-out-inside-a-file', 'output path inside a file',
         lambda c: ['export', BEVDEPTH_CFG, c.shared['ckpt']['bevdepth'],
                    '--out', c.write('f', 'x') / 'onnx'], ['{sb}/f']),
    # ---------------------------------------------------- diagnose-stereo
    Case('diagnose-stereo-missing-checkpoint', 'missing input',
         lambda c: ['diagnose-stereo', IABEV_CFG, c.sb / 'nope.pth'],
         ['{sb}/nope.pth']),
    Case('diagnose-stereo-model-without-stereo', 'wrong file content',
         lambda c: ['diagnose-stereo', BEVDEPTH_CFG,
                    c.shared['ckpt']['bevdepth']], ['no stereo'],
         runner=True),
    # ------------------------------------------------------------ evaluate
    Case('evaluate-out-is-a-file', 'output path is a file',
         lambda c: _evaluate(c, out=c.write('m', 'x').name),
         ['{sb}/m', 'is a file']),
    Case('evaluate-out-inside-a-file', 'output path inside a file',
         lambda c: _evaluate(c, out=str(c.write('f', 'x').name) + '/m'),
         ['{sb}/f', 'is a file']),
    Case('evaluate-results-is-a-folder', 'input path is a folder',
         lambda c: _evaluate(c, results=_mkdir(c, 'r')), ['{sb}/r', 'folder']),
    Case('evaluate-infos-is-a-folder', 'input path is a folder',
         lambda c: _evaluate(c, infos=_mkdir(c, 'i')), ['{sb}/i', 'folder']),
    Case('evaluate-truncated-infos', 'truncated pickle',
         lambda c: _evaluate(c, infos=c.write('cut.pkl', Path(
             c.shared['infos']['val']).read_bytes()[:100])),
         ['{sb}/cut.pkl', 'pickle']),
    Case('evaluate-truncated-results', 'truncated JSON',
         lambda c: _evaluate(c, results=c.write('cut.json', '{"meta": {')),
         ['{sb}/cut.json', 'JSON']),
    Case('evaluate-nan-box', 'bad number',
         lambda c: _evaluate(c, results=_results(c, _nan_box)),
         ['{sb}/results_nusc.json', 'translation', 'NaN']),
    Case('evaluate-devkit-refused-results', 'partial output',
         lambda c: ['evaluate', _results(c, lambda d, t: d['results'].pop(
             t[0])), '--backend', 'devkit', '--data-root', c.shared['world'],
             '--out', c.sb / 'metrics'], ['{sb}/results_nusc.json']),
    Case('evaluate-devkit-truncated-table', 'truncated JSON',
         lambda c: ['evaluate', _results(c), '--backend', 'devkit',
                    '--data-root', _tables_copy(c, 'scene', '[{"tok'),
                    '--out', c.sb / 'metrics'],
         ['{sb}/nus/v1.0-trainval/scene.json', 'not valid JSON']),
    # ---------------------------------------------------------------- demo
    Case('demo-data-root-holds-user-files', 'overwrite of user files',
         lambda c: _demo(c, _user_folder(c), '--work-dir', c.sb / 'work'),
         ['{sb}/thesis', 'no synthetic world']),
    Case('demo-world-of-other-parameters', 'stale info file',
         lambda c: _demo(c, c.copy_world(infos=True), '--work-dir',
                         c.sb / 'work', '--seed', '1'),
         ['{sb}/world', 'seed']),
    Case('demo-work-dir-is-a-file', 'output path is a file',
         lambda c: _demo(c, c.copy_world(infos=True), '--work-dir',
                         c.write('wd', 'x')), ['{sb}/wd', 'is a file']),
]


# ---------------------------------------------------------------- fixtures
@pytest.fixture(scope='module')
def shared(synthetic_root, synthetic_infos, tmp_path_factory):
    """The session world and infos, and the checkpoints the cases feed:
    BEVDepth / IA-BEV weights of the tiny configs (untrained), one with a
    NaN, one of other widths, a truncated one, a text file."""
    import mmengine.config.config as mm_config
    import torch
    from mmengine.config import Config
    from mmengine.registry import DefaultScope

    from iabev_plugin.registry import MODELS
    ckpt_dir = tmp_path_factory.mktemp('ckpts')
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    with pytest.MonkeyPatch.context() as mp:
        # mmengine formats a config with yapf several times per run (seconds
        # on the shared cores); the identity keeps it valid Python.
        mp.setattr(mm_config, 'FormatCode', lambda text, **kw: (text, False))
        mp.setenv('IABEV_TINY_DATA_ROOT', f'{synthetic_root}/')
        mp.setenv('IABEV_TINY_INFO_ROOT',
                  f"{Path(synthetic_infos['train']).parent}/")

        def weights(config, **model_over):
            cfg = Config.fromfile(config)
            model_cfg = copy.deepcopy(cfg.model)
            for key, value in model_over.items():
                model_cfg[key].update(value)
            with DefaultScope.overwrite_default_scope('iabev'):
                return MODELS.build(model_cfg).state_dict()

        paths = {}

        def save(name, state):
            paths[name] = ckpt_dir / f'{name}.pth'
            torch.save({'state_dict': state}, paths[name])

        bevdepth = weights(BEVDEPTH_CFG)
        save('bevdepth', bevdepth)
        save('iabev', weights(IABEV_CFG))
        save('wide', weights(BEVDEPTH_CFG, depth_net=dict(mid_channels=24)))
        nan = dict(bevdepth)
        key = next(k for k, v in nan.items() if v.is_floating_point())
        nan[key] = torch.full_like(nan[key], float('nan'))
        save('nan', nan)
        paths['truncated'] = ckpt_dir / 'truncated.pth'
        paths['truncated'].write_bytes(paths['bevdepth'].read_bytes()[:5000])
        paths['text'] = ckpt_dir / 'text.pth'
        paths['text'].write_text('not a checkpoint\n')
        yield {'world': Path(synthetic_root), 'infos': synthetic_infos,
               'infos_dir': Path(synthetic_infos['train']).parent,
               'ckpt_dir': ckpt_dir, 'ckpt': paths}
    torch.set_num_threads(threads)


def run_case(case: Case, shared: dict, tmp_path: Path, capsys,
             monkeypatch) -> dict:
    """Run one case; returns its outcome (and what the checks need)."""
    sb = tmp_path / 'sb'
    sb.mkdir()
    ctx = Ctx(sb, shared)
    ctx.tiny_data(data_root=shared['world'], info_root=shared['infos_dir'])
    argv = [str(a) for a in case.setup(ctx)]
    for key, value in ctx.env.items():
        monkeypatch.setenv(key, value)
    roots = [sb, shared['world'], shared['infos_dir'], shared['ckpt_dir']]
    before = _checksums(roots)
    capsys.readouterr()
    if case.runner:   # mmengine names runs by the second they start in
        while int(time.time()) <= int(_last_runner_end[0]):
            time.sleep(0.05)
    escaped = None
    try:
        rc = main(argv)
    except SystemExit as err:      # argparse's usage errors
        rc = err.code
    except BaseException as err:   # a traceback for the user
        rc, escaped = 1, ''.join(traceback.format_exception(err))
    finally:
        _last_runner_end[0] = time.time()
    out, err = capsys.readouterr()
    after = _checksums(roots)
    changed = sorted(p for p, h in before.items() if after.get(p) != h)
    new = sorted(set(after) - set(before))
    allowed = [p for p in new if Path(p).is_relative_to(sb)
               and any(fnmatch.fnmatch(Path(p).relative_to(sb).as_posix(), g)
                       for g in case.allow_new)]
    forbidden = [p for p in new if p not in allowed
                 or p.endswith('.pth') or '/.' in p]
    fmt = dict(sb=sb, ckpt_dir=shared['ckpt_dir'])
    expect = [e.format(**fmt) for e in case.expect]
    lines = [ln for ln in err.splitlines()
             if ln.startswith(f'iabev {case.command}: error:')
             or ln.startswith('iabev ') and 'error:' in ln]
    message = ' '.join(lines)
    # (mmengine loggers of earlier in-process runs may hold a closed capture
    # stream: logging then prints '--- Logging error ---' and a traceback of
    # its own, an artefact of running many commands in one process)
    has_traceback = escaped is not None or (
        err.count('Traceback (most recent') > err.count('--- Logging error'))
    if changed:
        outcome = 'data loss'
    elif has_traceback:
        outcome = 'traceback'
    elif rc == 0:
        outcome = 'silent'
    elif forbidden:
        outcome = 'partial output'
    elif len(lines) != 1 or not all(e in message for e in expect):
        outcome = 'unclear'
    else:
        outcome = 'clear'
    result = dict(case=case.name, kind=case.kind, command=case.command,
                  outcome=outcome, rc=rc, message=message[:500],
                  changed=changed[:5], forbidden=forbidden[:5],
                  expect=expect, traceback=(escaped or '')[-1500:],
                  stderr=err[-2000:])
    if REPORT:
        with open(REPORT, 'a') as f:
            f.write(json.dumps(result, default=str) + '\n')
    return result


@pytest.mark.parametrize('case', CASES, ids=[c.name for c in CASES])
def test_bad_input(case, shared, tmp_path, capsys, monkeypatch):
    r = run_case(case, shared, tmp_path, capsys, monkeypatch)
    assert r['changed'] == [], f'files changed or deleted: {r["changed"]}'
    assert not r['traceback'], r['traceback']
    assert r['rc'] not in (0, None), f'exit code {r["rc"]} (silent result)'
    assert r['forbidden'] == [], f'left behind: {r["forbidden"]}'
    assert r['message'], 'no one-line error on stderr'
    for text in r['expect']:
        assert text in r['message'], (text, r['message'])
    assert r['outcome'] == 'clear'


def test_partial_load_is_allowed_when_asked(shared, tmp_path, capsys):
    """The control of the strict cases: ``--no-strict`` tests the IA-BEV
    config with the BEVDepth checkpoint (its matching weights), warning."""
    while int(time.time()) <= int(_last_runner_end[0]):
        time.sleep(0.05)
    try:
        rc = main(['test', IABEV_CFG, str(shared['ckpt']['bevdepth']),
                   '--work-dir', str(tmp_path / 'work'), '--no-strict'])
    finally:
        _last_runner_end[0] = time.time()
    assert rc == 0
    assert 'NuScenes/mAP' in capsys.readouterr().out
    log = next((tmp_path / 'work').glob('*/*.log')).read_text()
    assert 'partial load (--no-strict)' in log and 'missing' in log


def test_cases_cover_every_command_and_kind():
    from iabev_plugin.cli import COMMANDS
    commands = {c.command for c in CASES}
    assert commands == {c.replace('_', '-') for c in COMMANDS}
    assert len(CASES) >= 40 and len({c.kind for c in CASES}) >= 20
    assert len({c.name for c in CASES}) == len(CASES)


def table(rows: List[dict]) -> str:
    """Outcome counts by kind (the issue's table), as Markdown."""
    kinds = sorted({r['kind'] for r in rows})
    head = '| kind | cases | ' + ' | '.join(OUTCOMES) + ' |'
    lines = [head, '|' + '---|' * (len(OUTCOMES) + 2)]
    for kind in kinds + ['total']:
        sel = [r for r in rows if kind in ('total', r['kind'])]
        counts = [sum(r['outcome'] == o for r in sel) for o in OUTCOMES]
        lines.append(f'| {kind} | {len(sel)} | '
                     + ' | '.join(str(n) for n in counts) + ' |')
    return '\n'.join(lines)


if __name__ == '__main__':   # python tests/commands/test_bad_input.py REPORT
    for report in sys.argv[1:]:
        rows = [json.loads(line) for line in Path(report).read_text()
                .splitlines()]
        print(f'{report}: {len(rows)} cases\n{table(rows)}\n')
        for r in rows:
            print(f"  {r['outcome']:<15} {r['case']}: {r['message'][:160]}")
