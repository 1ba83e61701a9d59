"""Bad-input sweep (issue 23 item 5): hand-written bad inputs, each run as a
real ``python -m iabev_plugin ...`` subprocess in its own temporary folder,
and classified automatically.

None of these cases is one that ``tests/property/`` generates or that
``tests/commands/test_bad_input.py`` lists: they are kept aside to check the
*classes* of bad input, not the examples.  Every case has a short name, the
subcommand, one of the 16 input kinds (``KINDS``) and the strings of which
its error line must name at least one (the file, record or key).

Verdict rules (first match wins, worst first):

* ``data loss``: a file that existed before the run (in the case's folder or
  the shared world / infos / checkpoints) was changed or removed (sha1
  before and after);
* ``traceback``: ``Traceback (most recent call last)`` in stderr;
* ``silent wrong result``: exit 0 for a bad input (or a run past the time
  limit that was still working on it);
* ``leftover files``: exit != 0 and a new file other than the case's allowed
  outputs (a run's log folder is allowed; a checkpoint, a hidden temporary
  or an output of the refused command never);
* ``unclear error``: exit != 0, but not exactly one ``iabev CMD: error:`` (or
  argparse usage) line, or a line that names none of the case's strings;
* ``clear error``: otherwise.

Run (from the repository root; about 15-25 min on 2 busy cores)::

    python benchmarks/bad_input_sweep.py [--jobs 3] [--only NAME ...]

It prints the table and writes ``benchmarks/results/bad_input_sweep.json``.
``PYTHONPATH`` decides which checkout of ``iabev_plugin`` is rated (default:
this repository's).
"""
from __future__ import annotations

import argparse
import copy
import fnmatch
import hashlib
import json
import os
import pickle
import platform
import shutil
import subprocess
import sys
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Dict, List, Optional, Sequence

REPO = Path(__file__).resolve().parents[1]
CONFIGS = REPO / 'configs' / 'tests'
BEVDEPTH_CFG = str(CONFIGS / 'bevdepth_tiny_synthetic.py')
IABEV_CFG = str(CONFIGS / 'iabev_tiny_synthetic.py')
OUT_JSON = REPO / 'benchmarks' / 'results' / 'bad_input_sweep.json'
# the world the shared fixtures render (tests/conftest.py's SYNTH_TINY)
WORLD = dict(num_scenes=2, num_val_scenes=1, samples_per_scene=4, num_cams=6,
             image_size=(96, 176), seed=0, version='v1.0-trainval',
             lidar_azimuth_bins=360)
TABLES = 'v1.0-trainval'
CASE_TIMEOUT_S = 240
VERDICTS = ('clear error', 'unclear error', 'traceback',
            'silent wrong result', 'leftover files', 'data loss')
COMMANDS = ('make-synthetic', 'convert-instances', 'create-data', 'browse',
            'train', 'test', 'evaluate', 'demo', 'ablate', 'diagnose-stereo',
            'export')
KINDS = {
    'info-pickle': 'an info .pkl of create-data',
    'results-json': 'a nuScenes detection results JSON',
    'coco-results': 'COCO instance-segmentation results (convert-instances)',
    'coco-images': 'the COCO images / categories file',
    'instance-file': "a 2D instance file (the world's segmentor.json)",
    'checkpoint': 'a .pth checkpoint',
    'config-file': 'a config file (Python)',
    'cfg-options': '--cfg-options overrides',
    'config-values': 'numbers in a config',
    'world-folder': 'a synthetic world folder',
    'nuscenes-tables': 'the nuScenes JSON tables',
    'sample-files': 'image / LiDAR files of a database',
    'cli-numbers': 'numeric flags',
    'cli-paths': 'output / input path flags',
    'state-json': "ablate's state / result JSON",
    'environment': 'environment variables',
}
RUN_LOGS = ('work', 'work/*', 'work/*/*', 'work/*/vis_data/*')


# ------------------------------------------------------------- sandboxes
def _checksums(roots: Sequence[Path]) -> Dict[str, str]:
    sums = {}
    for root in roots:
        for path in sorted(Path(root).rglob('*')):
            if path.is_symlink():
                sums[str(path)] = f'<link {os.readlink(path)}>'
            elif path.is_file():
                sums[str(path)] = hashlib.sha1(path.read_bytes()).hexdigest()
            elif path.is_dir():
                sums[str(path)] = '<dir>'
    return sums


@dataclass
class Ctx:
    """What a case's setup works with: its folder ``sb`` and the shared,
    read-only fixtures."""
    sb: Path
    shared: dict
    env: Dict[str, str] = field(default_factory=dict)

    def write(self, rel: str, content) -> Path:
        path = self.sb / rel
        path.parent.mkdir(parents=True, exist_ok=True)
        if isinstance(content, bytes):
            path.write_bytes(content)
        elif isinstance(content, str):
            path.write_text(content)
        else:
            path.write_text(json.dumps(content))
        return path

    def world(self, rel: str = 'world', infos: bool = False) -> Path:
        dst = self.sb / rel
        shutil.copytree(self.shared['world'], dst,
                        ignore=shutil.ignore_patterns('*.pkl'))
        if infos:
            for split in ('train', 'val'):
                shutil.copy(self.shared['infos'][split], dst)
        return dst

    def edit_table(self, world: Path, table: str,
                   edit: Callable[[list], Optional[str]]) -> str:
        """Apply ``edit`` to a table of ``world``; returns what it names."""
        path = world / TABLES / f'{table}.json'
        records = json.loads(path.read_text())
        named = edit(records)
        path.write_text(json.dumps(records))
        return named

    def infos(self, edit: Callable[[dict], None], split: str = 'val',
              rel: str = 'infos') -> Path:
        """A copy of the shared infos whose ``split`` file ``edit`` changed;
        the tiny configs are pointed at it."""
        folder = self.sb / rel
        folder.mkdir(parents=True, exist_ok=True)
        for s in ('train', 'val'):
            shutil.copy(self.shared['infos'][s], folder)
        path = folder / f'nuscenes_infos_{split}.pkl'
        doc = pickle.loads(path.read_bytes())
        edit(doc)
        path.write_bytes(pickle.dumps(doc))
        self.env['IABEV_TINY_INFO_ROOT'] = f'{folder}/'
        return path

    def config(self, body: str, base: str = BEVDEPTH_CFG,
               name: str = 'my_config.py') -> Path:
        return self.write(name, f'_base_ = [{base!r}]\n{body}\n')


@dataclass
class Case:
    name: str
    command: str
    kind: str
    setup: Callable[[Ctx], List]
    names: Sequence[str]             # the error line names at least one
    allow: Sequence[str] = ()        # fnmatch patterns of allowed new files
    note: str = ''                   # whose fix a case waits for, if known

    def __post_init__(self):
        assert self.command in COMMANDS, self.command
        assert self.kind in KINDS, self.kind


# -------------------------------------------------------- input builders
def _coco_images(**over):
    doc = {'images': [{'id': 1, 'file_name': 'samples/CAM_FRONT/a.jpg',
                       'height': 4, 'width': 6}],
           'categories': [{'id': 3, 'name': 'car'}]}
    doc['images'][0].update(over)
    return doc


def _coco_result(**over):
    r = {'image_id': 1, 'category_id': 3, 'score': 0.8,
         'segmentation': {'size': [4, 6], 'counts': '9220003'},   # m[1:3, 2:5]
         'bbox': [2, 1, 3, 2]}
    r.update(over)
    return r


def _ci(ctx: Ctx, results=None, images=None, out='inst.json', *extra):
    res = results if isinstance(results, Path) else ctx.write(
        'coco_results.json', [_coco_result()] if results is None else results)
    img = images if isinstance(images, Path) else ctx.write(
        'coco_images.json', _coco_images() if images is None else images)
    return ['convert-instances', res, '--images', img, '--out',
            ctx.sb / out if isinstance(out, str) else out, *extra]


