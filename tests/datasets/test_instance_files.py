"""2D instance files: round trip, COCO converter (module and CLI), errors."""
import argparse
import json
import re

import numpy as np
import pytest
from pycocotools import mask as mask_utils

from iabev_plugin.commands import convert_instances, make_synthetic
from iabev_plugin.datasets.instance_files import (FORMAT_NAME, convert_coco_files,
                                               decode_mask, dump_instances2d, encode_mask,
                                               load_instances2d)
from iabev_plugin.structures.classes import NUSCENES_CLASSES

H, W = 20, 30


def _mask(x0, y0, x1, y1):
    m = np.zeros((H, W), bool)
    m[y0:y1, x0:x1] = True
    return m


def _entry(cat, m, score=0.8):
    ys, xs = np.nonzero(m)
    return {'category': cat, 'score': score,
            'bbox': [int(xs.min()), int(ys.min()), int(xs.max() + 1), int(ys.max() + 1)],
            'segmentation': encode_mask(m)}


def test_round_trip(tmp_path):
    m1, m2 = _mask(2, 3, 10, 9), _mask(15, 0, 30, 20)
    m2[5:7, 20:22] = False          # a hole survives the RLE
    images = {'samples/CAM_FRONT/a.jpg': [_entry('car', m1), _entry('traffic_cone', m2, 0.3)],
              'samples/CAM_BACK/b.jpg': []}
    path = tmp_path / 'inst.json'
    dump_instances2d(images, path)
    doc = json.loads(path.read_text())
    assert doc['format'] == FORMAT_NAME and doc['classes'] == list(NUSCENES_CLASSES)
    got = load_instances2d(path)
    assert set(got) == set(images) and got['samples/CAM_BACK/b.jpg'] == []
    a, b = got['samples/CAM_FRONT/a.jpg']
    np.testing.assert_array_equal(decode_mask(a['segmentation']), m1)
    np.testing.assert_array_equal(decode_mask(b['segmentation']), m2)
    assert (a['label'], b['label']) == (0, 9) and a['bbox'] == [2, 3, 10, 9]
    # Loading with a class list that lacks a category names file and class.
    with pytest.raises(ValueError, match=r"inst\.json.*'traffic_cone'"):
        load_instances2d(path, classes=('car',))


def test_reader_rejects_wrong_format(tmp_path):
    bad = tmp_path / 'coco.json'
    bad.write_text(json.dumps([{'image_id': 1}]))
    with pytest.raises(ValueError, match=r'coco\.json.*iabev-instances2d'):
        load_instances2d(bad)
    wrong = tmp_path / 'other.json'
    wrong.write_text(json.dumps({'format': 'something', 'version': 1, 'images': {}}))
    with pytest.raises(ValueError, match=r"other\.json.*'something'"):
        load_instances2d(wrong)
    with pytest.raises(FileNotFoundError, match='missing.json'):
        load_instances2d(tmp_path / 'missing.json')


def _coco(tmp_path):
    m1, m2 = _mask(1, 1, 5, 6), _mask(10, 4, 20, 16)
    rle = mask_utils.encode(np.asfortranarray(m1.astype(np.uint8)))
    rle['counts'] = rle['counts'].decode()
    results = [
        {'image_id': 7, 'category_id': 3, 'score': 0.9, 'bbox': [1, 1, 4, 5],
         'segmentation': rle},
        # Polygon tracing the outer pixel edges of m2.
        {'image_id': 7, 'category_id': 1, 'score': 0.6, 'bbox': [10, 4, 10, 12],
         'segmentation': [[10, 4, 20, 4, 20, 16, 10, 16]]},
        {'image_id': 8, 'category_id': 1, 'score': 0.05, 'bbox': [0, 0, 1, 1],
         'segmentation': rle}]
    images = {'images': [{'id': 7, 'file_name': 'samples/CAM_FRONT/x.jpg', 'height': H,
                          'width': W},
                         {'id': 8, 'file_name': 'samples/CAM_BACK/y.jpg', 'height': H,
                          'width': W}],
              'categories': [{'id': 1, 'name': 'person'}, {'id': 3, 'name': 'car'}]}
    rp, ip = tmp_path / 'results.json', tmp_path / 'images.json'
    rp.write_text(json.dumps(results))
    ip.write_text(json.dumps(images))
    return rp, ip, m1, m2


def test_coco_converter(tmp_path):
    rp, ip, m1, m2 = _coco(tmp_path)
    out = tmp_path / 'out.json'
    n = convert_coco_files(rp, ip, out, category_map={'person': 'pedestrian'}, score_thr=0.1)
    assert n == 2
    got = load_instances2d(out)
    assert got['samples/CAM_BACK/y.jpg'] == []
    car, ped = got['samples/CAM_FRONT/x.jpg']
    assert (car['category'], ped['category']) == ('car', 'pedestrian')
    assert car['bbox'] == [1, 1, 5, 6] and ped['bbox'] == [10, 4, 20, 16]   # xywh -> xyxy
    np.testing.assert_array_equal(decode_mask(car['segmentation']), m1)
    # pycocotools rasterises polygons on pixel centres: the interior is exact.
    poly = decode_mask(ped['segmentation'])
    assert poly[m2].mean() > 0.95 and not poly[~np.pad(m2[1:-1, 1:-1], 1) & ~m2].any()
    # An unmapped COCO category is an error that names it ...
    with pytest.raises(ValueError, match="'person'"):
        convert_coco_files(rp, ip, tmp_path / 'x.json')
    assert not (tmp_path / 'x.json').exists()
    # ... unless asked to skip it.
    assert convert_coco_files(rp, ip, tmp_path / 'x.json', skip_unknown=True) == 1


