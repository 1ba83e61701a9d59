"""Property: ``iabev convert-instances`` on generated COCO results.

Each result's segmentation is drawn as compressed RLE, uncompressed RLE or
polygons, valid or spoiled (empty, odd coordinate counts, NaN, runs that do
not cover the image, another size), with a score and a COCO box.  A valid
input must convert (exit 0) to masks equal to the pycocotools decoding of
the input; any other exits != 0 with one line naming the results file and
the result's index.
"""
from __future__ import annotations

import json
import math

import numpy as np
from hypothesis import given, strategies as st
from pycocotools import mask as mask_utils

from helpers import check_outcome, checksums, run_cli

H, W = 6, 8
IMAGES = {'images': [{'id': 1, 'file_name': 'samples/CAM_FRONT/a.jpg',
                      'height': H, 'width': W}],
          'categories': [{'id': 3, 'name': 'car'}]}


@st.composite
def segmentations(draw):
    """(segmentation, valid, decoded mask or None)."""
    kind = draw(st.sampled_from(['rle', 'uncompressed', 'polygon']))
    mask = np.asarray(draw(st.lists(st.booleans(), min_size=H * W,
                                    max_size=H * W)), np.uint8).reshape(H, W)
    spoil = draw(st.sampled_from([None, None, 'empty', 'size', 'nan',
                                  'short']))
    if kind == 'rle':
        rle = mask_utils.encode(np.asfortranarray(mask))
        seg = {'size': [H, W], 'counts': rle['counts'].decode('ascii')}
        if spoil == 'empty':
            seg['counts'] = ''
        elif spoil == 'size':
            seg['size'] = [H + 1, W]
        elif spoil == 'short':
            seg = {'size': [H, W], 'counts': mask_utils.encode(
                np.asfortranarray(mask[:-1]))['counts'].decode('ascii')}
        elif spoil == 'nan':
            seg['size'] = [float('nan'), W]
    elif kind == 'uncompressed':
        flat = mask.flatten(order='F')
        runs, cur, n = [], 0, 0
        for v in flat:
            if v != cur:
                runs.append(n)
                cur, n = v, 0
            n += 1
        runs.append(n)
        seg = {'size': [H, W], 'counts': runs}
        if spoil == 'empty':
            seg['counts'] = []
        elif spoil == 'size':
            seg['size'] = [H, W + 2]
        elif spoil == 'short':
            seg['counts'] = runs[:-1] or [1]
        elif spoil == 'nan':
            seg['counts'] = [float('nan')] + runs[1:]
    else:
        n = draw(st.integers(3, 6))
        coords = draw(st.lists(st.floats(0, W - 1), min_size=2 * n,
                               max_size=2 * n))
        seg = [coords]
        if spoil == 'empty':
            seg = draw(st.sampled_from([[], [[]]]))
        elif spoil == 'size':
            seg = [coords[:-1]]            # an odd count of numbers
        elif spoil == 'short':
            seg = [coords[:4]]             # two points: no area
        elif spoil == 'nan':
            seg = [[float('nan')] + coords[1:]]
    valid = spoil is None
    return seg, valid


@given(segmentations(),
       st.one_of(st.floats(0, 1), st.sampled_from(
           [float('nan'), -0.1, 1.5, float('inf')])),
       st.one_of(st.none(), st.lists(st.floats(-2, 9), min_size=4,
                                     max_size=4),
                 st.just([1, 2, -3, 1]), st.just([1, 2, 3])))
def test_one_result(tmp_path_factory, seg_valid, score, bbox):
    seg, valid = seg_valid
    tmp_path = tmp_path_factory.mktemp('c')
    result = {'image_id': 1, 'category_id': 3, 'score': score,
              'segmentation': seg}
    if bbox is not None:
        result['bbox'] = bbox
    valid = valid and 0 <= score <= 1 and (
        bbox is None or (len(bbox) == 4 and bbox[2] >= 0 and bbox[3] >= 0))
    res = tmp_path / 'results.json'
    res.write_text(json.dumps([result]))
    img = tmp_path / 'images.json'
    img.write_text(json.dumps(IMAGES))
    before = checksums([tmp_path])
    out = tmp_path / 'inst.json'
    cli = run_cli(['convert-instances', res, '--images', img, '--out', out])
    check_outcome(cli, expect_ok=valid, names=[str(res), 'result [0]'],
                  before=before, after=checksums([tmp_path]),
                  allowed_new=[str(out)], case=f'{seg!r} {score} {bbox}')
    if valid:
        entry = json.loads(out.read_text())['images'][
            'samples/CAM_FRONT/a.jpg'][0]
        got = mask_utils.decode({'size': entry['segmentation']['size'],
                                 'counts': entry['segmentation']['counts']
                                 .encode('ascii')})
        if isinstance(seg, list):
            want = mask_utils.decode(mask_utils.merge(
                mask_utils.frPyObjects(seg, H, W)))
        else:
            want = mask_utils.decode(mask_utils.frPyObjects(seg, H, W)
                                     if isinstance(seg['counts'], list) else
                                     {'size': seg['size'],
                                      'counts': seg['counts'].encode()})
        np.testing.assert_array_equal(got, want)
        # the file keeps 4 decimals of a score
        assert math.isclose(entry['score'], score, abs_tol=5e-5)