def _val_tokens(ctx: Ctx) -> List[str]:
    doc = pickle.loads(Path(ctx.shared['infos']['val']).read_bytes())
    return [i['token'] for i in doc['data_list']]


def _good_box(token: str) -> dict:
    return {'sample_token': token, 'translation': [600.0, 1600.0, 1.0],
            'size': [1.9, 4.5, 1.6], 'rotation': [1.0, 0.0, 0.0, 0.0],
            'velocity': [0.0, 0.0], 'detection_name': 'car',
            'detection_score': 0.5, 'attribute_name': 'vehicle.parked'}


def _results(ctx: Ctx, edit=None, raw: Optional[str] = None) -> Path:
    """A results file (one box on the first val sample) that ``edit``
    spoils; ``raw`` replaces the text of that box's JSON as written."""
    tokens = _val_tokens(ctx)
    doc = {'meta': {'use_camera': True}, 'results': {t: [] for t in tokens}}
    doc['results'][tokens[0]].append(_good_box(tokens[0]))
    if edit is not None:
        edit(doc, tokens)
    text = json.dumps(doc)
    if raw is not None:
        text = text.replace(raw[0], raw[1])
    return ctx.write('results_nusc.json', text)


def _evaluate(ctx: Ctx, results: Path, infos=None, *extra) -> List:
    return ['evaluate', results, '--infos', infos or ctx.shared['infos']['val'],
            '--out', ctx.sb / 'metrics', *extra]


def _box(doc, tokens, **over):
    doc['results'][tokens[0]][0].update(over)


def _first_instance(doc) -> dict:
    return next(i for info in doc['data_list'] for i in info['instances'])


def _first_image(doc) -> dict:
    info = doc['data_list'][0]
    return info['images'][sorted(info['images'])[0]]


def _segmentor(ctx: Ctx, edit: Callable[[dict], None]) -> List:
    world = ctx.world(infos=True)
    path = world / 'instances2d' / 'segmentor.json'
    doc = json.loads(path.read_text())
    edit(doc)
    path.write_text(json.dumps(doc))
    ctx.env['IABEV_TINY_DATA_ROOT'] = f'{world}/'
    ctx.env['IABEV_TINY_INFO_ROOT'] = f'{world}/'
    return ['browse', BEVDEPTH_CFG, '--out', ctx.sb / 'x.png']


def _every_entry(edit: Callable[[dict], None]) -> Callable[[dict], None]:
    def run(doc):
        for entries in doc['images'].values():
            for entry in entries:
                edit(entry)
    return run


def _create_data(ctx: Ctx, world: Path, *extra) -> List:
    return ['create-data', 'nuscenes', '--root', world, '--out',
            ctx.sb / 'infos_out', '--no-progress', *extra]


def _world_table(ctx: Ctx, table: str, edit) -> List:
    world = ctx.world()
    ctx.edit_table(world, table, edit)
    return _create_data(ctx, world)


def _cam_calib(records):
    return next(r for r in records if r['camera_intrinsic'])


def _browse(ctx: Ctx, *extra) -> List:
    return ['browse', BEVDEPTH_CFG, '--out', ctx.sb / 'x.png', *extra]


def _train(ctx: Ctx, config=BEVDEPTH_CFG, *extra) -> List:
    return ['train', config, '--work-dir', ctx.sb / 'work', *extra]


def _test(ctx: Ctx, ckpt, config=BEVDEPTH_CFG, *extra) -> List:
    return ['test', config, ckpt, '--work-dir', ctx.sb / 'work', *extra]


def _demo(ctx: Ctx, *extra) -> List:
    return ['demo', '--config', BEVDEPTH_CFG, '--data-root', ctx.sb / 'demo',
            '--work-dir', ctx.sb / 'work', '--no-progress', *extra]


def _ablate(ctx: Ctx, *extra) -> List:
    return ['ablate', '--work-dir', ctx.sb / 'work', '--data-dir',
            ctx.sb / 'data', '--out', ctx.sb / 'fidelity.json', *extra]


def _export(ctx: Ctx, ckpt, *extra) -> List:
    return ['export', BEVDEPTH_CFG, ckpt, '--out', ctx.sb / 'onnx',
            '--samples', '1', *extra]


def _ck(name: str) -> Callable[[Ctx], Path]:
    return lambda c: c.shared['ckpt'][name]


def _seg_user_world(ctx: Ctx) -> Path:
    world = ctx.world()
    (world / TABLES / 'my_notes.json').write_text('{"keep": true}')
    return world