def _parser(module):
    p = argparse.ArgumentParser()
    module.add_parser(p.add_subparsers(dest='command'))
    return p


def test_convert_instances_cli(tmp_path):
    rp, ip, m1, _ = _coco(tmp_path)
    out = tmp_path / 'cli.json'
    args = _parser(convert_instances).parse_args(
        ['convert-instances', str(rp), '--images', str(ip), '--out', str(out),
         '--category-map', 'person=pedestrian', '--classes', 'car', 'pedestrian'])
    assert args.func(args) == 0
    got = load_instances2d(out, classes=('car', 'pedestrian'))
    assert [e['label'] for e in got['samples/CAM_FRONT/x.jpg']] == [0, 1]
    assert [e['label'] for e in got['samples/CAM_BACK/y.jpg']] == [1]


@pytest.mark.parametrize('extra, expected', [
    (['--classes', 'car', 'ufo'], "--classes: invalid choice: 'ufo'"),
    (['--classes', 'car', 'car'], '--classes: car given more than once'),
    (['--category-map', 'persn=pedestrian', '--skip-unknown'],
     r"\['persn'\] not among .*images.json's categories"),
    (['--category-map', 'person=pedestrian', 'person=car'],
     r"--category-map: \['person'\] mapped more than once"),
    (['--category-map', 'person=pedestrian', '--classes', 'car'],
     r"targets \['pedestrian'\] are not among the output classes"),
])
def test_convert_instances_refuses_unknown_class_names(tmp_path, capsys,
                                                       extra, expected):
    """A name that no class or COCO category has (a typo) is an error that
    names it, not a file whose instances are silently never used."""
    from iabev_plugin.cli import main
    rp, ip, _, _ = _coco(tmp_path)
    out = tmp_path / 'cli.json'
    assert main(['convert-instances', str(rp), '--images', str(ip), '--out',
                 str(out), *extra]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(
        'iabev convert-instances: error: '), err
    assert re.search(expected, err[0]), err
    assert not out.exists()


@pytest.mark.parametrize('classes, expected', [
    ((), 'expected a non-empty list'), ('car', 'expected a non-empty list'),
    (('car', 'ufo'), r"unknown class names \['ufo'\]"),
    (('car', 'bus', 'car'), r"\['car'\] given more than once")])
def test_class_lists_are_checked_by_the_library_too(tmp_path, classes,
                                                    expected):
    rp, ip, _, _ = _coco(tmp_path)
    with pytest.raises(ValueError, match=expected):
        convert_coco_files(rp, ip, tmp_path / 'o.json', classes,
                           skip_unknown=True)
    with pytest.raises(ValueError, match=expected):
        dump_instances2d({}, tmp_path / 'o.json', classes)
    assert not (tmp_path / 'o.json').exists()


def test_make_synthetic_cli(tmp_path):
    out = tmp_path / 'w'
    args = _parser(make_synthetic).parse_args(
        ['make-synthetic', '--out', str(out), '--scenes', '1', '--samples-per-scene', '1',
         '--cams', '2', '--image-size', '32', '64', '--seed', '3', '--no-progress'])
    assert args.func(args) == 0
    meta = json.loads((out / 'synthetic_world.json').read_text())
    assert (meta['seed'], meta['num_cams'], meta['image_size']) == (3, 2, [32, 64])
    assert len(json.loads((out / 'v1.0-trainval/sample_data.json').read_text())) == 3
    with pytest.raises(ValueError, match='--overwrite'):
        args.func(args)


def test_entries_are_validated_on_write_and_on_read(tmp_path):
    """A mask whose RLE runs cover fewer pixels than its size would decode to
    wrong pixels; NaN scores and bad strings are refused with the file, the
    image and the instance named."""
    m = _mask(2, 3, 10, 9)
    short = dict(encode_mask(m[:-1]), size=[H, W])      # runs of H-1 rows
    images = {'samples/CAM_FRONT/a.jpg': [_entry('car', m),
                                          dict(_entry('car', m), segmentation=short)]}
    with pytest.raises(ValueError, match=r"inst\.json \(being written\): "
                       r"images\['samples/CAM_FRONT/a\.jpg'\]\[1\]: RLE runs cover"):
        dump_instances2d(images, tmp_path / 'inst.json')
    assert not (tmp_path / 'inst.json').exists()
    for bad, pattern in ((dict(_entry('car', m), score=float('nan')), 'score'),
                         (dict(_entry('car', m), bbox=[0, 0, 1, None]), 'bbox'),
                         (dict(_entry('car', m), segmentation=short), 'RLE runs'),
                         (dict(_entry('car', m), segmentation={
                             'size': [H, W], 'counts': 'P0~'}), "'~'")):
        path = tmp_path / 'file.json'
        path.write_text(json.dumps({
            'format': FORMAT_NAME, 'version': 1, 'classes': list(NUSCENES_CLASSES),
            'images': {'samples/CAM_BACK/b.jpg': [_entry('car', m), bad]}}))
        with pytest.raises(ValueError, match=r"file\.json: images\['samples/"
                           rf"CAM_BACK/b\.jpg'\]\[1\]: .*{pattern}"):
            load_instances2d(path)
        # the transform reads the structure only and checks values per image
        assert len(load_instances2d(path, check_values=False)
                   ['samples/CAM_BACK/b.jpg']) == 2
