"""Properties: a synthetic world folder with generated damage through
``iabev create-data``, and generated ``iabev make-synthetic`` flags.

World: one table of a copy of the session world gets one record's number
spoiled (camera_intrinsic, an ego pose, an annotation size / rotation) or
the table is cut / removed.  Exit 0 only for an intact copy (and then the
infos load and hold every sample); otherwise exit != 0 with one line that
names the table or record; the world is never changed, and a refused run
leaves no output folder.

Flags: ``make-synthetic`` with generated counts and sizes.  The ranges are
the generator's documented ones (scenes >= 1, samples >= 1, 1..6 cameras,
image sides >= 16); inside them a world is made (exit 0, its manifest
names the parameters), outside them one line names the flag.
"""
from __future__ import annotations

import json
import shutil

from hypothesis import given, strategies as st

from helpers import check_outcome, checksums, examples, run_cli

TABLES = 'v1.0-trainval'
SPOILS = ('intact', 'intrinsic-nan', 'intrinsic-shape', 'intrinsic-zero-f',
          'pose-nan', 'pose-rotation-zero', 'annotation-size',
          'annotation-translation-inf', 'table-cut', 'table-removed')


def _spoil(world, spoil, pick):
    """Returns the strings the error must name."""
    tables = world / TABLES
    if spoil == 'intact':
        return []
    if spoil.startswith('intrinsic'):
        path = tables / 'calibrated_sensor.json'
        records = json.loads(path.read_text())
        cams = [r for r in records if r['camera_intrinsic']]
        rec = cams[pick % len(cams)]
        if spoil == 'intrinsic-nan':
            rec['camera_intrinsic'][pick % 3][pick % 3] = float('nan')
        elif spoil == 'intrinsic-shape':
            rec['camera_intrinsic'] = rec['camera_intrinsic'][:2]
        else:
            rec['camera_intrinsic'][0][0] = 0.0
        path.write_text(json.dumps(records))
        return [rec['token'], 'camera_intrinsic']
    if spoil.startswith('pose'):
        path = tables / 'ego_pose.json'
        records = json.loads(path.read_text())
        rec = records[pick % len(records)]
        if spoil == 'pose-nan':
            rec['translation'][pick % 3] = float('nan')
            field = 'translation'
        else:
            rec['rotation'] = [0.0, 0.0, 0.0, 0.0]
            field = 'rotation'
        path.write_text(json.dumps(records))
        return [rec['token'], field]
    if spoil.startswith('annotation'):
        path = tables / 'sample_annotation.json'
        records = json.loads(path.read_text())
        rec = records[pick % len(records)]
        if spoil == 'annotation-size':
            rec['size'][pick % 3] = -1.0
            field = 'size'
        else:
            rec['translation'][0] = float('inf')
            field = 'translation'
        path.write_text(json.dumps(records))
        return [rec['token'], field]
    name = ('sample', 'scene', 'ego_pose', 'calibrated_sensor')[pick % 4]
    path = tables / f'{name}.json'
    if spoil == 'table-cut':
        path.write_text(path.read_text()[:50 + pick % 200])
    else:
        path.unlink()
    return [f'{name}.json']


@examples(ci=4)
@given(st.sampled_from(SPOILS), st.integers(0, 10 ** 6))
def test_create_data_on_a_damaged_world(synthetic_root, tmp_path_factory,
                                        spoil, pick):
    tmp = tmp_path_factory.mktemp('w')
    world = tmp / 'world'
    shutil.copytree(synthetic_root, world,
                    ignore=shutil.ignore_patterns('*.pkl'))
    names = _spoil(world, spoil, pick)
    before = checksums([world])
    out = tmp / 'infos'
    result = run_cli(['create-data', 'nuscenes', '--root', world, '--out',
                      out, '--no-progress'])
    check_outcome(result, expect_ok=spoil == 'intact', names=names,
                  before=before, after=checksums([world]),
                  allowed_new=[], case=spoil)
    if spoil == 'intact':
        from iabev_plugin.datasets.converters import load_infos
        samples = json.loads((world / TABLES / 'sample.json').read_text())
        loaded = [load_infos(p) for p in sorted(out.glob('*.pkl'))]
        assert sum(len(i['data_list']) for i in loaded) == len(samples)


@examples(ci=4)
@given(st.sampled_from([1, 2, 0, -1]), st.sampled_from([1, 2, 0, -3]),
       st.sampled_from([1, 2, 6, 0, 7, -1]),
       st.sampled_from([16, 24, 32, 15, 0, -4]),
       st.sampled_from([16, 40, 48, 8, 0, -2]))
def test_make_synthetic_flags(tmp_path_factory, scenes, samples, cams, h, w):
    tmp = tmp_path_factory.mktemp('m')
    out = tmp / 'world'
    argv = ['make-synthetic', '--out', out, '--scenes', scenes,
            '--samples-per-scene', samples, '--cams', cams, '--image-size',
            h, w, '--no-progress']
    ok = scenes >= 1 and samples >= 1 and 1 <= cams <= 6 and min(h, w) >= 16
    # each parameter by its name in the generator or by its flag (the CLI
    # checks the flags' ranges as it parses them)
    bad = [n for n, v in ((('num_scenes', '--scenes'), scenes >= 1),
                          (('samples_per_scene', '--samples-per-scene'),
                           samples >= 1),
                          (('num_cams', '--cams'), 1 <= cams <= 6),
                          (('image_size', '--image-size'), min(h, w) >= 16))
           if not v]
    result = run_cli(argv)
    check_outcome(result, expect_ok=ok, names=[],
                  before={}, after=checksums([tmp]),
                  allowed_new=[str(out)], case=' '.join(map(str, argv[3:])))
    if ok:
        manifest = json.loads((out / 'synthetic_world.json').read_text())
        assert manifest['num_scenes'] == scenes
        assert manifest['samples_per_scene'] == samples
        assert list(manifest['image_size']) == [h, w]
    else:
        # the message names one of the out-of-range parameters
        message = (result.error_lines or [result.err])[0]
        assert any(name in message or flag in message
                   for name, flag in bad), (bad, message)