# ------------------------------------------------------------- the cases
C = Case
CASES: List[Case] = [
    # ------------------------------------------------------ make-synthetic
    C('ms-scenes-negative', 'make-synthetic', 'cli-numbers',
      lambda c: ['make-synthetic', '--out', c.sb / 'w', '--scenes', '-3'],
      ['scenes']),
    C('ms-samples-zero', 'make-synthetic', 'cli-numbers',
      lambda c: ['make-synthetic', '--out', c.sb / 'w',
                 '--samples-per-scene', '0'], ['samples']),
    C('ms-val-scenes-above-scenes', 'make-synthetic', 'cli-numbers',
      lambda c: ['make-synthetic', '--out', c.sb / 'w', '--scenes', '1',
                 '--val-scenes', '5'], ['val']),
    C('ms-val-scenes-negative', 'make-synthetic', 'cli-numbers',
      lambda c: ['make-synthetic', '--out', c.sb / 'w', '--val-scenes', '-1'],
      ['val']),
    C('ms-image-size-one-value', 'make-synthetic', 'cli-numbers',
      lambda c: ['make-synthetic', '--out', c.sb / 'w', '--image-size', '64'],
      ['--image-size']),
    C('ms-image-size-float', 'make-synthetic', 'cli-numbers',
      lambda c: ['make-synthetic', '--out', c.sb / 'w', '--image-size',
                 '64.5', '96'], ['--image-size', '64.5']),
    C('ms-image-size-huge', 'make-synthetic', 'cli-numbers',
      lambda c: ['make-synthetic', '--out', c.sb / 'w', '--image-size',
                 '200000', '200000', '--scenes', '1'], ['image_size',
                                                        '--image-size'],
      note='size limit: safety23 (generator size checks)'),
    C('ms-moving-share-above-one', 'make-synthetic', 'cli-numbers',
      lambda c: ['make-synthetic', '--out', c.sb / 'w', '--moving-share',
                 '1.5'], ['moving', '1.5']),
    C('ms-moving-share-nan', 'make-synthetic', 'cli-numbers',
      lambda c: ['make-synthetic', '--out', c.sb / 'w', '--moving-share',
                 'nan'], ['moving', 'nan']),
    C('ms-moving-share-words', 'make-synthetic', 'cli-numbers',
      lambda c: ['make-synthetic', '--out', c.sb / 'w', '--moving-share',
                 'half'], ['moving', 'half']),
    C('ms-version-unknown', 'make-synthetic', 'cli-numbers',
      lambda c: ['make-synthetic', '--out', c.sb / 'w', '--version', 'v2.0'],
      ['--version', 'v2.0']),
    C('ms-seed-negative', 'make-synthetic', 'cli-numbers',
      lambda c: ['make-synthetic', '--out', c.sb / 'w', '--seed', '-1',
                 '--scenes', '1', '--samples-per-scene', '1', '--cams', '1',
                 '--image-size', '32', '64', '--no-progress'], ['seed']),
    C('ms-out-empty-string', 'make-synthetic', 'cli-paths',
      lambda c: ['make-synthetic', '--out', '', '--scenes', '1',
                 '--samples-per-scene', '1', '--cams', '1', '--image-size',
                 '32', '64', '--no-progress'], ['--out'],
      note='path check: safety23'),
    C('ms-existing-world-no-overwrite', 'make-synthetic', 'world-folder',
      lambda c: ['make-synthetic', '--out', c.world(), '--scenes', '1',
                 '--samples-per-scene', '1', '--cams', '1', '--image-size',
                 '32', '64', '--no-progress'], ['--overwrite', 'world']),
    C('ms-overwrite-keeps-user-table', 'make-synthetic', 'world-folder',
      lambda c: ['make-synthetic', '--out', _seg_user_world(c), '--overwrite',
                 '--scenes', '1', '--samples-per-scene', '1', '--cams', '1',
                 '--image-size', '32', '64', '--no-progress'],
      ['my_notes.json'], note='--overwrite manifest: safety23'),
    # --------------------------------------------------- convert-instances
    C('ci-segmentation-empty-list', 'convert-instances', 'coco-results',
      lambda c: _ci(c, [_coco_result(segmentation=[])]),
      ['coco_results.json', 'segmentation']),
    C('ci-polygon-odd-count', 'convert-instances', 'coco-results',
      lambda c: _ci(c, [_coco_result(segmentation=[[1, 1, 3, 1, 3]])]),
      ['coco_results.json', 'polygon']),
    C('ci-polygon-strings', 'convert-instances', 'coco-results',
      lambda c: _ci(c, [_coco_result(segmentation=[['1', '1', '3', '1', '3',
                                                    '3']])]),
      ['coco_results.json', 'polygon']),
    C('ci-uncompressed-rle-negative', 'convert-instances', 'coco-results',
      lambda c: _ci(c, [_coco_result(segmentation={'size': [4, 6],
                                                   'counts': [-2, 26]})]),
      ['coco_results.json', 'counts']),
    C('ci-rle-size-zero', 'convert-instances', 'coco-results',
      lambda c: _ci(c, [_coco_result(segmentation={'size': [0, 6],
                                                   'counts': '0'})]),
      ['coco_results.json', 'size']),
    C('ci-bbox-negative-width', 'convert-instances', 'coco-results',
      lambda c: _ci(c, [_coco_result(bbox=[1, 1, -2, 2])]),
      ['coco_results.json', 'bbox']),
    C('ci-bbox-strings', 'convert-instances', 'coco-results',
      lambda c: _ci(c, [_coco_result(bbox=['a', 1, 2, 2])]),
      ['coco_results.json', 'bbox']),
    C('ci-score-string', 'convert-instances', 'coco-results',
      lambda c: _ci(c, [_coco_result(score='0.9')]),
      ['coco_results.json', 'score']),
    C('ci-score-bool', 'convert-instances', 'coco-results',
      lambda c: _ci(c, [_coco_result(score=True)]),
      ['coco_results.json', 'score']),
    C('ci-image-id-unknown', 'convert-instances', 'coco-results',
      lambda c: _ci(c, [_coco_result(image_id=99)]),
      ['coco_results.json', 'image_id']),
    C('ci-results-dict', 'convert-instances', 'coco-results',
      lambda c: _ci(c, {'annotations': []}), ['coco_results.json', 'list']),
    C('ci-result-is-number', 'convert-instances', 'coco-results',
      lambda c: _ci(c, [7]), ['coco_results.json', 'result [0]']),
    C('ci-images-height-zero', 'convert-instances', 'coco-images',
      lambda c: _ci(c, images=_coco_images(height=0)),
      ['coco_images.json', 'height']),
    C('ci-images-height-string', 'convert-instances', 'coco-images',
      lambda c: _ci(c, images=_coco_images(height='4')),
      ['coco_images.json', 'height']),
    C('ci-images-not-utf8', 'convert-instances', 'coco-images',
      lambda c: _ci(c, images=c.write('coco_images.json',
                                      b'\xff\xfe\x00garbage')),
      ['coco_images.json']),
    C('ci-images-categories-not-list', 'convert-instances', 'coco-images',
      lambda c: _ci(c, images=dict(_coco_images(), categories={'car': 3})),
      ['coco_images.json', 'categories']),
    C('ci-score-thr-nan', 'convert-instances', 'cli-numbers',
      lambda c: _ci(c, None, None, 'inst.json', '--score-thr', 'nan'),
      ['--score-thr'], note='flag range: safety23'),
    C('ci-score-thr-above-one', 'convert-instances', 'cli-numbers',
      lambda c: _ci(c, None, None, 'inst.json', '--score-thr', '2'),
      ['--score-thr'], note='flag range: safety23'),
    C('ci-category-map-no-equals', 'convert-instances', 'cli-numbers',
      lambda c: _ci(c, None, None, 'inst.json', '--category-map', 'car'),
      ['--category-map', 'car']),
    C('ci-category-map-unknown-target', 'convert-instances', 'cli-numbers',
      lambda c: _ci(c, None, None, 'inst.json', '--category-map',
                    'car=spaceship'), ['spaceship']),
    C('ci-classes-unknown', 'convert-instances', 'cli-numbers',
      lambda c: _ci(c, None, None, 'inst.json', '--classes', 'car', 'ufo'),
      ['ufo']),
    C('ci-out-is-the-results', 'convert-instances', 'cli-paths',
      lambda c: _ci(c, None, None, c.write('coco_results.json',
                                           [_coco_result()])),
      ['--out', 'coco_results.json'], note='output vs input: safety23'),
    C('ci-out-is-the-images', 'convert-instances', 'cli-paths',
      lambda c: _ci(c, None, None, c.write('coco_images.json',
                                           _coco_images())),
      ['--out', 'coco_images.json'], note='output vs input: safety23'),
    # --------------------------------------------------------- create-data
    C('cd-intrinsic-string', 'create-data', 'nuscenes-tables',
      lambda c: _world_table(c, 'calibrated_sensor', lambda r: _cam_calib(
          r).update(camera_intrinsic='fx=500')), ['camera_intrinsic']),
    C('cd-intrinsic-negative-focal', 'create-data', 'nuscenes-tables',
      lambda c: _world_table(c, 'calibrated_sensor', lambda r: _cam_calib(
          r)['camera_intrinsic'][1].__setitem__(1, -300.0)),
      ['camera_intrinsic']),
    C('cd-intrinsic-null', 'create-data', 'nuscenes-tables',
      lambda c: _world_table(c, 'calibrated_sensor', lambda r: _cam_calib(
          r).update(camera_intrinsic=[[None] * 3] * 3)),
      ['camera_intrinsic']),
    C('cd-sensor-translation-short', 'create-data', 'nuscenes-tables',
      lambda c: _world_table(c, 'calibrated_sensor', lambda r: r[0].update(
          translation=[1.0, 2.0])), ['translation']),
    C('cd-ego-rotation-strings', 'create-data', 'nuscenes-tables',
      lambda c: _world_table(c, 'ego_pose', lambda r: r[0].update(
          rotation=['1', '0', '0', '0'])), ['rotation']),
    C('cd-annotation-size-zero', 'create-data', 'nuscenes-tables',
      lambda c: _world_table(c, 'sample_annotation', lambda r: r[0].update(
          size=[0.0, 4.0, 1.5])), ['size']),
    C('cd-annotation-rotation-nan', 'create-data', 'nuscenes-tables',
      lambda c: _world_table(c, 'sample_annotation', lambda r: r[0].update(
          rotation=[float('nan'), 0, 0, 1])), ['rotation']),
    C('cd-sample-data-width-zero', 'create-data', 'nuscenes-tables',
      lambda c: _world_table(c, 'sample_data', lambda r: next(
          s for s in r if s.get('width')).update(width=0)), ['width']),
    C('cd-table-empty-list', 'create-data', 'nuscenes-tables',
      lambda c: _world_table(c, 'sample', lambda r: r.clear()),
      ['sample', 'scene']),
    C('cd-table-of-numbers', 'create-data', 'nuscenes-tables',
      lambda c: _world_table(c, 'scene', lambda r: r.__setitem__(
          slice(None), [1, 2])), ['scene.json']),
    C('cd-attribute-unknown', 'create-data', 'nuscenes-tables',
      lambda c: _world_table(c, 'attribute', lambda r: [
          a.update(name='vehicle.flying') for a in r]),
      ['attribute', 'vehicle.flying']),
    C('cd-timestamp-string', 'create-data', 'nuscenes-tables',
      lambda c: _world_table(c, 'sample', lambda r: r[0].update(
          timestamp='noon')), ['timestamp', 'sample']),
    C('cd-lidar-file-missing', 'create-data', 'sample-files',
      lambda c: (lambda w: [next((w / 'samples' / 'LIDAR_TOP').iterdir())
                            .unlink(), _create_data(c, w)][1])(c.world()),
      ['LIDAR_TOP']),
    C('cd-image-file-missing', 'create-data', 'sample-files',
      lambda c: (lambda w: [next((w / 'samples' / 'CAM_BACK').iterdir())
                            .unlink(), _create_data(c, w)][1])(c.world()),
      ['CAM_BACK']),
    C('cd-prefix-parent', 'create-data', 'cli-paths',
      lambda c: _create_data(c, c.world(), '--prefix', '../escaped'),
      ['--prefix'], note='path check: safety23'),
    C('cd-prefix-empty', 'create-data', 'cli-paths',
      lambda c: _create_data(c, c.world(), '--prefix', ''), ['--prefix']),
    C('cd-version-test-on-trainval', 'create-data', 'world-folder',
      lambda c: _create_data(c, c.world(), '--version', 'v1.0-test'),
      ['v1.0-test']),
    C('cd-root-is-a-file', 'create-data', 'cli-paths',
      lambda c: _create_data(c, c.write('root.txt', 'x')), ['root.txt']),
    # -------------------------------------------------------------- browse
    C('br-scale-zero', 'browse', 'cli-numbers',
      lambda c: _browse(c, '--scale', '0'), ['--scale'],
      note='flag range: safety23'),
    C('br-scale-negative', 'browse', 'cli-numbers',
      lambda c: _browse(c, '--scale', '-2'), ['--scale'],
      note='flag range: safety23'),
    C('br-index-out-of-range', 'browse', 'cli-numbers',
      lambda c: _browse(c, '--index', '999'), ['--index', '999']),
    C('br-index-negative', 'browse', 'cli-numbers',
      lambda c: _browse(c, '--index', '-50'), ['--index', '-50']),
    C('br-split-unknown', 'browse', 'cli-numbers',
      lambda c: _browse(c, '--split', 'testing'), ['--split', 'testing']),
    C('br-cfg-options-unbalanced', 'browse', 'cfg-options',
      lambda c: _browse(c, '--cfg-options', 'model.x=[1,2'),
      ['--cfg-options', 'model.x'], note='parsing boundary: safety23'),
    C('br-cfg-options-typo', 'browse', 'cfg-options',
      lambda c: _browse(c, '--cfg-options', 'test_dataloder.batch_size=1'),
      ['test_dataloder']),
    C('br-config-missing', 'browse', 'config-file',
      lambda c: ['browse', c.sb / 'nope.py', '--out', c.sb / 'x.png'],
      ['nope.py']),
    C('br-config-not-python', 'browse', 'config-file',
      lambda c: ['browse', c.write('cfg.py', '\x00\x01 not python {{'),
                 '--out', c.sb / 'x.png'], ['cfg.py']),
    C('br-config-base-missing', 'browse', 'config-file',
      lambda c: ['browse', c.write('cfg.py', "_base_ = ['nope_base.py']\n"),
                 '--out', c.sb / 'x.png'], ['nope_base.py', 'cfg.py']),
    C('br-config-raises', 'browse', 'config-file',
      lambda c: ['browse', c.write('cfg.py', 'x = 1 / 0\n'), '--out',
                 c.sb / 'x.png'], ['cfg.py']),
    C('br-infos-cam2img-nan', 'browse', 'info-pickle',
      lambda c: [c.infos(lambda d: _first_image(d)['cam2img'][0].__setitem__(
          0, float('nan')), split='train'), _browse(c)][1], ['cam2img']),
    C('br-infos-lidar2cam-string', 'browse', 'info-pickle',
      lambda c: [c.infos(lambda d: _first_image(d).update(lidar2cam='eye'),
                         split='train'), _browse(c)][1], ['lidar2cam']),
    C('br-infos-data-list-dict', 'browse', 'info-pickle',
      lambda c: [c.infos(lambda d: d.update(data_list={}), split='train'),
                 _browse(c)][1], ['data_list']),
    C('br-infos-prev-idx-string', 'browse', 'info-pickle',
      lambda c: [c.infos(lambda d: d['data_list'][0].update(prev_idx='0'),
                         split='train'), _browse(c)][1], ['prev_idx']),
    C('br-segmentor-polygon-entry', 'browse', 'instance-file',
      lambda c: _segmentor(c, _every_entry(lambda e: e.update(
          segmentation=[[0, 0, 5, 0, 5, 5]]))), ['segmentor.json']),
    C('br-segmentor-bbox-inverted', 'browse', 'instance-file',
      lambda c: _segmentor(c, _every_entry(lambda e: e.update(
          bbox=[50, 40, 10, 5]))), ['segmentor.json', 'bbox']),
    C('br-segmentor-version-wrong', 'browse', 'instance-file',
      lambda c: _segmentor(c, lambda d: d.update(version=99)),
      ['segmentor.json', 'version']),
    C('br-segmentor-category-unknown', 'browse', 'instance-file',
      lambda c: _segmentor(c, _every_entry(lambda e: e.update(
          category='ufo'))), ['segmentor.json', 'ufo']),
    C('br-image-file-corrupt', 'browse', 'sample-files',
      lambda c: (lambda w: [[p.write_bytes(b'not a jpeg') for p in
                             (w / 'samples').rglob('*.jpg')],
                            c.env.update(IABEV_TINY_DATA_ROOT=f'{w}/',
                                         IABEV_TINY_INFO_ROOT=f'{w}/'),
                            _browse(c)][2])(c.world(infos=True)),
      ['.jpg']),
    C('br-data-root-env-missing', 'browse', 'environment',
      lambda c: [c.env.update(IABEV_TINY_DATA_ROOT=f'{c.sb}/nowhere/'),
                 _browse(c)][1], ['nowhere']),
    C('br-traceback-env-zero', 'browse', 'environment',
      lambda c: [c.env.update(IABEV_TRACEBACK='0'),
                 ['browse', c.sb / 'nope.py', '--out', c.sb / 'x.png']][1],
      ['nope.py'], note='IABEV_TRACEBACK as a boolean: safety23'),
    # --------------------------------------------------------------- train
    C('tr-clip-grad-negative', 'train', 'config-values',
      lambda c: _train(c, c.config(
          'optim_wrapper = dict(clip_grad=dict(max_norm=-5))')),
      ['max_norm'], allow=RUN_LOGS),
    C('tr-clip-grad-string', 'train', 'config-values',
      lambda c: _train(c, c.config(
          "optim_wrapper = dict(clip_grad=dict(max_norm='35'))")),
      ['max_norm'], allow=RUN_LOGS),
    C('tr-lr-nan', 'train', 'cfg-options',
      lambda c: _train(c, BEVDEPTH_CFG, '--cfg-options',
                       'optim_wrapper.optimizer.lr=nan'), ['lr'],
      allow=RUN_LOGS),
    C('tr-weight-decay-negative', 'train', 'cfg-options',
      lambda c: _train(c, BEVDEPTH_CFG, '--cfg-options',
                       'optim_wrapper.optimizer.weight_decay=-0.1'),
      ['weight_decay'], allow=RUN_LOGS),
    C('tr-seed-float', 'train', 'config-values',
      lambda c: _train(c, c.config('randomness = dict(seed=1.5)')),
      ['seed'], allow=RUN_LOGS),
    C('tr-batch-size-zero', 'train', 'cfg-options',
      lambda c: _train(c, BEVDEPTH_CFG, '--cfg-options',
                       'train_dataloader.batch_size=0'), ['batch_size'],
      allow=RUN_LOGS),
    C('tr-num-workers-negative', 'train', 'cfg-options',
      lambda c: _train(c, BEVDEPTH_CFG, '--cfg-options',
                       'train_dataloader.num_workers=-2'), ['num_workers'],
      allow=RUN_LOGS),
    C('tr-max-iters-float', 'train', 'cfg-options',
      lambda c: _train(c, BEVDEPTH_CFG, '--cfg-options',
                       'train_cfg.max_iters=2.5'), ['max_iters'],
      allow=RUN_LOGS),
    C('tr-std-zero', 'train', 'config-values',
      lambda c: _train(c, c.config(
          'model = dict(data_preprocessor=dict(std=[0.0, 0.0, 0.0]))')),
      ['std'], allow=RUN_LOGS),
    C('tr-load-from-int-keys', 'train', 'checkpoint',
      lambda c: _train(c, BEVDEPTH_CFG, '--cfg-options',
                       f"load_from={c.shared['ckpt']['int_keys']}"),
      ['int_keys.pth'], allow=RUN_LOGS),
    C('tr-load-from-negative-var', 'train', 'checkpoint',
      lambda c: _train(c, BEVDEPTH_CFG, '--cfg-options',
                       f"load_from={c.shared['ckpt']['negative_var']}"),
      ['negative_var.pth', 'running_var'], allow=RUN_LOGS),
    C('tr-resume-optimizer-nan', 'train', 'checkpoint',
      lambda c: _train(c, BEVDEPTH_CFG, '--resume',
                       c.shared['ckpt']['optimizer_nan']),
      ['optimizer_nan.pth', 'optimizer'], allow=RUN_LOGS),
    C('tr-infos-box-size-negative', 'train', 'info-pickle',
      lambda c: [c.infos(lambda d: _first_instance(d)['bbox_3d'].__setitem__(
          3, -1.0), split='train'), _train(c)][1], ['bbox_3d'],
      allow=RUN_LOGS),
    C('tr-infos-ego2global-scaled', 'train', 'info-pickle',
      lambda c: [c.infos(lambda d: d['data_list'][0].update(ego2global=[
          [2, 0, 0, 0], [0, 2, 0, 0], [0, 0, 2, 0], [0, 0, 0, 1]]),
          split='train'), _train(c)][1], ['ego2global'], allow=RUN_LOGS),
    C('tr-cfg-options-no-equals', 'train', 'cfg-options',
      lambda c: _train(c, BEVDEPTH_CFG, '--cfg-options', 'max_iters'),
      ['max_iters']),
    C('tr-config-is-a-folder', 'train', 'config-file',
      lambda c: ['train', c.sb, '--work-dir', c.sb / 'work'], [str('folder')]),
    # ---------------------------------------------------------------- test
    C('te-checkpoint-negative-var', 'test', 'checkpoint',
      lambda c: _test(c, c.shared['ckpt']['negative_var']),
      ['negative_var.pth'], allow=RUN_LOGS),
    C('te-checkpoint-int-keys', 'test', 'checkpoint',
      lambda c: _test(c, c.shared['ckpt']['int_keys']), ['int_keys.pth'],
      allow=RUN_LOGS),
    C('te-checkpoint-optimizer-only', 'test', 'checkpoint',
      lambda c: _test(c, c.shared['ckpt']['optimizer_only']),
      ['optimizer_only.pth'], allow=RUN_LOGS),
    C('te-checkpoint-empty-file', 'test', 'checkpoint',
      lambda c: _test(c, c.write('empty.pth', b'')), ['empty.pth'],
      allow=RUN_LOGS),
    C('te-checkpoint-json', 'test', 'checkpoint',
      lambda c: _test(c, c.write('weights.pth', '{"state_dict": {}}')),
      ['weights.pth'], allow=RUN_LOGS),
    C('te-checkpoint-inf', 'test', 'checkpoint',
      lambda c: _test(c, c.shared['ckpt']['inf']), ['inf.pth'],
      allow=RUN_LOGS),
    C('te-checkpoint-tensor-not-dict', 'test', 'checkpoint',
      lambda c: _test(c, c.shared['ckpt']['bare_tensor']),
      ['bare_tensor.pth'], allow=RUN_LOGS),
    C('te-val-infos-cam2img-nan', 'test', 'info-pickle',
      lambda c: [c.infos(lambda d: [img['cam2img'][1].__setitem__(
          1, float('nan')) for img in d['data_list'][0]['images'].values()]),
          _test(c, c.shared['ckpt']['bevdepth'])][1], ['cam2img'],
      allow=RUN_LOGS),
    C('te-val-infos-velocity-inf', 'test', 'info-pickle',
      lambda c: [c.infos(lambda d: _first_instance(d).update(
          velocity=[float('inf'), 0.0])),
          _test(c, c.shared['ckpt']['bevdepth'])][1], ['velocity'],
      allow=RUN_LOGS),
    C('te-val-infos-label-float', 'test', 'info-pickle',
      lambda c: [c.infos(lambda d: _first_instance(d).update(
          bbox_label_3d=0.5)), _test(c, c.shared['ckpt']['bevdepth'])][1],
      ['bbox_label_3d'], allow=RUN_LOGS),
    C('te-stale-world-moving-share', 'test', 'world-folder',
      lambda c: (lambda w: [c.edit_table(w, 'sample_annotation',
                                         lambda r: r.pop()),
                            c.env.update(IABEV_TINY_DATA_ROOT=f'{w}/',
                                         IABEV_TINY_INFO_ROOT=f'{w}/'),
                            _test(c, c.shared['ckpt']['bevdepth'])][2])(
          c.world(infos=True)), ['tables', 'create-data'], allow=RUN_LOGS),
    # ------------------------------------------------------------ evaluate
    C('ev-size-1e400', 'evaluate', 'results-json',
      lambda c: _evaluate(c, _results(c, raw=('[1.9, 4.5, 1.6]',
                                              '[1e400, 4.5, 1.6]'))),
      ['size', 'results_nusc.json']),
    C('ev-translation-strings', 'evaluate', 'results-json',
      lambda c: _evaluate(c, _results(c, lambda d, t: _box(
          d, t, translation=['600', '1600', '1']))),
      ['translation', 'results_nusc.json']),
    C('ev-rotation-nested', 'evaluate', 'results-json',
      lambda c: _evaluate(c, _results(c, lambda d, t: _box(
          d, t, rotation=[[1, 0], [0, 0]]))),
      ['rotation', 'results_nusc.json']),
    C('ev-score-string', 'evaluate', 'results-json',
      lambda c: _evaluate(c, _results(c, lambda d, t: _box(
          d, t, detection_score='high'))),
      ['detection_score', 'results_nusc.json']),
    C('ev-sample-token-mismatch', 'evaluate', 'results-json',
      lambda c: _evaluate(c, _results(c, lambda d, t: _box(
          d, t, sample_token=t[-1]))), ['sample_token', 'results_nusc.json']),
    C('ev-token-unknown', 'evaluate', 'results-json',
      lambda c: _evaluate(c, _results(c, lambda d, t: d['results'].update(
          {'ffff': []}))), ['ffff']),
    C('ev-token-missing', 'evaluate', 'results-json',
      lambda c: _evaluate(c, _results(c, lambda d, t: d['results'].pop(
          t[-1]))), ['results_nusc.json']),
    C('ev-name-devkit-category', 'evaluate', 'results-json',
      lambda c: _evaluate(c, _results(c, lambda d, t: _box(
          d, t, detection_name='vehicle.car'))), ['vehicle.car']),
    C('ev-attribute-unknown', 'evaluate', 'results-json',
      lambda c: _evaluate(c, _results(c, lambda d, t: _box(
          d, t, attribute_name='moving'))), ['moving']),
    C('ev-num-pts-string', 'evaluate', 'results-json',
      lambda c: _evaluate(c, _results(c, lambda d, t: _box(
          d, t, num_pts='many'))), ['num_pts']),
    C('ev-results-top-list', 'evaluate', 'results-json',
      lambda c: _evaluate(c, c.write('results_nusc.json', [1, 2])),
      ['results_nusc.json']),
    C('ev-results-empty-file', 'evaluate', 'results-json',
      lambda c: _evaluate(c, c.write('results_nusc.json', '')),
      ['results_nusc.json']),
    C('ev-meta-list', 'evaluate', 'results-json',
      lambda c: _evaluate(c, _results(c, lambda d, t: d.update(meta=[1]))),
      ['meta']),
    C('ev-infos-is-results-json', 'evaluate', 'info-pickle',
      lambda c: (lambda r: _evaluate(c, r, r))(_results(c)),
      ['results_nusc.json', 'pickle']),
    C('ev-infos-velocity-inf', 'evaluate', 'info-pickle',
      lambda c: _evaluate(c, _results(c), c.infos(lambda d: _first_instance(
          d).update(velocity=[0.0, float('-inf')]))), ['velocity']),
    C('ev-infos-categories-list', 'evaluate', 'info-pickle',
      lambda c: _evaluate(c, _results(c), c.infos(lambda d: d[
          'metainfo'].update(categories=['car']))), ['categories']),
    C('ev-devkit-without-data-root', 'evaluate', 'cli-paths',
      lambda c: ['evaluate', _results(c), '--backend', 'devkit', '--out',
                 c.sb / 'metrics'], ['--data-root']),
    C('ev-devkit-eval-set-train', 'evaluate', 'cli-numbers',
      lambda c: ['evaluate', _results(c), '--backend', 'devkit',
                 '--data-root', c.shared['world'], '--eval-set', 'train',
                 '--out', c.sb / 'metrics'], ['results_nusc.json', 'train']),
    # ---------------------------------------------------------------- demo
    C('de-scenes-zero', 'demo', 'cli-numbers',
      lambda c: _demo(c, '--scenes', '0'), ['scenes']),
    C('de-image-size-tiny', 'demo', 'cli-numbers',
      lambda c: _demo(c, '--image-size', '8', '8'), ['image']),
    C('de-iters-negative', 'demo', 'cli-numbers',
      lambda c: _demo(c, '--iters', '-5'), ['iters']),
    C('de-config-missing', 'demo', 'config-file',
      lambda c: ['demo', '--config', c.sb / 'nope.py', '--data-root',
                 c.sb / 'demo', '--work-dir', c.sb / 'work'], ['nope.py']),
    C('de-data-root-is-a-file', 'demo', 'cli-paths',
      lambda c: ['demo', '--config', BEVDEPTH_CFG, '--data-root',
                 c.write('demo', 'x'), '--work-dir', c.sb / 'work'],
      ['demo']),
    # -------------------------------------------------------------- ablate
    C('ab-seeds-duplicate', 'ablate', 'cli-numbers',
      lambda c: _ablate(c, '--seeds', '0', '0'), ['--seeds'],
      note='flag check: safety23'),
    C('ab-iters-negative', 'ablate', 'cli-numbers',
      lambda c: _ablate(c, '--iters', '-1'), ['--iters']),
    C('ab-seeds-negative', 'ablate', 'cli-numbers',
      lambda c: _ablate(c, '--seeds', '-4'), ['--seeds', 'seed']),
    C('ab-image-size-zero', 'ablate', 'cli-numbers',
      lambda c: _ablate(c, '--image-size', '0', '0'), ['image']),
    C('ab-state-truncated', 'ablate', 'state-json',
      lambda c: [c.write('work/ablation_state.json', '{"protocol": {"it'),
                 _ablate(c)][1], ['ablation_state.json']),
    C('ab-state-runs-list', 'ablate', 'state-json',
      lambda c: [c.write('work/ablation_state.json',
                         {'protocol': {}, 'runs': [1, 2]}), _ablate(c)][1],
      ['ablation_state.json']),
    C('ab-cfg-options-no-equals', 'ablate', 'cfg-options',
      lambda c: _ablate(c, '--cfg-options', 'model'), ['--cfg-options',
                                                       'model'],
      note='checked --cfg-options everywhere: safety23'),
    # ----------------------------------------------------- diagnose-stereo
    C('ds-checkpoint-nan', 'diagnose-stereo', 'checkpoint',
      lambda c: ['diagnose-stereo', IABEV_CFG, c.shared['ckpt']['iabev_nan'],
                 '--out', c.sb / 'd.json'], ['iabev_nan.pth']),
    C('ds-checkpoint-text', 'diagnose-stereo', 'checkpoint',
      lambda c: ['diagnose-stereo', IABEV_CFG, c.write('t.pth', 'weights'),
                 '--out', c.sb / 'd.json'], ['t.pth']),
    C('ds-out-is-the-checkpoint', 'diagnose-stereo', 'cli-paths',
      lambda c: (lambda ck: ['diagnose-stereo', IABEV_CFG, ck, '--out', ck])(
          c.write('mine.pth', Path(c.shared['ckpt']['iabev']).read_bytes())),
      ['--out', 'mine.pth'], note='output vs input: safety23'),
    C('ds-max-samples-zero', 'diagnose-stereo', 'cli-numbers',
      lambda c: ['diagnose-stereo', IABEV_CFG, c.shared['ckpt']['iabev'],
                 '--max-samples', '0', '--out', c.sb / 'd.json'],
      ['--max-samples'], note='flag range: safety23'),
    C('ds-cfg-options-no-equals', 'diagnose-stereo', 'cfg-options',
      lambda c: ['diagnose-stereo', IABEV_CFG, c.shared['ckpt']['iabev'],
                 '--cfg-options', 'x'], ['--cfg-options', 'x'],
      note='checked --cfg-options everywhere: safety23'),
    # -------------------------------------------------------------- export
    C('ex-checkpoint-nan', 'export', 'checkpoint',
      lambda c: _export(c, c.shared['ckpt']['nan']), ['nan.pth']),
    C('ex-checkpoint-int-keys', 'export', 'checkpoint',
      lambda c: _export(c, c.shared['ckpt']['int_keys']), ['int_keys.pth']),
    C('ex-checkpoint-negative-var', 'export', 'checkpoint',
      lambda c: _export(c, c.shared['ckpt']['negative_var']),
      ['negative_var.pth']),
    C('ex-opset-99', 'export', 'cli-numbers',
      lambda c: _export(c, c.shared['ckpt']['bevdepth'], '--opset', '99'),
      ['--opset', 'opset'], note='flag range: safety23 / export19'),
    C('ex-samples-zero', 'export', 'cli-numbers',
      lambda c: ['export', BEVDEPTH_CFG, c.shared['ckpt']['bevdepth'],
                 '--out', c.sb / 'onnx', '--samples', '0'], ['--samples'],
      note='flag range: safety23'),
    C('ex-threads-negative', 'export', 'cli-numbers',
      lambda c: _export(c, c.shared['ckpt']['bevdepth'], '--threads', '-2'),
      ['--threads'], note='flag range: safety23'),
    C('ex-cfg-options-no-equals', 'export', 'cfg-options',
      lambda c: _export(c, c.shared['ckpt']['bevdepth'], '--cfg-options',
                        'x'), ['--cfg-options', 'x'],
      note='checked --cfg-options everywhere: safety23'),
    # ---------------- round 3 (rel23): blank values of path flags, class
    # names a user gives, dangling table references
    C('ms-out-whitespace', 'make-synthetic', 'cli-paths',
      lambda c: ['make-synthetic', '--out', '   ', '--scenes', '1',
                 '--samples-per-scene', '1', '--cams', '1', '--image-size',
                 '32', '64', '--no-progress'], ['--out']),
    C('ci-images-blank', 'convert-instances', 'cli-paths',
      lambda c: ['convert-instances', c.write('coco_results.json',
                                              [_coco_result()]),
                 '--images', '', '--out', c.sb / 'inst.json'], ['--images']),
    C('cd-root-blank', 'create-data', 'cli-paths',
      lambda c: ['create-data', 'nuscenes', '--root', '', '--out',
                 c.sb / 'infos_out', '--no-progress'], ['--root']),
    C('cd-prefix-whitespace', 'create-data', 'cli-paths',
      lambda c: _create_data(c, c.world(), '--prefix', ' '), ['--prefix']),
    C('br-out-blank', 'browse', 'cli-paths',
      lambda c: ['browse', BEVDEPTH_CFG, '--out', ''], ['--out']),
    C('tr-work-dir-whitespace', 'train', 'cli-paths',
      lambda c: ['train', BEVDEPTH_CFG, '--work-dir', '  '], ['--work-dir']),
    C('tr-resume-blank', 'train', 'cli-paths',
      lambda c: _train(c, BEVDEPTH_CFG, '--resume', ''), ['--resume']),
    C('te-config-blank', 'test', 'cli-paths',
      lambda c: ['test', '', c.shared['ckpt']['bevdepth'], '--work-dir',
                 c.sb / 'work'], ['config']),
    C('ev-infos-whitespace', 'evaluate', 'cli-paths',
      lambda c: _evaluate(c, _results(c), ' '), ['--infos']),
    C('de-data-root-blank', 'demo', 'cli-paths',
      lambda c: ['demo', '--config', BEVDEPTH_CFG, '--data-root', '',
                 '--work-dir', c.sb / 'work', '--no-progress'],
      ['--data-root']),
    C('ab-data-dir-blank', 'ablate', 'cli-paths',
      lambda c: ['ablate', '--work-dir', c.sb / 'work', '--data-dir', '',
                 '--out', c.sb / 'fidelity.json'], ['--data-dir']),
    C('ds-ann-file-blank', 'diagnose-stereo', 'cli-paths',
      lambda c: ['diagnose-stereo', BEVDEPTH_CFG,
                 c.shared['ckpt']['bevdepth'], '--ann-file', ''],
      ['--ann-file']),
    C('ex-out-tab', 'export', 'cli-paths',
      lambda c: ['export', BEVDEPTH_CFG, c.shared['ckpt']['bevdepth'],
                 '--out', '\t', '--samples', '1'], ['--out']),
    C('ci-classes-repeated', 'convert-instances', 'cli-numbers',
      lambda c: _ci(c, None, None, 'inst.json', '--classes', 'car', 'bus',
                    'car'), ['--classes', 'car']),
    C('ci-category-map-typo-source', 'convert-instances', 'cli-numbers',
      lambda c: _ci(c, None, None, 'inst.json', '--category-map', 'cra=car',
                    '--skip-unknown'), ['cra']),
    C('ci-category-map-repeated', 'convert-instances', 'cli-numbers',
      lambda c: _ci(c, None, None, 'inst.json', '--category-map', 'car=car',
                    'car=bus'), ['--category-map']),
    C('ci-category-map-target-not-in-classes', 'convert-instances',
      'cli-numbers',
      lambda c: _ci(c, None, None, 'inst.json', '--classes', 'car',
                    '--category-map', 'car=bus'), ['bus']),
    C('te-evaluator-classes-typo', 'test', 'config-values',
      lambda c: _test(c, c.shared['ckpt']['bevdepth'], c.config(
          "test_evaluator = [dict(_base_.test_evaluator[0], classes=['car', "
          "'ufo']), _base_.test_evaluator[1]]")), ['ufo'], allow=RUN_LOGS),
    C('te-evaluator-classes-reordered', 'test', 'config-values',
      lambda c: _test(c, c.shared['ckpt']['bevdepth'], c.config(
          'test_evaluator = [dict(_base_.test_evaluator[0], classes=list('
          'reversed(_base_.class_names))), _base_.test_evaluator[1]]')),
      ['classes'], allow=RUN_LOGS),
    C('cd-ego-pose-table-empty', 'create-data', 'nuscenes-tables',
      lambda c: _world_table(c, 'ego_pose', lambda r: r.clear()),
      ['ego_pose.json']),
    C('cd-instance-table-empty', 'create-data', 'nuscenes-tables',
      lambda c: _world_table(c, 'instance', lambda r: r.clear()),
      ['instance.json']),
    C('cd-calibrated-sensor-token-dangling', 'create-data',
      'nuscenes-tables',
      lambda c: _world_table(c, 'sample_data', lambda r: r[-1].update(
          calibrated_sensor_token='f' * 32)), ['calibrated_sensor.json']),
]


# ------------------------------------------------------- shared fixtures
def make_shared(root: Path) -> dict:
    """The world, its infos and the checkpoints the cases feed (made once;
    the checkpoints are the tiny configs' untrained weights, spoiled)."""
    import torch
    from mmengine.config import Config
    from mmengine.registry import DefaultScope

    from iabev_plugin.datasets.converters import create_nuscenes_infos
    from iabev_plugin.datasets.synthetic import make_synthetic_world
    from iabev_plugin.registry import MODELS
    world = make_synthetic_world(root / 'world', progress=False, **WORLD)
    infos = create_nuscenes_infos(world, WORLD['version'], root / 'infos',
                                  progress=False)
    ckpt_dir = root / 'ckpts'
    ckpt_dir.mkdir()

    def weights(config):
        cfg = Config.fromfile(config)
        with DefaultScope.overwrite_default_scope('iabev'):
            return MODELS.build(copy.deepcopy(cfg.model)).state_dict()

    paths = {}

    def save(name, content):
        paths[name] = ckpt_dir / f'{name}.pth'
        torch.save(content, paths[name])

    os.environ['IABEV_TINY_DATA_ROOT'] = f'{world}/'
    os.environ['IABEV_TINY_INFO_ROOT'] = f'{root / "infos"}/'
    bev = weights(BEVDEPTH_CFG)
    iabev = weights(IABEV_CFG)
    save('bevdepth', {'state_dict': bev})
    save('iabev', {'state_dict': iabev})
    first = next(k for k, v in bev.items() if v.is_floating_point())
    save('nan', {'state_dict': {**bev, first: torch.full_like(
        bev[first], float('nan'))}})
    save('inf', {'state_dict': {**bev, first: torch.full_like(
        bev[first], float('inf'))}})
    ia_first = next(k for k, v in iabev.items() if v.is_floating_point())
    save('iabev_nan', {'state_dict': {**iabev, ia_first: torch.full_like(
        iabev[ia_first], float('nan'))}})
    save('int_keys', {'state_dict': {i: v for i, v in
                                     enumerate(bev.values())}})
    var = next(k for k in bev if k.endswith('running_var'))
    save('negative_var', {'state_dict': {**bev, var: -bev[var] - 1.0}})
    model = torch.nn.Linear(2, 2)
    opt = torch.optim.Adam(model.parameters())
    model(torch.ones(1, 2)).sum().backward()
    opt.step()
    opt_state = opt.state_dict()
    opt_state['state'][0]['exp_avg'].fill_(float('nan'))
    save('optimizer_nan', {'state_dict': bev, 'optimizer': opt_state,
                           'meta': {'iter': 2, 'epoch': 0}})
    save('optimizer_only', {'optimizer': opt_state})
    save('bare_tensor', torch.zeros(3))
    return {'world': Path(world), 'infos': {k: Path(v) for k, v in
                                            infos.items()},
            'infos_dir': root / 'infos', 'ckpt_dir': ckpt_dir, 'ckpt': paths}


# ------------------------------------------------------------ one case
def run_case(case: Case, shared: dict, work: Path) -> dict:
    sb = work / case.name
    sb.mkdir(parents=True)
    if case.command in ('demo', 'ablate'):
        # their default configs are paths relative to the repository
        # (configs/...); the case runs in its own folder
        (sb / 'configs').symlink_to(REPO / 'configs')
    ctx = Ctx(sb, shared)
    start = time.perf_counter()
    try:
        argv = [str(a) for a in case.setup(ctx)]
    except Exception as err:  # noqa: BLE001 a broken case is reported
        return dict(case=case.name, command=case.command, kind=case.kind,
                    verdict='setup failed', rc=None, seconds=0.0,
                    message=f'{type(err).__name__}: {err}', note=case.note)
    env = dict(os.environ)
    env.update({'PYTHONPATH': os.environ.get('PYTHONPATH', str(REPO)),
                'OMP_NUM_THREADS': '1', 'IABEV_CPU_THREADS': '1',
                'IABEV_TINY_DATA_ROOT': f"{shared['world']}/",
                'IABEV_TINY_INFO_ROOT': f"{shared['infos_dir']}/"})
    env.pop('IABEV_TRACEBACK', None)
    env.update(ctx.env)
    roots = [sb, shared['world'], shared['infos_dir'], shared['ckpt_dir']]
    before = _checksums(roots)
    timed_out = False
    try:
        proc = subprocess.run([sys.executable, '-m', 'iabev_plugin', *argv],
                              cwd=sb, env=env, capture_output=True, text=True,
                              timeout=CASE_TIMEOUT_S, stdin=subprocess.DEVNULL)
        rc, out, err = proc.returncode, proc.stdout, proc.stderr
    except subprocess.TimeoutExpired as exc:
        timed_out = True
        rc = None
        out = exc.stdout or ''
        err = exc.stderr or ''
        out = out.decode() if isinstance(out, bytes) else out
        err = err.decode() if isinstance(err, bytes) else err
    seconds = time.perf_counter() - start
    after = _checksums(roots)
    changed = sorted(p for p, h in before.items() if after.get(p) != h)
    new = sorted(set(after) - set(before))
    allowed = [p for p in new if Path(p).is_relative_to(sb) and any(
        fnmatch.fnmatch(Path(p).relative_to(sb).as_posix(), g)
        for g in case.allow)]
    leftover = [p for p in new if p not in allowed or p.endswith('.pth')
                or '/.' in p]
    lines = [ln for ln in err.splitlines()
             if (ln.startswith('iabev ') and 'error:' in ln)]
    usage = [ln for ln in err.splitlines() if ': error: ' in ln
             and ln not in lines]
    shown = lines or usage
    message = shown[0] if len(shown) == 1 else ''
    names_ok = any(n in message for n in case.names)
    if changed:
        verdict = 'data loss'
    elif 'Traceback (most recent call last)' in err:
        verdict = 'traceback'
    elif timed_out or rc == 0:
        verdict = 'silent wrong result'
    elif leftover:
        verdict = 'leftover files'
    elif len(shown) != 1 or not names_ok:
        verdict = 'unclear error'
    else:
        verdict = 'clear error'
    return dict(case=case.name, command=case.command, kind=case.kind,
                verdict=verdict, rc=rc, seconds=round(seconds, 1),
                timed_out=timed_out, message=(shown[0] if shown else
                                              err.strip()[-300:])[:400],
                expected_names=list(case.names), changed=changed[:5],
                leftover=leftover[:5], note=case.note,
                stdout_tail=out[-300:] if verdict != 'clear error' else '')


# ----------------------------------------------------------------- table
def table(rows: List[dict], by: str) -> str:
    keys = sorted({r[by] for r in rows})
    head = f'| {by} | cases | ' + ' | '.join(VERDICTS) + ' |'
    lines = [head, '|' + '---|' * (len(VERDICTS) + 2)]
    for key in keys + ['total']:
        sel = [r for r in rows if key in ('total', r[by])]
        counts = [sum(r['verdict'] == v for r in sel) for v in VERDICTS]
        lines.append(f'| {key} | {len(sel)} | '
                     + ' | '.join(str(n) for n in counts) + ' |')
    return '\n'.join(lines)


def main(argv: Optional[List[str]] = None) -> int:
    global CASE_TIMEOUT_S
    parser = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    parser.add_argument('--jobs', type=int, default=3,
                        help='cases run at once (default 3)')
    parser.add_argument('--only', nargs='+', default=None,
                        help='run these cases only (names or fnmatch '
                        'patterns); the JSON is not written')
    parser.add_argument('--out', default=None,
                        help=f'result JSON (default {OUT_JSON.relative_to(REPO)}'
                        '; with --only none unless given)')
    parser.add_argument('--keep', action='store_true',
                        help='keep the temporary folders')
    parser.add_argument('--case-timeout', type=float, default=CASE_TIMEOUT_S,
                        help='seconds a case may run before it counts as '
                        f'still working on a bad input (default '
                        f'{CASE_TIMEOUT_S}; raise it on a loaded machine)')
    args = parser.parse_args(argv)
    CASE_TIMEOUT_S = args.case_timeout
    assert len({c.name for c in CASES}) == len(CASES), 'duplicate case names'
    cases = [c for c in CASES if args.only is None or any(
        fnmatch.fnmatch(c.name, p) for p in args.only)]
    t0 = time.perf_counter()
    tmp = Path(tempfile.mkdtemp(prefix='iabev_sweep_'))
    try:
        print(f'{len(cases)} cases, {len({c.command for c in cases})} '
              f'commands, {len({c.kind for c in cases})} input kinds; '
              f'fixtures in {tmp}', flush=True)
        shared = make_shared(tmp / 'shared')
        t_fixtures = time.perf_counter() - t0

        def one(case):
            row = run_case(case, shared, tmp / 'cases')
            print(f"  {row['verdict']:<20} {row['seconds']:6.1f}s "
                  f"{case.name}: {row['message'][:110]}", flush=True)
            return row

        with ThreadPoolExecutor(max_workers=max(1, args.jobs)) as pool:
            rows = list(pool.map(one, cases))
    finally:
        if not args.keep:
            shutil.rmtree(tmp, ignore_errors=True)
    total = time.perf_counter() - t0
    counts = {v: sum(r['verdict'] == v for r in rows) for v in VERDICTS}
    print(f'\n{table(rows, "command")}\n\n{table(rows, "kind")}\n')
    print('totals: ' + ', '.join(f'{v} {n}' for v, n in counts.items())
          + f'  ({len(rows)} cases, {total:.0f} s wall, fixtures '
          f'{t_fixtures:.0f} s, --jobs {args.jobs})')
    for r in rows:
        if r['verdict'] != 'clear error':
            print(f"  {r['verdict']:<20} {r['case']}: {r['message'][:200]}"
                  + (f"  [{r['note']}]" if r['note'] else ''))
    out = args.out or (str(OUT_JSON) if args.only is None else None)
    if out is not None:
        record = dict(
            counts=counts, cases=len(rows), commands=sorted(
                {r['command'] for r in rows}),
            kinds={k: KINDS[k] for k in sorted({r['kind'] for r in rows})},
            wall_s=round(total, 1), fixtures_s=round(t_fixtures, 1),
            jobs=args.jobs, case_timeout_s=CASE_TIMEOUT_S, machine=dict(
                cpu_count=os.cpu_count(), platform=platform.platform(),
                load_average=os.getloadavg()),
            note='timings from a shared, busy machine',
            only=args.only,
            rules=__doc__.split('Verdict rules')[1].split('Run (')[0].strip(),
            rows=rows)
        Path(out).parent.mkdir(parents=True, exist_ok=True)
        Path(out).write_text(json.dumps(record, indent=1, default=str) + '\n')
        print(f'written {out}')
    return 0


if __name__ == '__main__':
    sys.exit(main())
